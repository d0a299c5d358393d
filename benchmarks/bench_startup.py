"""How long a hecrl-* command takes to start: the import of its module in a fresh interpreter.

Every CLI, sweep job and test subprocess pays this before doing anything. Three imports, alternated
in one run, each in a new interpreter (best and median of ``--reps``):

- ``torch`` alone, for scale;
- ``hecrl_agents.cli.eval`` as shipped (``hecrl_agents`` loads triton up front, see its ``__init__``);
- the same after ``import torch._dynamo``, which is what ``hecrl_agents`` imported before (for the
  same reason: triton must load before Mesa's EGL driver);
- torch and ``hecrl_agents.cli.eval`` again with no bytecode to read (``-X pycache_prefix`` of an empty
  folder, nothing written): what every start cost where ``PYTHONDONTWRITEBYTECODE`` is set and the
  environment was synced without ``compile-bytecode`` (``pyproject.toml``, ``[tool.uv]``).

    uv run python benchmarks/bench_startup.py             # records the run (benchmarks/report.py)
    uv run python benchmarks/bench_startup.py --quick     # 2 reps, prints only
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from report import append_section, machine_info  # benchmarks/report.py

NO_PYC = " (no .pyc files)"
CASES = {
    "torch alone": "import torch",
    "hecrl_agents.cli.eval (triton first, shipped)": "import hecrl_agents.cli.eval",
    "hecrl_agents.cli.eval after torch._dynamo (before)": "import torch._dynamo, hecrl_agents.cli.eval",
    "torch alone" + NO_PYC: "import torch",
    "hecrl_agents.cli.eval" + NO_PYC: "import hecrl_agents.cli.eval",
}


def seconds(code: str, no_pyc: bool = False) -> float:
    flags, env = [], None
    if no_pyc:  # look for bytecode in an empty folder and write none: every module compiled from source
        flags = ["-X", f"pycache_prefix={tempfile.mkdtemp(prefix='no-pyc-')}"]
        env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    start = time.perf_counter()
    subprocess.run([sys.executable, *flags, "-c", code], check=True, env=env)
    return time.perf_counter() - start


def has_bytecode() -> bool:
    """Whether the installed torch has .pyc files beside its sources (a sync with compile-bytecode)."""
    import importlib.util

    origin = Path(importlib.util.find_spec("torch").origin)
    return any((origin.parent / "__pycache__").glob("__init__.*.pyc"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="2 reps, print only")
    args = parser.parse_args()
    reps = 2 if args.quick else args.reps
    seconds("import hecrl_agents.cli.eval")  # warm the page cache and .pyc files first
    times: dict[str, list[float]] = {name: [] for name in CASES}
    for _ in range(reps):
        for name, code in CASES.items():
            times[name].append(seconds(code, no_pyc=name.endswith(NO_PYC)))
    shipped = statistics.median(times["hecrl_agents.cli.eval (triton first, shipped)"])
    rows = ["| import | best (s) | median (s) | median / shipped |", "|---|---|---|---|"]
    for name, values in times.items():
        median = statistics.median(values)
        rows.append(f"| {name} | {min(values):.2f} | {median:.2f} | {median / shipped:.2f}x |")
    table = "\n".join(rows)
    print(table)
    if not args.quick:
        extra = (
            f"each import in a fresh interpreter, the five alternated, {reps} reps",
            f"installed torch has .pyc files: {has_bytecode()}; "
            f"PYTHONDONTWRITEBYTECODE={os.environ.get('PYTHONDONTWRITEBYTECODE', '')}",
        )
        append_section("bench_startup.py", machine_info(("torch",)), table, extra)


if __name__ == "__main__":
    main()
