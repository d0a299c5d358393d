"""Speed of HECRL/Scene-v0 beside OGBench's scene env, and what the Scene collector does per 1000 steps.

What is measured (all in one run, on the same machine):

1. ``env.step`` per second of ``gym.make("HECRL/Scene-v0")`` (task mode, wrappers included) with state and
   with pixel observations (one 128 x 128 front view, ``render_quality="fast"``, and ``"full"``: MuJoCo's
   shadows, reflections and multisampling on the full meshes, the way OGBench renders).
2. The same for OGBench's ``scene-v0`` (its state vector) and ``visual-scene-v0`` (128 x 128 pixels, as
   the reference configures it), the envs HECRL's Scene derives from.
3. The collector: over ``--episodes`` episodes of 1000 steps, how many subtasks of each type it starts and
   completes (the subtask's goal holds when its oracle finishes), per 1000 steps.

Random actions in [-1, 1] from a seeded generator; the four envs take turns of 50 steps so that a slow
spell of the machine hits all of them; times are medians over turns.

    .venv/bin/python benchmarks/bench_scene_env.py          # full run (~4 min), into docs/benchmarks.md
    .venv/bin/python benchmarks/bench_scene_env.py --quick  # smoke run, records nothing
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

import argparse  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections import Counter  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import ogbench  # noqa: E402, F401  (registers scene-v0 and visual-scene-v0)
from report import append_section, machine_info  # noqa: E402  (benchmarks/report.py)

import hecrl_envs  # noqa: E402, F401
from hecrl_envs.scene.collector import SUBTASK_TYPES  # noqa: E402

TURN = 50


def make_envs() -> dict[str, gym.Env]:
    warnings.filterwarnings("ignore")
    return {
        "Scene-v0 state (ours)": gym.make("HECRL/Scene-v0", obs_type="state"),
        "Scene-v0 pixels (ours)": gym.make("HECRL/Scene-v0", obs_type="pixels"),
        "Scene-v0 pixels, full render quality (ours)": gym.make(
            "HECRL/Scene-v0", obs_type="pixels", render_quality="full"
        ),
        "OGBench scene-v0 state": gym.make("scene-v0", max_episode_steps=1000),
        "OGBench visual-scene-v0 pixels": gym.make(
            "visual-scene-v0", width=128, height=128, max_episode_steps=1000
        ),
    }


def step_rates(turns: int) -> dict[str, float]:
    envs = make_envs()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (TURN, 5)).astype(np.float32)
    times: dict[str, list[float]] = {name: [] for name in envs}
    for k, env in enumerate(envs.values()):
        env.reset(seed=k)
        for action in actions[:5]:  # warm-up: first renders, caches
            env.step(action)
    for turn in range(turns):
        for name, env in envs.items():
            env.reset(seed=turn)
            start = time.perf_counter()
            for action in actions:
                env.step(action)
            times[name].append((time.perf_counter() - start) / TURN)
    for env in envs.values():
        env.close()
    return {name: 1.0 / float(np.median(t)) for name, t in times.items()}


def collector_rates(episodes: int) -> tuple[Counter, Counter, int]:
    env = gym.make("HECRL/Scene-v0", mode="data_collection")
    started, completed, steps = Counter(), Counter(), 0
    for k in range(episodes):
        obs, _ = env.reset(seed=k)
        policy = env.unwrapped.scripted_policy(k)
        policy.reset()
        for _ in range(policy.episode_length):
            obs, *_ = env.step(policy(obs))
            steps += 1
        started += policy.stats["started"]
        completed += policy.stats["completed"]
    return started, completed, steps


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--turns", type=int, default=6)
    parser.add_argument("--episodes", type=int, default=20, help="collector episodes of 1000 steps")
    parser.add_argument("--quick", action="store_true", help="2 turns, 2 episodes, print only")
    args = parser.parse_args()
    turns, episodes = (2, 2) if args.quick else (args.turns, args.episodes)
    rates = step_rates(turns)
    ours_state, ours_px = rates["Scene-v0 state (ours)"], rates["Scene-v0 pixels (ours)"]
    og_state, og_px = rates["OGBench scene-v0 state"], rates["OGBench visual-scene-v0 pixels"]
    rows = ["| env | steps/s |", "|---|---|"] + [f"| {name} | {rate:.0f} |" for name, rate in rates.items()]
    full_px = rates["Scene-v0 pixels, full render quality (ours)"]
    rows += [
        "",
        f"ours / OGBench: state {ours_state / og_state:.2f}, pixels {ours_px / og_px:.1f} "
        f"(full render quality: {full_px / og_px:.1f})",
        "",
    ]
    started, completed, steps = collector_rates(episodes)
    per = 1000 / steps
    rows += [
        f"Collector, {episodes} episodes x 1000 steps (default settings), per 1000 steps:",
        "",
        "| subtask | started | completed | completed / started |",
        "|---|---|---|---|",
    ]
    for kind in SUBTASK_TYPES:
        ratio = completed[kind] / started[kind] if started[kind] else float("nan")
        rows.append(f"| {kind} | {started[kind] * per:.2f} | {completed[kind] * per:.2f} | {ratio:.2f} |")
    total_s, total_c = sum(started.values()), sum(completed.values())
    rows.append(f"| all | {total_s * per:.2f} | {total_c * per:.2f} | {total_c / total_s:.2f} |")
    table = "\n".join(rows)
    print(table)
    if not args.quick:
        extra = (f"step rates: medians over {turns} turns of {TURN} random-action steps per env",)
        append_section("bench_scene_env.py", machine_info(("mujoco", "ogbench")), table, extra)


if __name__ == "__main__":
    main()
