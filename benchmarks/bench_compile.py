"""What compiling costs and when it pays: time to the first update and the break-even update count.

For every agent (paper sizes, batch 512, EC-Diffuser 64; random PPP-Cube-3 state batches;
precision="auto": bfloat16 autocast where the CPU computes it natively, float32 elsewhere; 2 torch
threads, or --threads), in a fresh process: the first update eager and compiled
(hecrl_agents.compiled.compile_agent; the compiled first update includes compiling every loss), then the
steady-state time per update of both (interleaved, medians). Break-even = the extra time of the
compiled first update / the time it saves per update: a run longer than that finishes sooner compiled.
"cold" compiles into an empty inductor cache (a fresh machine or clone); "warm" is a second process with
the same cache (the next job of a sweep: inductor reuses the generated code). TrainConfig.compile="auto"
compiles runs of at least hecrl_agents.compiled.AUTO_MIN_UPDATES updates.

    uv run python benchmarks/bench_compile.py               # all agents; appends to docs/benchmarks.md
    uv run python benchmarks/bench_compile.py --agents gciql --no-report
    uv run python benchmarks/bench_compile.py --agents ec-iql ec-sgiql --threads 1   # as a sweep job
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from report import append_section, machine_info  # benchmarks/report.py

AGENTS = ("gciql", "hiql", "ec-iql", "ec-sgiql", "ec-diffuser")


def child(name: str, reps: int, threads: int) -> None:
    import numpy as np
    import torch
    from bench_agents import batch
    from bench_gpu import make_agent, window_batch

    from hecrl_agents.compiled import compile_agent
    from hecrl_agents.malloc import tune_malloc
    from hecrl_agents.precision import resolve_precision

    torch.set_num_threads(threads)
    tune_malloc()
    rng = np.random.default_rng(0)
    eager, compiled = make_agent(name, small=False), make_agent(name, small=False)
    compile_agent(compiled)
    if name == "ec-diffuser":
        batches = [window_batch(rng, 64, eager.config.horizon) for _ in range(4)]
    else:
        batches = [batch(rng) for _ in range(4)]
    first = {}
    for label, agent in (("eager", eager), ("compiled", compiled)):
        t0 = time.perf_counter()
        agent.update(batches[0])
        first[label] = time.perf_counter() - t0
    for agent in (eager, compiled):
        for b in batches[1:3]:
            agent.update(b)
    times: dict[str, list[float]] = {"eager": [], "compiled": []}
    for r in range(reps):  # interleaved: a change of load hits both alike
        for label, agent in (("eager", eager), ("compiled", compiled)):
            t0 = time.perf_counter()
            for k in range(3):
                agent.update(batches[(r + k) % len(batches)])
            times[label].append((time.perf_counter() - t0) / 3)
    fallbacks = [f.name for f in compiled._compiled_losses.values() if f.failure is not None]
    steady = {label: sorted(v)[len(v) // 2] for label, v in times.items()}
    precision = resolve_precision(eager.config.precision, "cpu")
    print(json.dumps({"first": first, "steady": steady, "fallbacks": fallbacks, "precision": precision}))


def run_child(name: str, cache: str, reps: int, threads: int) -> dict:
    n = str(threads)
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache, "OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n}
    out = subprocess.run(
        [sys.executable, __file__, "--child", name, str(reps), n], env=env, capture_output=True, text=True
    )
    if out.returncode != 0:
        raise RuntimeError(f"bench_compile child for {name} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    if sys.argv[1:2] == ["--child"]:
        child(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
        return
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=AGENTS)
    parser.add_argument("--reps", type=int, default=7, help="interleaved timing rounds of 3 updates")
    parser.add_argument("--threads", type=int, default=2, help="torch threads per process (sweep jobs: 1)")
    parser.add_argument("--no-report", action="store_true", help="print only")
    args = parser.parse_args()
    rows = []
    precisions = set()
    for name in args.agents:
        with tempfile.TemporaryDirectory(prefix="hecrl-inductor-cache-") as cache:
            cold = run_child(name, cache, args.reps, args.threads)
            warm = run_child(name, cache, args.reps, args.threads)
        precisions.add(cold["precision"])
        eager_ms = 1000 * (cold["steady"]["eager"] + warm["steady"]["eager"]) / 2
        compiled_ms = 1000 * (cold["steady"]["compiled"] + warm["steady"]["compiled"]) / 2
        saved = (eager_ms - compiled_ms) / 1000
        row = {
            "agent": name,
            "eager_ms": eager_ms,
            "compiled_ms": compiled_ms,
            "first_eager": cold["first"]["eager"],
            "first_cold": cold["first"]["compiled"],
            "first_warm": warm["first"]["compiled"],
            "fallbacks": cold["fallbacks"] + warm["fallbacks"],
        }
        for kind in ("cold", "warm"):
            extra = row[f"first_{kind}"] - row["first_eager"]
            row[f"break_even_{kind}"] = extra / saved if saved > 0 else float("inf")
        rows.append(row)
        print(row, flush=True)
    lines = [
        "| agent | eager ms / update | compiled ms / update | speed-up | first update eager s | first update "
        "compiled, cold cache s | warm cache s | break-even updates, cold | warm |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        fallback = f" (eager fallback: {', '.join(r['fallbacks'])})" if r["fallbacks"] else ""
        lines.append(
            f"| {r['agent']}{fallback} | {r['eager_ms']:.1f} | {r['compiled_ms']:.1f} | "
            f"{r['eager_ms'] / r['compiled_ms']:.2f}x | {r['first_eager']:.2f} | {r['first_cold']:.0f} | "
            f"{r['first_warm']:.1f} | {r['break_even_cold']:.0f} | {r['break_even_warm']:.0f} |"
        )
    table = "\n".join(lines)
    print(table)
    if not args.no_report:
        from hecrl_agents.compiled import AUTO_MIN_UPDATES

        extra = (
            f"{args.threads} torch thread(s); batch 512 (EC-Diffuser 64), paper sizes, precision=auto "
            f"({' / '.join(sorted(precisions))} on this machine); steady state: "
            f"medians of {args.reps} interleaved rounds of 3 updates, mean of the cold and the warm process",
            "break-even = (compiled first update - eager first update) / (eager - compiled ms per update)",
            f"TrainConfig.compile=auto compiles runs of >= {AUTO_MIN_UPDATES} updates",
        )
        append_section("bench_compile.py", machine_info(("torch",)), table, extra)


if __name__ == "__main__":
    main()
