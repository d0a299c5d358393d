"""Speed and render-quality benchmark of HECRL/PPP-Cube-3, with OGBench's cube-triple as a reference.

What is measured (all in one run, on the same machine):

1. Our state step: ``env.step`` per second of ``gym.make("HECRL/PPP-Cube-3-v0", obs_type="state")``
   (what users get, wrappers included) and of ``env.unwrapped``; random actions in [-1, 1] from a seeded
   generator, a reset every 500 steps (resets are not timed).
2. Our pixel step: the same with ``obs_type="pixels"`` (two 128x128 views, ``render_quality="fast"``).
3. The raw two-camera render, ``env.unwrapped.render_views()``, on the pixel env. A pixel step should cost
   about a state step plus one render: target pixel / (state + render) <= 1.1.
4. The physics floor: 25 x one ``mujoco.mj_step`` (a control step is 25 physics substeps), timed by
   replaying the very transitions of the step loop on a copy of the state (same state, same controls).
   Everything above the floor is Python (IK, observation, info): target state / floor <= 1.25.
5. OGBench's ``cube-triple-v0`` (state observations, 25 substeps of 2 ms as well), timed the same way:
   target ours >= OGBench (steps per second). Its step / its own physics floor is shown for context.
6. Render quality: the mean absolute pixel difference (0-255, over all pixels, channels and both views)
   between ``render_quality="fast"`` and ``"full"`` for the same states (two pixel envs, same seed, same
   actions), and the time of one full-quality two-view render against a fast one.

Timings on shared machines are noisy, so absolute numbers only describe this run; what we compare across
runs are the ratios, each measured between quantities timed in the same run. To keep them honest the
timings 1-5 take turns of 100 steps (all of them on the same seeds and actions), each ratio is computed
per turn, and the table reports medians over turns, so a slow spell of the machine hits both sides of a
ratio alike and a hiccup does not move the result.

    .venv/bin/python benchmarks/bench_cube_env.py          # full run (~2 min), recorded in docs/benchmarks.md
    .venv/bin/python benchmarks/bench_cube_env.py --quick  # smoke run (~20 s), records nothing
"""

from __future__ import annotations

import os

# MuJoCo picks its GL backend when first imported; hecrl_envs defaults it to EGL when headless, but the
# import sorter puts hecrl_envs (first party) after mujoco, so do the same here, before any import of mujoco.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

import argparse  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import ogbench  # noqa: E402, F401  (registers cube-triple-v0)
from report import append_section, machine_info  # noqa: E402  (benchmarks/report.py)

import hecrl_envs  # noqa: E402, F401  (registers the HECRL/ ids)

OUR_ID = "HECRL/PPP-Cube-3-v0"
OGBENCH_ID = "cube-triple-v0"
RESET_EVERY = 500
TURN = 100  # steps per turn: the measurements take turns, 100 steps each
N_SUBSTEPS = 25
NOTE = (
    f"Times: medians over turns of {TURN} steps; ratios: medians of per-turn ratios (the measurements take "
    "turns on the same seeds and actions)."
)

# OGBench's action space is built from float64 control ranges; gymnasium warns on every make.
warnings.filterwarnings("ignore", message=".*precision lowered by casting to float32.*")


# ----- timing helpers -----
# A timed task: given a reset seed (None: go on with the current episode) and a turn's actions, run the
# turn and return the seconds it took.
Task = Callable[[int | None, np.ndarray], float]


def warm_up(env: gym.Env, seed: int, steps: int = 20) -> None:
    """First reset/step/render pay one-off costs (model compile, env checker, GL context)."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step(rng.uniform(-1.0, 1.0, 5).astype(np.float32))


def step_task(env: gym.Env) -> Task:
    """Time ``env.step`` over the turn's actions (a reset before them is not timed)."""

    def run(seed: int | None, actions: np.ndarray) -> float:
        if seed is not None:
            env.reset(seed=seed)
        t0 = time.perf_counter()
        for action in actions:
            env.step(action)
        return time.perf_counter() - t0

    return run


def render_task(env: gym.Env) -> Task:
    """Time one raw ``render_views()`` per action of the turn, on the env's current state (no stepping)."""

    def run(seed: int | None, actions: np.ndarray) -> float:
        t0 = time.perf_counter()
        for _ in actions:
            env.unwrapped.render_views()
        return time.perf_counter() - t0

    return run


