"""Gradient updates per second of GCIQL and HIQL (4 x 512 MLPs, batch 512, PPP-Cube-3 state shapes).

Measured in one run on the same machine: float32 and bfloat16 (autocast) matmul precision, each with
and without ``torch.compile``. Batches are random arrays of the shapes a PPP-Cube-3 state batch has
(observations (512, 4, 13), actions (512, 5)): an update's cost does not depend on the values. For
scale, the issue quotes the paper's reference code at about 88 ms per flat-state GCIQL update (eager,
float32) on this CPU; our own float32 eager update is measured here as the in-run baseline.

    uv run python benchmarks/bench_agents.py            # appends to docs/benchmarks.md
    uv run python benchmarks/bench_agents.py --quick    # fewer updates, no compile, prints only
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from report import append_section, machine_info  # benchmarks/report.py

from hecrl_agents.compiled import compile_agent
from hecrl_agents.iql import GCIQL, HIQL, IQLConfig
from hecrl_agents.malloc import tune_malloc
from hecrl_agents.normalizer import ObsNormalizer

SHAPE, ACTIONS, BATCH = (4, 13), 5, 512


def batch(rng: np.random.Generator, size: int = BATCH) -> dict:
    def obs():
        return rng.normal(size=(size, *SHAPE)).astype(np.float32)

    return {
        "observations": obs(),
        "next_observations": obs(),
        "value_goals": obs(),
        "policy_goals": obs(),
        "subgoals": obs(),
        "actions": rng.uniform(-1, 1, (size, ACTIONS)).astype(np.float32),
        "rewards": -(rng.uniform(size=size) < 0.9).astype(np.float32),
        "masks": np.ones(size, np.float32),
    }


def make(cls, precision: str, compiled: bool):
    agent = cls(
        SHAPE, ACTIONS, ObsNormalizer(np.zeros(SHAPE[-1]), np.ones(SHAPE[-1])), IQLConfig(precision=precision)
    )
    if compiled:
        compile_agent(agent)
    return agent


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--updates", type=int, default=40, help="timed updates per setting")
    parser.add_argument("--quick", action="store_true", help="10 updates, eager only, print only")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    tune_malloc()
    n = 10 if args.quick else args.updates
    rng = np.random.default_rng(0)
    batches = [batch(rng) for _ in range(8)]
    settings = [(c, p, False) for c in (GCIQL, HIQL) for p in ("float32", "bfloat16")]
    if not args.quick:
        settings += [(c, "bfloat16", True) for c in (GCIQL, HIQL)] + [(GCIQL, "float32", True)]
    agents = {setting: make(*setting) for setting in settings}
    warm = {}
    for setting, agent in agents.items():  # compiled agents compile here
        t0 = time.perf_counter()
        for b in batches[:3]:
            agent.update(b)
        warm[setting] = time.perf_counter() - t0
    times = {setting: [] for setting in settings}
    rounds = max(1, n // 5)
    for r in range(rounds):  # interleaved rounds of 5 updates: a change of load hits every setting alike
        for setting, agent in agents.items():
            t0 = time.perf_counter()
            for k in range(5):
                agent.update(batches[(5 * r + k) % len(batches)])
            times[setting].append((time.perf_counter() - t0) / 5)
    results = {}
    for (cls, precision, compiled), values in times.items():
        seconds = sorted(values)[len(values) // 2]
        results[(cls.__name__, precision, compiled)] = (seconds, warm[(cls, precision, compiled)])
        label = f"{cls.__name__:6s} {precision:9s} compile={compiled!s:5s}"
        first = warm[(cls, precision, compiled)]
        print(f"{label} {seconds * 1e3:7.1f} ms/update (first 3 updates {first:.1f} s)")
    rows = [
        "| agent | precision | torch.compile | ms / update | updates / s | vs our float32 eager "
        "| vs reference 88 ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for (name, precision, compiled), (seconds, _) in results.items():
        base = results[(name, "float32", False)][0]
        rows.append(
            f"| {name} | {precision} | {'yes' if compiled else 'no'} | {seconds * 1e3:.1f} | "
            f"{1 / seconds:.1f} | {base / seconds:.2f}x | {0.088 / seconds:.2f}x |"
        )
    table = "\n".join(rows)
    print(table)
    if not args.quick:
        extra = (
            f"batch {BATCH}, observations {SHAPE}, 4 x 512 MLPs; medians of {max(1, n // 5)} interleaved "
            f"rounds of 5 updates per row; {torch.get_num_threads()} torch threads",
            "torch.compile = hecrl_agents.compiled.compile_agent (every loss compiled; compile time "
            "excluded: bench_compile.py)",
            "the reference figure (88 ms, eager float32 GCIQL on this CPU) is quoted by the issue, "
            "not measured here",
        )
        append_section("bench_agents.py", machine_info(("torch", "numpy")), table, extra)


if __name__ == "__main__":
    main()
