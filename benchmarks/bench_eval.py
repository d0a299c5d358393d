"""Evaluation throughput: one env at a time against parallel env workers, measured in one run.

Three evaluations of ``hecrl_agents.evaluate.evaluate`` (untrained agents of the paper's network sizes:
the weights do not change the cost of a step):

- (a) GCIQL on PPP-Cube-3 state;
- (b) EC-SGIQL on PPP-Cube-3 state, N = 256 candidates, a subgoal every 25 steps;
- (c) EC-IQL on PPP-Cube-1 pixels (2 views, 128 px) through an untrained DLP (the paper's architecture,
  K = 20 particles per view), the images encoded online.

Each is run sequentially (``num_envs=1``) and in parallel (``num_envs`` = the cores, then twice that),
the policy process at 1 torch thread and at all cores' threads (env workers always run
single-threaded): the split of the cores between the policy and the envs. Speed-ups are against the
faster of the two sequential runs. The configurations take turns for ``--rounds`` rounds; each figure
is the best round (least disturbed by other load). Also the cost of EC-SGIQL's subgoal selection
(Algorithm 1, N = 256) per row and per env-step (/ T_sg) at R = 1, 4 and 16 rows in one call.

Targets (issue 13, on a 2-core CPU): (a) >= 1.7x, (b) >= 1.5x episodes/s over sequential; selection per
row at R = 4 at most 0.6x the single-row cost.

    uv run python benchmarks/bench_eval.py            # appends its table to docs/benchmarks.md
    uv run python benchmarks/bench_eval.py --quick    # shorter episodes, one round, prints only
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from report import append_section, machine_info  # benchmarks/report.py
from torch.utils.flop_counter import FlopCounterMode

from hecrl_agents.config import EvalConfig
from hecrl_agents.ec_agents import ECIQL, ECSGIQL, SGIQLConfig
from hecrl_agents.eit import EITConfig
from hecrl_agents.encoders.base import FrozenEncoder, file_sha256, make_encoder, save_checkpoint
from hecrl_agents.episodes import cpu_count
from hecrl_agents.evaluate import evaluate
from hecrl_agents.iql import GCIQL
from hecrl_agents.malloc import tune_malloc
from hecrl_agents.normalizer import ObsNormalizer

PPP3, PPP1 = "hecrl_envs:HECRL/PPP-Cube-3-v0", "hecrl_envs:HECRL/PPP-Cube-1-v0"
TARGETS = {"a": 1.7, "b": 1.5}
SELECTION_TARGET = 0.6


def normalizer(features: int) -> ObsNormalizer:
    return ObsNormalizer(np.zeros(features), np.ones(features))


def dlp_encoder(folder: Path) -> dict:
    """An untrained DLP checkpoint (paper architecture, K = 20) and the latent-dataset entry naming it."""
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = make_encoder("dlp", {"num_particles": 20})
    path = save_checkpoint(folder / "dlp.pt", model, step=0, env_id=PPP1, views=2)
    frozen = FrozenEncoder(model, "cpu", "fp32")
    return {
        "checkpoint": str(path),
        "sha256": file_sha256(path),
        "kind": "dlp",
        "num_particles": 20,
        **frozen.settings(),
    }


def cases(folder: Path, steps: dict[str, int]) -> dict:
    """name -> (agent, env_id, env_kwargs, max_steps, encoder entry)."""
    state = {"obs_type": "state"}
    image_eit = EITConfig(views=2, particle_split=True)
    return {
        "a": ("GCIQL, PPP-Cube-3 state", GCIQL((4, 13), 5, normalizer(13)), PPP3, state, steps["a"], None),
        "b": (
            "EC-SGIQL (N = 256), PPP-Cube-3 state",
            ECSGIQL((4, 13), 5, normalizer(13), sgiql=SGIQLConfig(num_samples=256)),
            PPP3,
            state,
            steps["b"],
            None,
        ),
        "c": (
            "EC-IQL, PPP-Cube-1 pixels through DLP",
            ECIQL((40, 14), 5, normalizer(14), eit=image_eit),
            PPP1,
            {"obs_type": "pixels"},
            steps["c"],
            dlp_encoder(folder),
        ),
    }


def episodes_per_second(case, episodes: int, num_envs: int, threads: int) -> float:
    _, agent, env_id, kwargs, max_steps, encoder = case
    config = EvalConfig(
        episodes=episodes, max_steps=max_steps, videos=0, num_envs=num_envs, policy_threads=threads
    )
    started = time.perf_counter()
    with torch.no_grad():
        metrics = evaluate(agent, env_id, kwargs, config, encoder=encoder)
    assert metrics["episodes"] == episodes
    return episodes / (time.perf_counter() - started)


def selection_agent(rows: int):
    agent = ECSGIQL((4, 13), 5, normalizer(13), sgiql=SGIQLConfig(num_samples=256))
    s = agent.prepare(np.random.default_rng(0).normal(size=(rows, 4, 13)).astype(np.float32))
    agent.reset_episode(np.arange(rows))
    return agent, s


def selection_ms(rows: int, reps: int, threads: int) -> float:
    """Milliseconds of one Algorithm 1 call (N = 256) for ``rows`` rows."""
    torch.set_num_threads(threads)
    agent, s = selection_agent(rows)
    agent.propose_subgoals(s, s, np.arange(rows))  # warm-up
    started = time.perf_counter()
    for _ in range(reps):
        agent.propose_subgoals(s, s, np.arange(rows))
    return (time.perf_counter() - started) / reps * 1e3


def selection_flops(rows: int) -> int:
    """Matmul and attention FLOPs of one Algorithm 1 call for ``rows`` rows (torch's FLOP counter): the
    work grows with rows x N, so batching rows can only save per-call overhead."""
    agent, s = selection_agent(rows)
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        agent.propose_subgoals(s, s, np.arange(rows))
    return counter.get_total_flops()


def matmul_rate(n: int = 2048, reps: int = 10) -> float:
    """float32 FLOP/s of an n x n matmul at the current thread count: the machine's dense limit."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    started = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=None, help="per evaluation (default: 2 x 2 x cores)")
    parser.add_argument("--rounds", type=int, default=2, help="turns of every configuration")
    parser.add_argument("--steps", type=float, default=1.0, help="scale the episode lengths (400 / 200 / 60)")
    parser.add_argument("--quick", action="store_true", help="short episodes, one round, print only")
    args = parser.parse_args()
    tuned = tune_malloc()
    cores = cpu_count()
    episodes = args.episodes or 4 * cores  # a multiple of every parallel num_envs
    scale = 0.25 if args.quick else args.steps
    steps = {name: max(1, round(scale * full)) for name, full in {"a": 400, "b": 200, "c": 60}.items()}
    rounds = 1 if args.quick else args.rounds
    configs = [(1, 1), (1, cores), (cores, 1), (cores, cores), (2 * cores, 1), (2 * cores, cores)]
    started, load_before = time.perf_counter(), os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as folder:
        rates = {}
        all_cases = cases(Path(folder), steps)
        for name, case in all_cases.items():
            for _ in range(rounds):
                for num_envs, threads in configs:
                    rate = episodes_per_second(case, episodes, num_envs, threads)
                    key = (name, num_envs, threads)
                    rates[key] = max(rates.get(key, 0.0), rate)
                    print(
                        f"({name}) num_envs={num_envs} policy threads={threads}: {rate:.3f} episodes/s",
                        flush=True,
                    )
        titles = {name: case[0] for name, case in all_cases.items()}
    thread_counts = (1, cores) if cores > 1 else (1,)
    selection = {
        (r, t): selection_ms(r, 2 if args.quick else 5, t) for t in thread_counts for r in (1, 4, 16)
    }
    work = {r: selection_flops(r) for r in (1, 4, 16)}
    limit = {}
    for t in thread_counts:
        torch.set_num_threads(t)
        limit[t] = matmul_rate()

    lines = [
        "| case | steps per episode | num_envs | policy threads | episodes/s | vs sequential | target "
        "| status |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, title in titles.items():
        sequential = max(rates[(name, 1, t)] for t in (1, cores))
        best = max(rates[(name, n, t)] for n, t in configs if n > 1)
        for num_envs, threads in configs:
            rate = rates[(name, num_envs, threads)]
            target, status = "", ""
            if num_envs > 1 and rate == best and name in TARGETS:
                target = f">= {TARGETS[name]}x (best parallel)"
                status = "PASS" if rate / sequential >= TARGETS[name] else "MISS"
            lines.append(
                f"| ({name}) {title} | {steps[name]} | {num_envs} | {threads} | {rate:.3f} | "
                f"{rate / sequential:.2f}x | {target} | {status} |"
            )
    lines += [
        "",
        "| subgoal selection (N = 256) | torch threads | ms per call | ms per row | per row vs R = 1 "
        "| ms per env-step (/ 25) | GFLOP per row | ms per row at the matmul limit | / limit | target "
        "| status |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (rows, threads), ms in selection.items():
        ratio = ms / rows / selection[(1, threads)]
        target, status = "", ""
        if rows == 4:
            target, status = f"<= {SELECTION_TARGET}x", "PASS" if ratio <= SELECTION_TARGET else "MISS"
        gflop = work[rows] / rows / 1e9
        floor = work[rows] / rows / limit[threads] * 1e3
        lines.append(
            f"| R = {rows} | {threads} | {ms:.1f} | {ms / rows:.1f} | {ratio:.2f}x | {ms / rows / 25:.2f} "
            f"| {gflop:.1f} | {floor:.0f} | {ms / rows / floor:.1f}x | {target} | {status} |"
        )
    text = "\n".join(lines)
    print(text)
    if not args.quick:
        load_after = os.getloadavg()[0]
        shared = (
            "above the core count: other jobs shared the machine"
            if max(load_before, load_after) > cores
            else "not above the core count, its own env workers included"
        )
        extra = (
            f"{episodes} episodes per evaluation; best of {rounds} rounds taken in turns; run time "
            f"{time.perf_counter() - started:.0f} s; 1-minute load average {load_before:.1f} at the start, "
            f"{load_after:.1f} at the end ({shared})",
            "untrained agents of the paper's sizes (GCIQL 4 x 512 MLPs; EIT d = 64, diffuser 8 layers); "
            "(c) an untrained DLP (paper architecture, K = 20 per view, fp32): the cost of a step, not a "
            "result",
            "env workers single-threaded (OMP/MKL/OpenBLAS/llvmpipe = 1); vs sequential: against the faster "
            "num_envs = 1 run; videos off",
            "selection: one Algorithm 1 call for R rows (N candidates each), mean of 5 calls; its matmul "
            "and attention FLOPs counted by torch.utils.flop_counter; the matmul limit: a 2048^2 float32 "
            "matmul measured in this run, per thread count ("
            + ", ".join(f"{t} threads {r / 1e9:.0f} GFLOP/s" for t, r in limit.items())
            + ")",
            f"malloc tuned (hecrl_agents.malloc): {tuned}; "
            f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')}",
        )
        append_section("bench_eval.py", machine_info(("torch", "gymnasium", "mujoco")), text, extra)


if __name__ == "__main__":
    main()