def floor_task(env: gym.Env, model: mujoco.MjModel, data: mujoco.MjData) -> Task:
    """Time the env's physics alone: each transition of the turn replayed as 25 single ``mj_step`` calls.

    Before each (untimed) ``env.step`` the state is copied; afterwards the copy gets the controls the step
    set and is stepped 25 times. With the same seeds and actions as the step tasks, the floor is measured
    on exactly the transitions the step loops time.
    """
    scratch = mujoco.MjData(model)

    def run(seed: int | None, actions: np.ndarray) -> float:
        if seed is not None:
            env.reset(seed=seed)
        total = 0.0
        for action in actions:
            mujoco.mj_copyData(scratch, model, data)
            env.step(action)
            scratch.ctrl[:] = data.ctrl
            t0 = time.perf_counter()
            for _ in range(N_SUBSTEPS):
                mujoco.mj_step(model, scratch)
            total += time.perf_counter() - t0
        return total

    return run


def run_interleaved(tasks: dict[str, Task], n_steps: int, seed: int) -> dict[str, np.ndarray]:
    """Seconds per action of each task, one value per turn of ``TURN`` actions.

    The tasks take turns (all of them on turn k, then all on turn k + 1), so a slow spell of the machine
    hits the quantities of one turn alike; episodes restart (untimed reset) every ``RESET_EVERY`` steps.
    """
    actions = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_steps, 5)).astype(np.float32)
    times: dict[str, list[float]] = {name: [] for name in tasks}
    for start in range(0, n_steps, TURN):
        turn = actions[start : start + TURN]
        reset_seed = seed + start // RESET_EVERY if start % RESET_EVERY == 0 else None
        for name, task in tasks.items():
            times[name].append(task(reset_seed, turn) / len(turn))
    return {name: np.array(t) for name, t in times.items()}


# ----- render quality -----
def render_quality_diff(
    seeds: list[int], n_steps: int, n_full_timed: int
) -> tuple[float, list[float], float]:
    """Mean |fast - full| per seed over the same states, and seconds per full-quality two-view render."""
    fast = gym.make(OUR_ID, obs_type="pixels", render_quality="fast")
    full = gym.make(OUR_ID, obs_type="pixels", render_quality="full")
    diffs = []
    for seed in seeds:
        fast.reset(seed=seed)
        full.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(n_steps):
            action = rng.uniform(-1.0, 1.0, 5).astype(np.float32)
            fast.step(action)
            full.step(action)
        if not np.array_equal(fast.unwrapped.data.qpos, full.unwrapped.data.qpos):
            raise RuntimeError("fast and full envs diverged: render quality must not change the physics")
        a = fast.unwrapped.render_views().astype(np.int16)
        b = full.unwrapped.render_views().astype(np.int16)
        diffs.append(float(np.abs(a - b).mean()))
    full.unwrapped.render_views()  # warm (the GL context exists already, after the steps above)
    t0 = time.perf_counter()
    for _ in range(n_full_timed):
        full.unwrapped.render_views()
    full_time = (time.perf_counter() - t0) / n_full_timed
    fast.close()
    full.close()
    return float(np.mean(diffs)), diffs, full_time


# ----- report -----
def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.3f} ms"


def rate(seconds_per_step: float) -> str:
    return f"{1.0 / seconds_per_step:,.0f} steps/s ({ms(seconds_per_step)})"


