"""Gradient updates per second of GCIQL and HIQL (4 x 512 MLPs, batch 512, PPP-Cube-3 state shapes).

Measured in one run on the same machine: float32 and bfloat16 (autocast) matmul precision, each with
and without ``torch.compile``. Batches are random arrays of the shapes a PPP-Cube-3 state batch has
(observations (512, 4, 13), actions (512, 5)): an update's cost does not depend on the values. For
scale, the issue quotes the paper's reference code at about 88 ms per flat-state GCIQL update (eager,
float32) on this CPU; our own float32 eager update is measured here as the in-run baseline.

    uv run python benchmarks/bench_agents.py            # records the run (benchmarks/report.py)
    uv run python benchmarks/bench_agents.py --quick    # fewer updates, no compile, prints only
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from report import append_section, machine_info  # benchmarks/report.py
from torch.utils.flop_counter import FlopCounterMode

from hecrl_agents.compiled import compile_agent
from hecrl_agents.iql import GCIQL, HIQL, IQLConfig
from hecrl_agents.malloc import tune_malloc
from hecrl_agents.normalizer import ObsNormalizer

SHAPE, ACTIONS, BATCH = (4, 13), 5, 512


def batch(rng: np.random.Generator, size: int = BATCH, shape: tuple[int, ...] = SHAPE) -> dict:
    def obs():
        return rng.normal(size=(size, *shape)).astype(np.float32)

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


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
clock = time.perf_counter  # --clock cpu: process CPU time, steadier on a shared machine with 1 thread


def set_clock(name: str, threads: int) -> None:
    """Choose the clock of the timings (and the matmul limit); CPU time only makes sense with 1 thread."""
    global clock
    if name == "cpu" and threads != 1:
        raise SystemExit(f"--clock cpu needs --threads 1 (got {threads}): CPU time counts spinning threads")
    clock = CLOCKS[name]


def matmul_rate(dtype: torch.dtype, n: int = 2048, reps: int = 10) -> float:
    """FLOP/s of an n x n matmul: the machine's practical limit for dense work."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    t0 = clock()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (clock() - t0)


def flops(fn) -> int:
    """Matmul and attention FLOPs of one call of ``fn`` (forward and backward)."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops()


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
    parser.add_argument("--clock", choices=CLOCKS, default="wall", help="cpu: CPU time (with --threads 1)")
    args = parser.parse_args()
    set_clock(args.clock, args.threads)
    torch.set_num_threads(args.threads)
    tune_malloc()
    n = 10 if args.quick else args.updates
    rng = np.random.default_rng(0)
    batches = [batch(rng) for _ in range(8)]
    rates = {"float32": matmul_rate(torch.float32), "bfloat16": matmul_rate(torch.bfloat16)}
    settings = [(c, p, False) for c in (GCIQL, HIQL) for p in ("float32", "bfloat16")]
    if not args.quick:
        settings += [(c, "bfloat16", True) for c in (GCIQL, HIQL)] + [(GCIQL, "float32", True)]
    agents = {setting: make(*setting) for setting in settings}
    warm = {}
    for setting, agent in agents.items():  # compiled agents compile here
        t0 = clock()
        for b in batches[:3]:
            agent.update(b)
        warm[setting] = clock() - t0
    times = {setting: [] for setting in settings}
    rounds = max(1, n // 5)
    for r in range(rounds):  # interleaved rounds of 5 updates: a change of load hits every setting alike
        for setting, agent in agents.items():
            t0 = clock()
            for k in range(5):
                agent.update(batches[(5 * r + k) % len(batches)])
            times[setting].append((clock() - t0) / 5)
    counts = {(c, p): flops(lambda c=c, p=p: make(c, p, False).update(batches[0])) for c, p, _ in settings}
    results = {}
    for (cls, precision, compiled), values in times.items():
        seconds = sorted(values)[len(values) // 2]
        limit = counts[(cls, precision)] / rates[precision]
        results[(cls.__name__, precision, compiled)] = (seconds, limit)
        label = f"{cls.__name__:6s} {precision:9s} compile={compiled!s:5s}"
        first = warm[(cls, precision, compiled)]
        print(f"{label} {seconds * 1e3:7.1f} ms/update (first 3 updates {first:.1f} s)")
    rows = [
        "| agent | precision | torch.compile | ms / update | updates / s | ms at the matmul limit | / limit "
        "| vs our float32 eager | vs reference 88 ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (name, precision, compiled), (seconds, limit) in results.items():
        base = results[(name, "float32", False)][0]
        rows.append(
            f"| {name} | {precision} | {'yes' if compiled else 'no'} | {seconds * 1e3:.1f} | "
            f"{1 / seconds:.1f} | {limit * 1e3:.1f} | {seconds / limit:.1f}x | {base / seconds:.2f}x | "
            f"{0.088 / seconds:.2f}x |"
        )
    table = "\n".join(rows)
    print(table)
    if not args.quick:
        extra = (
            f"batch {BATCH}, observations {SHAPE}, 4 x 512 MLPs; medians of {max(1, n // 5)} interleaved "
            f"rounds of 5 updates per row; {torch.get_num_threads()} torch threads; {args.clock} clock",
            f"matmul limit measured in this run (2048^2): float32 {rates['float32'] / 1e9:.0f} GFLOP/s, "
            f"bfloat16 {rates['bfloat16'] / 1e9:.0f} GFLOP/s; FLOPs counted by torch.utils.flop_counter",
            "torch.compile = hecrl_agents.compiled.compile_agent (every loss compiled; compile time "
            "excluded: bench_compile.py)",
            "the reference figure (88 ms, eager float32 GCIQL on this CPU) is quoted by the issue, "
            "not measured here",
        )
        append_section("bench_agents.py", machine_info(("torch", "numpy")), table, extra)


if __name__ == "__main__":
    main()
