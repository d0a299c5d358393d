"""env.step per second of Push-Tetris-3 (state and pixels) beside LeRobot's Push-T (the gym-pusht package).

gym-pusht needs pymunk < 7, so it cannot share our environment: the script runs it in an ephemeral
uv environment (``uv run --no-project --with gym-pusht``) and reads its numbers back, in the same run.
Both take random actions; both produce 128 x 128 images in pixel mode.

    uv run python benchmarks/bench_tetris_env.py          # records the run (benchmarks/report.py)
    uv run python benchmarks/bench_tetris_env.py --quick  # fewer steps, prints only
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time

import numpy as np

PEER_VERSION = "0.1.8"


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


def interaction_rate(episodes: int) -> float:
    """Fraction of steps in which the collector moved some block (>= 3 px), 3 objects, 400-step episodes."""
    import gymnasium as gym

    import hecrl_envs  # noqa: F401

    env = gym.make("HECRL/Push-Tetris-3-v0")
    moved = total = 0
    for k in range(episodes):
        obs, _ = env.reset(seed=k)
        policy = env.unwrapped.scripted_policy(k)
        policy.reset()
        for _ in range(policy.episode_length):
            obs, _, _, _, info = env.step(policy(obs))
            moved += info["was_agent_object_interaction"]
            total += 1
    return moved / total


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
    parser.add_argument("--quick", action="store_true", help="300 steps, print only")
    parser.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)  # inside the peer's env
    args = parser.parse_args()
    steps = 300 if args.quick else args.steps
    if args.peer:
        print(json.dumps(peer(steps)))
        return
    results = {"Push-Tetris-3 (ours)": ours(steps)}
    uv = shutil.which("uv")
    if uv is None:
        print("uv not found: the gym-pusht peer is skipped", file=sys.stderr)
    else:
        command = [
            uv,
            "run",
            "--no-project",
            "--with",
            f"gym-pusht=={PEER_VERSION}",
            "python",
            __file__,
            "--peer",
        ]
        done = subprocess.run(command + ["--steps", str(steps)], capture_output=True, text=True)
        if done.returncode:
            print(done.stderr[-2000:], file=sys.stderr)
        else:
            results[f"Push-T (gym-pusht {PEER_VERSION})"] = json.loads(done.stdout.strip().splitlines()[-1])
    rows = ["| env | state steps/s | pixel steps/s |", "|---|---|---|"]
    rows += [f"| {name} | {r['state']:.0f} | {r['pixels']:.0f} |" for name, r in results.items()]
    ours_px = results["Push-Tetris-3 (ours)"]["pixels"]
    peers = [r["pixels"] for name, r in results.items() if "ours" not in name]
    verdict = f"ours / peer, pixels: {ours_px / peers[0]:.2f} (target > 1)" if peers else "peer not measured"
    episodes = 3 if args.quick else 20
    interaction = interaction_rate(episodes)
    rows.append("")
    rows.append(f"Collector interaction rate (3 objects, {episodes} episodes x 400 steps): {interaction:.3f}")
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
