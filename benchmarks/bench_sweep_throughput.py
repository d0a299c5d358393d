"""Sweep throughput on this CPU: one training job with 2 threads against two 1-thread jobs side by side.

Each job is a separate process running hecrl-train's training loop (``Trainer``: its dataset, sampler and
agent; batches sampled and updates made as ``Trainer.run`` does, without the evaluations) on a small
PPP-Cube-3 state dataset, at the paper's network sizes and batch 512, for a flat agent (GCIQL) and an
entity-centric one (EC-IQL). The figure of merit is the total updates per second of the machine. Every
child sets its thread count (torch.set_num_threads and OMP_NUM_THREADS) explicitly: jobs started side by
side with torch's default thread count each use all cores and oversubscribe them.

    uv run python benchmarks/bench_sweep_throughput.py      # appends to docs/benchmarks.md
    uv run python benchmarks/bench_sweep_throughput.py --updates 20 --no-report   # shorter, print only
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from report import append_section, machine_info  # benchmarks/report.py

AGENTS = {"gciql": 1.0, "ec-iql": 0.2}  # relative update counts (an EC-IQL update is ~5x a GCIQL one)


def child(dataset: str, agent: str, threads: int, updates: int, compile_choice: str) -> None:
    """One job: print {"updates_per_second": ...} measured after 3 warm-up updates."""
    import torch

    from hecrl_agents.compiled import compile_agent, should_compile
    from hecrl_agents.config import build_config
    from hecrl_agents.malloc import tune_malloc
    from hecrl_agents.train import Trainer

    torch.set_num_threads(threads)
    tune_malloc()
    out = tempfile.mkdtemp(prefix="hecrl-sweep-bench-")
    config = build_config(overrides=[f"agent={agent}", f"dataset={dataset}", f"out={out}", "batch_size=512"])
    trainer = Trainer(config)
    if should_compile(compile_choice, 10**9):
        compile_agent(trainer.agent)
    for _ in range(3):
        trainer.agent.update(trainer.sampler.sample())
    t0 = time.perf_counter()
    for _ in range(updates):
        trainer.agent.update(trainer.sampler.sample())
    rate = updates / (time.perf_counter() - t0)
    print(json.dumps({"updates_per_second": rate}))


def launch(dataset: str, agent: str, threads: int, updates: int, compile_choice: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    command = [
        sys.executable,
        __file__,
        "--child",
        dataset,
        agent,
        str(threads),
        str(updates),
        compile_choice,
    ]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def collect(processes: list[subprocess.Popen]) -> list[float]:
    rates = []
    for process in processes:
        stdout, stderr = process.communicate()
        if process.returncode != 0:
            raise RuntimeError(f"a benchmark job failed (exit {process.returncode}):\n{stderr[-2000:]}")
        rates.append(json.loads(stdout.strip().splitlines()[-1])["updates_per_second"])
    return rates


def make_dataset(root: Path) -> str:
    """A 20-episode PPP-Cube-3 state dataset (made once, reused)."""
    if not (root / "metadata.json").is_file():
        collector = Path(sys.executable).parent / "hecrl-collect"
        command = [
            str(collector),
            "--env",
            "HECRL/PPP-Cube-3-v0",
            "--episodes",
            "20",
            "--episode-length",
            "200",
        ]
        subprocess.run([*command, "--out", str(root)], check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return str(root)


def main() -> None:
    if sys.argv[1:2] == ["--child"]:
        dataset, agent, threads, updates, compile_choice = sys.argv[2:7]
        child(dataset, agent, int(threads), int(updates), compile_choice)
        return
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--dataset", default=None, help="a state dataset (default: collect runs/bench/sweep-data)"
    )
    parser.add_argument(
        "--updates", type=int, default=150, help="timed GCIQL updates per job (EC-IQL: a fifth)"
    )
    parser.add_argument("--repeats", type=int, default=3, help="alternations of the two layouts (medians)")
    parser.add_argument("--compile", choices=("on", "off"), default="off", help="compile the jobs' losses")
    parser.add_argument("--no-report", action="store_true", help="print only")
    args = parser.parse_args()
    root = Path(__file__).resolve().parents[1]
    dataset = args.dataset or make_dataset(root / "runs" / "bench" / "sweep-data")
    results: dict[str, dict[str, list[float]]] = {}
    for agent, scale in AGENTS.items():
        n = max(5, round(args.updates * scale))
        one, two = [], []
        for _ in range(args.repeats):  # alternate the layouts so that load changes hit both alike
            one.append(sum(collect([launch(dataset, agent, 2, n, args.compile)])))
            two.append(sum(collect([launch(dataset, agent, 1, n, args.compile) for _ in range(2)])))
            print(
                f"{agent}: one 2-thread job {one[-1]:.2f} updates/s, two 1-thread jobs {two[-1]:.2f}",
                flush=True,
            )
        results[agent] = {"one": one, "two": two}

    def median(values: list[float]) -> float:
        return sorted(values)[len(values) // 2]

    lines = [
        "| agent | 1 job x 2 threads, updates/s | 2 jobs x 1 thread, total updates/s "
        "| ratio (2 jobs / 1 job) |",
        "|---|---|---|---|",
    ]
    for agent, r in results.items():
        a, b = median(r["one"]), median(r["two"])
        lines.append(f"| {agent} | {a:.2f} | {b:.2f} | {b / a:.2f}x |")
    table = "\n".join(lines)
    print(table)
    if not args.no_report:
        extra = (
            f"{os.cpu_count()} CPUs; batch 512, PPP-Cube-3 state shapes, the paper's network sizes, "
            f"bf16 autocast, compile={args.compile}; medians of {args.repeats} alternations; "
            f"GCIQL {args.updates} and EC-IQL "
            f"{max(5, round(args.updates * AGENTS['ec-iql']))} timed updates per job after 3 warm-up updates",
            "each job: a Trainer (dataset, sampler, agent) in its own process; threads set explicitly",
        )
        append_section("bench_sweep_throughput.py", machine_info(("torch",)), table, extra)


if __name__ == "__main__":
    main()
