"""A run's small outputs under results/: one metrics JSON and one learning-curve CSV per (method, seed).

The JSON holds every evaluation along the update axis and the run's budget (dataset transitions,
updates, evaluation episodes, wall time) and machine (nproc, CPU model, torch version, threads), plus
the extra evaluations (factoredness, generalisation); the CSV is the curve alone, one row per
evaluation. Both are text and small, so they are committed and the report can be rebuilt anywhere.
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import platform
import shutil
import subprocess
from pathlib import Path

SCHEMA = 1
CURVE_FIRST = ("step", "success", "success_fraction", "solved_at_reset", "return", "interaction_rate")


def cpu_model() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def machine(device: str = "cpu") -> dict:
    """What ran the job: core counts, CPU model, torch version and threads, GPU name if any."""
    import torch

    from hecrl_agents.precision import native_bfloat16

    info = {
        "nproc": os.cpu_count(),
        "cores_available": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu": cpu_model(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "device": device,
        "native_bfloat16": native_bfloat16(torch.device(device).type),  # what precision="auto" picks
    }
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    if shutil.which("git"):
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        if commit.returncode == 0:
            info["commit"] = commit.stdout.strip()
    return info


def now() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


def result_paths(results_dir: str | Path, experiment: str, method: str, seed: int) -> tuple[Path, Path]:
    """(metrics JSON, curve CSV) of one (method, seed)."""
    folder = Path(results_dir) / experiment / method
    return folder / f"seed_{seed}.json", folder / f"seed_{seed}.csv"


def write_result(results_dir: str | Path, result: dict) -> Path:
    """Write the JSON and the curve CSV atomically; returns the JSON's path."""
    path, curve = result_paths(results_dir, result["experiment"], result["method"], result["seed"])
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, json.dumps(result, indent=2, default=float) + "\n")
    rows = result["evaluations"]
    keys = [k for k in CURVE_FIRST if any(k in r for r in rows)]
    keys += sorted({k for r in rows for k, v in r.items() if k not in keys and isinstance(v, (int, float))})
    lines = [",".join(keys)]
    lines += [",".join(_cell(row.get(k)) for k in keys) for row in rows]
    _atomic_write(curve, "\n".join(lines) + "\n")
    return path


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def read_result(path: str | Path) -> dict:
    path = Path(path)
    result = json.loads(path.read_text())
    if result.get("schema") != SCHEMA:
        raise ValueError(f"{path}: result schema {result.get('schema')!r}; this hecrl-report reads {SCHEMA}")
    return result


def read_curve(path: str | Path) -> list[dict]:
    """The curve CSV as a list of rows of floats (empty cells left out)."""
    with Path(path).open(newline="") as handle:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(handle)]


def find_results(paths) -> list[Path]:
    """Result JSONs in ``paths``: files, results folders (searched recursively) or run directories."""
    found = []
    for path in map(Path, paths):
        if path.is_file() and path.suffix == ".json":
            found.append(path)
        elif (path / "result.json").is_file():  # a run directory
            found.append(path / "result.json")
        elif path.is_dir():
            found += sorted(p for p in path.rglob("seed_*.json") if not p.name.startswith("."))
            found += sorted(path.rglob("result.json"))
        else:
            raise FileNotFoundError(f"{path}: not a result JSON, a results folder or a run directory")
    return list(dict.fromkeys(found))