def status(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument(
        "--steps", type=int, default=2000, help="timed env steps per measurement (default 2000)"
    )
    parser.add_argument("--no-append", action="store_true", help="only print, do not append")
    parser.add_argument(
        "--quick", action="store_true", help="short smoke run (200 steps); implies --no-append"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    steps = 200 if args.quick else args.steps
    if steps < 1:
        parser.error("--steps must be >= 1")
    quality_seeds = [0] if args.quick else [0, 1, 2]
    quality_steps = 5 if args.quick else 20
    n_full_timed = 2 if args.quick else 5
    seed = args.seed
    t_start = time.perf_counter()

    print(f"Building envs and warming up (steps={steps}) ...", flush=True)
    ours = gym.make(OUR_ID, obs_type="state")
    ours_raw = gym.make(OUR_ID, obs_type="state").unwrapped
    ours_floor = gym.make(OUR_ID, obs_type="state")
    pixels = gym.make(OUR_ID, obs_type="pixels")
    theirs = gym.make(OGBENCH_ID)
    theirs_raw = gym.make(OGBENCH_ID).unwrapped
    theirs_floor = gym.make(OGBENCH_ID)
    envs = (ours, ours_raw, ours_floor, pixels, theirs, theirs_raw, theirs_floor)
    for env in envs:
        warm_up(env, seed)

    print(f"Timing (the measurements take turns, {TURN} steps each) ...", flush=True)
    tasks = {
        "ours": step_task(ours),
        "ours_raw": step_task(ours_raw),
        "floor_ours": floor_task(ours_floor, ours_floor.unwrapped.model, ours_floor.unwrapped.data),
        "theirs": step_task(theirs),
        "theirs_raw": step_task(theirs_raw),
        "floor_theirs": floor_task(theirs_floor, theirs_floor.unwrapped._model, theirs_floor.unwrapped._data),
        "pixel": step_task(pixels),
        "render": render_task(pixels),
    }
    t = run_interleaved(tasks, steps, seed)
    print("Comparing fast and full render quality ...", flush=True)
    diff, diffs, full_render = render_quality_diff(
        [seed + s for s in quality_seeds], quality_steps, n_full_timed
    )
    for env in envs:
        env.close()

    # Times: the median over turns. Ratios: the median of the per-turn ratios (quantities timed together).
    med = {name: float(np.median(v)) for name, v in t.items()}
    pixel_ratio = float(np.median(t["pixel"] / (t["ours"] + t["render"])))
    floor_ratio = float(np.median(t["ours"] / t["floor_ours"]))
    theirs_floor_ratio = float(np.median(t["theirs"] / t["floor_theirs"]))
    floor_vs_floor = float(np.median(t["floor_ours"] / t["floor_theirs"]))
    ours_vs_theirs = float(np.median(t["theirs"] / t["ours"]))  # ours / theirs in steps per second
    pixel_step, render = med["pixel"], med["render"]
    rows = [
        ("Our state step, `gym.make`", rate(med["ours"]), "", ""),
        ("Our state step, `env.unwrapped`", rate(med["ours_raw"]), "", ""),
        (
            "Our pixel step, `gym.make` (2 x 128x128, fast)",
            rate(pixel_step),
            ">= 50 steps/s",
            status(1.0 / pixel_step >= 50),
        ),
        ("Raw two-view render, `render_views()` (fast)", ms(render), "", ""),
        (
            "pixel step / (state step + raw render)",
            f"{pixel_ratio:.3f}",
            "<= 1.1",
            status(pixel_ratio <= 1.1),
        ),
        ("Our physics floor, 25 x `mj_step`", ms(med["floor_ours"]), "", ""),
        ("Our state step / our physics floor", f"{floor_ratio:.3f}", "<= 1.25", status(floor_ratio <= 1.25)),
        (f"OGBench `{OGBENCH_ID}` step, `gym.make`", rate(med["theirs"]), "", ""),
        (f"OGBench `{OGBENCH_ID}` step, `env.unwrapped`", rate(med["theirs_raw"]), "", ""),
        ("OGBench physics floor, 25 x `mj_step`", ms(med["floor_theirs"]), "", ""),
        ("OGBench step / OGBench physics floor", f"{theirs_floor_ratio:.3f}", "(context)", ""),
        ("Our physics floor / OGBench physics floor", f"{floor_vs_floor:.3f}", "(context)", ""),
        (
            "Ours / OGBench, state steps per second",
            f"{ours_vs_theirs:.3f}",
            ">= 1.0",
            status(ours_vs_theirs >= 1.0),
        ),
        ("Full-quality two-view render", ms(full_render), "", ""),
        ("Full / fast render time", f"{full_render / render:.1f}", "(context)", ""),
        (
            f"Mean abs pixel diff fast vs full (0-255, {len(diffs)} seeds x {quality_steps} steps)",
            f"{diff:.2f} (per seed: {', '.join(f'{d:.2f}' for d in diffs)})",
            "(context)",
            "",
        ),
    ]
    table = "\n".join(
        ["| Measurement | Value | Target | Status |", "|---|---|---|---|"]
        + [f"| {name} | {value} | {target} | {verdict} |" for name, value, target, verdict in rows]
    )
    elapsed = time.perf_counter() - t_start
    print()
    print(table)
    print(f"\n{NOTE}\n({elapsed:.0f} s in all)")

    if args.no_append or args.quick:
        return
    info = machine_info(("mujoco", "gymnasium", "numpy", "ogbench"))
    extra = (f"steps per measurement: {steps}; reset every {RESET_EVERY}; run time {elapsed:.0f} s",)
    append_section("bench_cube_env.py", info, f"{table}\n\n{NOTE}", extra)


if __name__ == "__main__":
    main()
