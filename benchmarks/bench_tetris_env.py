"""env.step per second of Push-Tetris-3 (state and pixels) beside LeRobot's Push-T (the gym-pusht package),
and the constrained-random collector's interaction rate under our pymunk and under the reference's.

gym-pusht needs pymunk < 7, so it cannot share our environment: the script runs it in an ephemeral
uv environment (``uv run --no-project --with gym-pusht``) and reads its numbers back, in the same run.
Both take random actions; both produce 128 x 128 images in pixel mode. The interaction rate is measured
twice in the same run: with our pymunk 7 and, in another ephemeral environment, with our env on the
reference's pymunk 6.8.0 (only the engine differs).

    uv run python benchmarks/bench_tetris_env.py          # records the run (benchmarks/report.py)
    uv run python benchmarks/bench_tetris_env.py --quick  # fewer steps, prints only
    uv run python benchmarks/bench_tetris_env.py --quick --episodes 50  # the rate as in the full run
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

PEER_VERSION = "0.1.8"
REFERENCE_PYMUNK = "6.8.0"  # the reference's pin
# What the Push-Tetris env imports, for the ephemeral pymunk-6 environment (our package pins pymunk 7).
TETRIS_RUNTIME = ("numpy", "gymnasium==1.4.0", "gymnasium-robotics==1.4.2", "opencv-python-headless")
ENVS_SRC = Path(__file__).resolve().parents[1] / "packages" / "hecrl-envs" / "src"


def rate(env, steps: int, sample) -> float:
    env.reset(seed=0)
    for _ in range(20):
        env.step(sample())
    t0 = time.perf_counter()
    for k in range(steps):
        _, _, terminated, truncated, _ = env.step(sample())
        if terminated or truncated:
            env.reset(seed=k)
    return steps / (time.perf_counter() - t0)


def ours(steps: int) -> dict:
    import gymnasium as gym

    import hecrl_envs  # noqa: F401

    rng = np.random.default_rng(0)
    out = {}
    for obs_type in ("state", "pixels"):
        env = gym.make("HECRL/Push-Tetris-3-v0", obs_type=obs_type).unwrapped
        out[obs_type] = rate(env, steps, lambda: rng.uniform(-1, 1, 2))
    return out


def interaction_rates(episodes: int) -> dict:
    """Fraction of collector steps (3 objects, 400-step episodes) in which some block moved: by at least
    3 px L1 (the env's ``was_agent_object_interaction``, the reference's definition) and by more than
    0.1 px (any push at all)."""
    import gymnasium as gym
    import pymunk

    import hecrl_envs  # noqa: F401

    env = gym.make("HECRL/Push-Tetris-3-v0")
    moved, pushed = [], []  # per step
    for k in range(episodes):
        obs, _ = env.reset(seed=k)
        policy = env.unwrapped.scripted_policy(k)
        for _ in range(policy.episode_length):
            before = env.unwrapped.block_poses[:, :2]
            obs, _, _, _, info = env.step(policy(obs))
            moved.append(info["was_agent_object_interaction"])
            pushed.append(np.abs(env.unwrapped.block_poses[:, :2] - before).sum(axis=1).max() > 0.1)
    per_episode = np.reshape(moved, (episodes, -1)).mean(axis=1)
    return {
        "pymunk": pymunk.version,
        ">= 3 px": float(np.mean(moved)),
        "> 0.1 px": float(np.mean(pushed)),
        "episodes": [float(per_episode.min()), float(per_episode.max()), float(per_episode.std())],
    }


def ephemeral(uv: str, packages: tuple[str, ...], args: list[str], pythonpath: Path | None = None):
    """Run this script with ``args`` in an ephemeral uv environment of ``packages``; its last stdout line
    as JSON, or None (with the error printed) if it failed."""
    command = [uv, "run", "--no-project"] + [f"--with={p}" for p in packages] + ["python", __file__, *args]
    env = dict(os.environ, PYTHONPATH=str(pythonpath)) if pythonpath else None
    done = subprocess.run(command, capture_output=True, text=True, env=env)
    if done.returncode:
        print(done.stderr[-2000:], file=sys.stderr)
        return None
    return json.loads(done.stdout.strip().splitlines()[-1])


def peer(steps: int) -> dict:
    import gym_pusht  # noqa: F401
    import gymnasium as gym

    out = {}
    for obs_type in ("state", "pixels"):
        env = gym.make(
            "gym_pusht/PushT-v0", obs_type=obs_type, observation_width=128, observation_height=128
        ).unwrapped
        out[obs_type] = rate(env, steps, env.action_space.sample)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--episodes", type=int, help="collector episodes for the rate (default 50; quick: 3)")
    parser.add_argument("--quick", action="store_true", help="300 steps, 3 episodes, print only")
    parser.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)  # inside the peer's env
    parser.add_argument("--rates", action="store_true", help=argparse.SUPPRESS)  # inside the pymunk-6 env
    args = parser.parse_args()
    steps = 300 if args.quick else args.steps
    episodes = args.episodes or (3 if args.quick else 50)
    if args.peer:
        print(json.dumps(peer(steps)))
        return
    if args.rates:
        print(json.dumps(interaction_rates(episodes)))
        return
    results = {"Push-Tetris-3 (ours)": ours(steps)}
    rates = [interaction_rates(episodes)]
    uv = shutil.which("uv")
    if uv is None:
        print("uv not found: the gym-pusht peer and the pymunk-6 rate are skipped", file=sys.stderr)
    else:
        peer_result = ephemeral(uv, (f"gym-pusht=={PEER_VERSION}",), ["--peer", "--steps", str(steps)])
        if peer_result is not None:
            results[f"Push-T (gym-pusht {PEER_VERSION})"] = peer_result
        packages = (f"pymunk=={REFERENCE_PYMUNK}", *TETRIS_RUNTIME)
        reference_engine = ephemeral(uv, packages, ["--rates", "--episodes", str(episodes)], ENVS_SRC)
        if reference_engine is not None:
            rates.append(reference_engine)
    rows = ["| env | state steps/s | pixel steps/s |", "|---|---|---|"]
    rows += [f"| {name} | {r['state']:.0f} | {r['pixels']:.0f} |" for name, r in results.items()]
    ours_px = results["Push-Tetris-3 (ours)"]["pixels"]
    peers = [r["pixels"] for name, r in results.items() if "ours" not in name]
    verdict = f"ours / peer, pixels: {ours_px / peers[0]:.2f} (target > 1)" if peers else "peer not measured"
    rows += [
        "",
        f"Collector interaction rate (3 objects, {episodes} episodes x 400 steps; seeds 0..{episodes - 1}):",
        "",
        "| physics engine | some block moved >= 3 px (the env's flag) | per episode: min - max (std) "
        "| some block moved > 0.1 px |",
        "|---|---|---|---|",
    ]
    for r in rates:
        low, high, std = r["episodes"]
        rows.append(
            f"| pymunk {r['pymunk']} | {r['>= 3 px']:.3f} | {low:.3f} - {high:.3f} ({std:.3f}) "
            f"| {r['> 0.1 px']:.3f} |"
        )
    table = "\n".join(rows)
    print(table)
    print(verdict)
    if not args.quick:
        from report import append_section, machine_info  # benchmarks/report.py

        extra = (f"{steps} random-action steps per row after 20 warm-up steps; 128 x 128 images", verdict)
        append_section(
            "bench_tetris_env.py", machine_info(("pymunk", "opencv-python-headless")), table, extra
        )


if __name__ == "__main__":
    main()
