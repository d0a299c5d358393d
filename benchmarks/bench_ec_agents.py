"""EC-IQL and EC-SGIQL training updates, and EC-SGIQL's subgoal selection, against the machine's limit.

PPP-Cube-3 state shapes (entities (4, 13), 5-D actions), batch 512, the paper's network sizes (EIT
d = 64, H = 256; diffuser 8 layers, d = 64). Every figure is shown beside its FLOP count (matmuls and
attention, counted by torch.utils.flop_counter, forward and backward) divided by this CPU's matmul
rate (measured in the same run on a large square matmul, float32 and bfloat16): the time the work
would take at the machine's limit. Also the diffuser's update on its own (the rest of an EC-SGIQL
update is EC-IQL's).

For scale, the issue quotes the paper's reference code on this CPU (eager, synthetic batch-512
inputs): 640 ms per EC-SGIQL update (V 120, Q 180, pi 120, diffuser 330), 360 ms per EC-IQL update,
650 ms per subgoal selection with N = 256. Quoted, not measured here.

    uv run python benchmarks/bench_ec_agents.py            # records the run (benchmarks/report.py)
    uv run python benchmarks/bench_ec_agents.py --quick    # fewer repetitions, prints only
    uv run python benchmarks/bench_ec_agents.py --entities dlp --precisions float32 --threads 1
        # the pixel presets' DLP particles (2 views x 10), float32 eager and compiled, as a sweep job
"""

from __future__ import annotations

import argparse
import time

import bench_agents
import numpy as np
import torch
from bench_agents import ACTIONS, BATCH, batch, flops, matmul_rate  # the same batches, limits
from report import append_section, machine_info  # benchmarks/report.py

from hecrl_agents.compiled import compile_agent
from hecrl_agents.ec_agents import ECIQL, ECSGIQL, SGIQLConfig
from hecrl_agents.eit import EITConfig
from hecrl_agents.iql import IQLConfig
from hecrl_agents.malloc import tune_malloc
from hecrl_agents.normalizer import ObsNormalizer

SAMPLES = 256
REFERENCE_MS = {"EC-IQL update": 360, "EC-SGIQL update": 640, "subgoal selection": 650}
# The entity layouts: PPP-Cube-3 states (the agent and 3 cubes, 13 features), and DLP particles of two
# views as the pixel presets train on them (10 particles a view, 14 features, particle_split).
ENTITIES = {
    "state": ((4, 13), EITConfig()),
    "dlp": ((20, 14), EITConfig(views=2, particle_split=True)),
}


