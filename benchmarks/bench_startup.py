"""How long a hecrl-* command takes to start: the import of its module in a fresh interpreter.

Every CLI, sweep job and test subprocess pays this before doing anything. Three imports, alternated
in one run, each in a new interpreter (best and median of ``--reps``):

- ``torch`` alone, for scale;
- ``hecrl_agents.cli.eval`` as shipped (``hecrl_agents`` loads triton up front, see its ``__init__``);
- the same after ``import torch._dynamo``, which is what ``hecrl_agents`` imported before (for the
  same reason: triton must load before Mesa's EGL driver).

    uv run python benchmarks/bench_startup.py             # records the run (benchmarks/report.py)
    uv run python benchmarks/bench_startup.py --quick     # 2 reps, prints only
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

from report import append_section, machine_info  # benchmarks/report.py

CASES = {
    "torch alone": "import torch",
    "hecrl_agents.cli.eval (triton first, shipped)": "import hecrl_agents.cli.eval",
    "hecrl_agents.cli.eval after torch._dynamo (before)": "import torch._dynamo, hecrl_agents.cli.eval",
}


def seconds(code: str) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True)
    return time.perf_counter() - start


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
            times[name].append(seconds(code))
    shipped = statistics.median(times["hecrl_agents.cli.eval (triton first, shipped)"])
    rows = ["| import | best (s) | median (s) | median / shipped |", "|---|---|---|---|"]
    for name, values in times.items():
        median = statistics.median(values)
        rows.append(f"| {name} | {min(values):.2f} | {median:.2f} | {median / shipped:.2f}x |")
    table = "\n".join(rows)
    print(table)
    if not args.quick:
        extra = (f"each import in a fresh interpreter, the three alternated, {reps} reps",)
        append_section("bench_startup.py", machine_info(("torch",)), table, extra)


if __name__ == "__main__":
    main()
