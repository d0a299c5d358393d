"""The GPU benchmark's code path, run on the CPU with tiny networks (no GPU is needed to keep it working)."""

import os
import subprocess
import sys
from pathlib import Path

import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, str(BENCH / "bench_gpu.py"), *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )


def test_bench_gpu_runs_every_agent_and_encoder_on_the_cpu():
    result = run("--device", "cpu", "--steps", "3", "--small", "--no-report")
    assert result.returncode == 0, result.stderr[-3000:]
    rows = [line for line in result.stdout.splitlines() if line.startswith("| ") and "---" not in line][1:]
    workloads = [row.split(" | ")[0].lstrip("| ") for row in rows]
    assert workloads == [
        "gciql update",
        "hiql update",
        "ec-iql update",
        "ec-sgiql update",
        "ec-sgiql subgoal selection N=256",
        "ec-diffuser update",
        "vqvae training step",
        "dlp training step",
    ]
    assert all(row.rstrip(" |").endswith("yes") for row in rows)  # every loss finite


def test_bench_gpu_skips_cleanly_without_cuda():
    if torch.cuda.is_available():
        return  # nothing to check here: the benchmark runs
    result = run()
    assert result.returncode == 0 and "skipped, CUDA is not available" in result.stdout