def interleaved(fns: dict, reps: int, warmup: int = 2) -> dict[str, float]:
    """Median seconds per call of each function, timed in alternation (load changes hit all alike)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            t0 = bench_agents.clock()
            fn()
            times[name].append(bench_agents.clock() - t0)
    return {name: sorted(v)[len(v) // 2] for name, v in times.items()}


def make(cls, precision: str, entities: str = "state", **sgiql):
    shape, eit = ENTITIES[entities]
    normalizer = ObsNormalizer(np.zeros(shape[-1]), np.ones(shape[-1]))
    kwargs = {"sgiql": SGIQLConfig(**sgiql)} if cls is ECSGIQL else {}
    return cls(shape, ACTIONS, normalizer, IQLConfig(precision=precision), eit=eit, **kwargs)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--reps", type=int, default=10, help="timed repetitions per figure")
    parser.add_argument("--quick", action="store_true", help="3 repetitions, eager only, print only")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the targets: 2)")
    parser.add_argument("--clock", choices=bench_agents.CLOCKS, default="wall", help="cpu: CPU time")
    parser.add_argument(
        "--entities", choices=sorted(ENTITIES), default="state", help="dlp: two views of 10 DLP particles"
    )
    parser.add_argument(
        "--precisions",
        nargs="+",
        choices=("float32", "bfloat16"),
        default=["float32", "bfloat16"],
        help="eager rows; the last one is also timed compiled (without --quick)",
    )
    args = parser.parse_args()
    shape = ENTITIES[args.entities][0]
    bench_agents.set_clock(args.clock, args.threads)
    torch.set_num_threads(args.threads)
    tuned = tune_malloc()
    reps = 3 if args.quick else args.reps
    rng = np.random.default_rng(0)
    batches = [batch(rng, shape=shape) for _ in range(4)]
    rates = {"float32": matmul_rate(torch.float32), "bfloat16": matmul_rate(torch.bfloat16)}
    print({k: f"{v / 1e9:.0f} GFLOP/s" for k, v in rates.items()})
    obs = rng.normal(size=(1, *shape)).astype(np.float32)

    rows = []
    cases = {
        "EC-IQL update": (ECIQL, {}, "update"),
        "EC-SGIQL update": (ECSGIQL, {}, "update"),
        "diffuser update alone": (ECSGIQL, {"train_agent": False}, "update"),
        "subgoal selection": (ECSGIQL, {"num_samples": SAMPLES}, "select"),
    }
    for name, (cls, sgiql, kind) in cases.items():
        variants = {f"{p} eager": make(cls, p, args.entities, **sgiql) for p in args.precisions}
        compiled = f"{args.precisions[-1]} compiled"
        if not args.quick:
            variants[compiled] = make(cls, args.precisions[-1], args.entities, **sgiql)
            compile_agent(variants[compiled])
        works = {}
        for label, agent in variants.items():
            if kind == "update":
                i = iter(range(10**9))

                def work(agent=agent, i=i):
                    return agent.update(batches[next(i) % len(batches)])
            else:
                s = agent.prepare(obs)

                def work(agent=agent, s=s):
                    return agent.propose_subgoals(s, s)

            works[label] = work
        t0 = time.perf_counter()
        for work in works.values():  # the compiled one compiles here
            work()
        print(f"{name}: first calls {time.perf_counter() - t0:.0f} s", flush=True)
        seconds = interleaved(works, reps)
        counts = {p: flops(works[f"{p} eager"]) for p in args.precisions}  # the same work compiled
        for label in variants:
            precision = label.split()[0]
            count = counts[precision]
            limit = count / rates[precision]
            quoted = args.threads == 2 and args.entities == "state"  # the quotes: 2 threads, states
            reference = REFERENCE_MS.get(name) if quoted else None
            ms = seconds[label] * 1e3
            rows.append((name, label, ms, count / 1e9, limit * 1e3, seconds[label] / limit, reference))
            print(
                f"{name:24s} {label:18s} {ms:8.1f} ms  {count / 1e9:6.1f} GFLOP  "
                f"limit {limit * 1e3:6.1f} ms  ({seconds[label] / limit:.1f}x)",
                flush=True,
            )
        if compiled in seconds:
            speedup = seconds[f"{args.precisions[-1]} eager"] / seconds[compiled]
            print(f"{name}: compiled / eager {args.precisions[-1]} speed-up {speedup:.2f}x")

    table = [
        "| figure | precision, mode | ms | GFLOP | ms at the matmul limit | / limit | reference ms (quoted) "
        "| speed-up vs reference |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, precision, ms, gflop, limit_ms, ratio, reference in rows:
        ref = f"{reference}" if reference else "-"
        speedup = f"{reference / ms:.2f}x" if reference else "-"
        table.append(
            f"| {name} | {precision} | {ms:.1f} | {gflop:.2f} | {limit_ms:.1f} | {ratio:.1f}x | {ref} "
            f"| {speedup} |"
        )
    text = "\n".join(table)
    print(text)
    if not args.quick:
        extra = (
            f"batch {BATCH}, entities {shape} ({args.entities}), {ACTIONS}-D actions, "
            f"N = {SAMPLES} candidates, 10 denoising steps; medians of {reps} interleaved repetitions; "
            f"{torch.get_num_threads()} torch threads; {args.clock} clock",
            "compiled = hecrl_agents.compiled.compile_agent (torch.compile of the losses / the selection's "
            "networks; compile time excluded here, see bench_compile.py)",
            f"matmul limit measured in this run (2048^2): float32 {rates['float32'] / 1e9:.0f} GFLOP/s, "
            f"bfloat16 {rates['bfloat16'] / 1e9:.0f} GFLOP/s",
            "bfloat16 = autocast of the hidden layers; output heads and losses in float32",
            f"malloc tuned (hecrl_agents.malloc): {tuned}",
            "the reference figures are quoted by the issue (the paper's code, eager, this CPU), not "
            "measured here",
        )
        section = "bench_ec_agents.py" + ("" if args.entities == "state" else f" --entities {args.entities}")
        append_section(section, machine_info(("torch", "numpy")), text, extra)


if __name__ == "__main__":
    main()
