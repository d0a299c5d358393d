"""Throughput benchmark of hecrl-data on HECRL/PPP-Cube-3: collection, storage, samplers, frame streams.

What is measured (all in one run, on the same machine; datasets are written to a temporary directory
under /tmp that is removed at the end):

1. Collection: transitions per second of ``collect(CollectConfig(...))`` (val_fraction=0) for state and
   pixel observations, with 1 and 2 workers. "total" is the whole ``collect`` call, start-up included
   (env compile, worker spawn: what users get); "steady" leaves the start-up out: the transitions of
   the episodes finished after the first ``W`` ones, over the time between the ``W``-th and the last
   episode file's mtime.
2. The single env's raw rate, measured in the same process just before: ``gym.make(id, obs_type=...,
   max_episode_steps=L)`` driven by ``env.unwrapped.scripted_policy(seed)`` in a plain loop (resets and
   ``policy.reset()`` included, as in collection; no dataset writing). Target: collection >= 0.9 x
   workers x single-env rate. For context, ``W`` such plain loops are also run at the same time in ``W``
   processes (started together behind a barrier), which is the most ``W`` workers can get from this
   machine: collection / that rate separates the collector's own cost from the machine's scaling.
   Each mode runs in a fresh process; pixels run twice, once as is and once with ``LP_NUM_THREADS=1``
   (Mesa llvmpipe otherwise starts one render thread per core in every process). Diagnostics: CPU
   seconds of the collecting process and of its workers (``getrusage``), machine-wide busy / steal
   share (``/proc/stat``) and the time of ``write_episode`` (zstd + zip + fsync) on one episode.
3. Storage: bytes per transition on disk (``Dataset.summary()``) and uncompressed (the stored keys'
   bytes: T + 1 frames of every observation key and T values of the others per episode).
4. State sampler: batches of 512 per second from ``GoalConditionedSampler`` (paper defaults) on a state
   dataset of 1000 x 400 transitions (the 2-worker state collection of 1.), against a numpy baseline on
   the same in-RAM arrays: random indices, then obs, next obs, two goal obs, subgoal obs and actions
   gathered (the same gathering without relabelling and rewards). The two take turns of 50 batches;
   the ratio is the median of per-turn ratios.
5. Pixels for encoder training: frames per second from ``FrameStream`` (batch 256, each uint8 batch
   converted to float32 / 255 as a training input step would) on the 2-worker pixel dataset of 1.,
   against the same gather + conversion from all frames held in RAM (and the bare RAM gather); and
   batches per second of the pool-backed ``GoalConditionedSampler`` on pixels (``in_memory=False``).

Timings on shared machines are noisy, so absolute numbers only describe this run.

    .venv/bin/python benchmarks/bench_data.py          # full run (~11 min), recorded in docs/benchmarks.md
    .venv/bin/python benchmarks/bench_data.py --quick  # smoke run (~1.5 min), records nothing
"""

from __future__ import annotations

import os

# MuJoCo picks its GL backend when first imported; set it before anything imports mujoco.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from report import append_section, machine_info  # noqa: E402  (benchmarks/report.py)

import hecrl_envs  # noqa: E402, F401  (registers the HECRL/ ids)
from hecrl_data.collect import CollectConfig, collect  # noqa: E402
from hecrl_data.dataset import Dataset  # noqa: E402
from hecrl_data.episode_file import write_episode  # noqa: E402
from hecrl_data.pool import FrameStream  # noqa: E402
from hecrl_data.sampler import GoalConditionedSampler, SamplerConfig  # noqa: E402

ENV_ID = "HECRL/PPP-Cube-3-v0"
TARGET = 0.9
STATE_BATCH = 512
PIXEL_BATCH = 256
TURN = 50  # sampler batches per turn (sampler and baseline take turns)


@dataclass
class Plan:
    """Sizes of one run (full or quick)."""

    loop_seconds: float  # plain-loop measurements (single env, W parallel loops)
    state_w1: tuple[int, int]  # (episodes, steps)
    state_w2: tuple[int, int]  # also the sampler's dataset
    pixel_w1: tuple[int, int]
    pixel_w2: tuple[int, int]
    time_seconds: float  # each sampler / stream timing
    write_reps: dict[str, int]


FULL = Plan(10.0, (70, 400), (1000, 400), (8, 400), (16, 400), 8.0, {"state": 20, "pixels": 3})
QUICK = Plan(2.0, (3, 100), (20, 400), (2, 50), (6, 50), 2.0, {"state": 3, "pixels": 1})


# ----- plain env loops -----
def plain_loop(mode: str, length: int, seconds: float, seed: int, barrier=None) -> tuple[int, float]:
    """Steps of the scripted policy in ``seconds`` (resets included), after an untimed warm-up."""
    env = gym.make(ENV_ID, obs_type=mode, max_episode_steps=length)
    policy = env.unwrapped.scripted_policy(seed)
    obs, _ = env.reset(seed=seed)
    policy.reset()
    for _ in range(20):  # first steps pay one-off costs (GL context, first render)
        obs, *_ = env.step(policy(obs))
    if barrier is not None:
        barrier.wait()
    episode, steps = 1, 0
    obs, _ = env.reset(seed=seed + episode)
    policy.reset()
    t0 = time.perf_counter()
    end = t0 + seconds
    while True:
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        steps += 1
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
            policy.reset()
        if time.perf_counter() >= end:
            break
    elapsed = time.perf_counter() - t0
    env.close()
    return steps, elapsed


def _parallel_loop(mode, length, seconds, seed, barrier, results) -> None:
    results.put(plain_loop(mode, length, seconds, seed, barrier))


def parallel_loops(mode: str, length: int, seconds: float, n: int) -> float:
    """Summed steps per second of ``n`` plain loops run at once, one per process."""
    ctx = multiprocessing.get_context("spawn")
    barrier, results = ctx.Barrier(n), ctx.Queue()
    procs = [
        ctx.Process(target=_parallel_loop, args=(mode, length, seconds, 100 + k, barrier, results))
        for k in range(n)
    ]
    for p in procs:
        p.start()
    out = [results.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    return sum(steps / elapsed for steps, elapsed in out)


# ----- collection -----
def proc_stat() -> np.ndarray:
    """Machine-wide CPU jiffies: user nice system idle iowait irq softirq steal."""
    with open("/proc/stat") as f:
        return np.array(f.readline().split()[1:9], dtype=np.int64)


def timed_collect(mode: str, episodes: int, length: int, workers: int, out: Path) -> dict:
    stat0 = proc_stat()
    self0 = resource.getrusage(resource.RUSAGE_SELF)
    child0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    dataset = collect(
        CollectConfig(
            env=ENV_ID,
            episodes=episodes,
            out=out,
            episode_length=length,
            obs_type=mode,
            workers=workers,
            val_fraction=0.0,
        )
    )
    total = time.perf_counter() - t0
    self1 = resource.getrusage(resource.RUSAGE_SELF)
    child1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    stat = proc_stat() - stat0
    ends = sorted(
        (os.stat(dataset.open_episode(i).path).st_mtime_ns, dataset.episode_length(i))
        for i in dataset.episodes()
    )
    transitions = sum(n for _, n in ends)
    first = min(workers, len(ends) - 1)  # the W-th episode to finish (index W - 1); need one after it
    steady_span = (ends[-1][0] - ends[first - 1][0]) / 1e9 if first >= 1 else 0.0
    steady = sum(n for _, n in ends[first:]) / steady_span if steady_span > 0 else float("nan")
    busy = stat.sum() - stat[3] - stat[4]
    return {
        "path": str(out),
        "episodes": episodes,
        "length": length,
        "workers": workers,
        "transitions": transitions,
        "seconds": total,
        "rate": transitions / total,
        "steady": steady,
        "startup": total - transitions / steady,
        "cpu_main": (self1.ru_utime + self1.ru_stime) - (self0.ru_utime + self0.ru_stime),
        "cpu_workers": (child1.ru_utime + child1.ru_stime) - (child0.ru_utime + child0.ru_stime),
        "machine_busy": float(busy / stat.sum()),
        "machine_steal": float(stat[7] / stat.sum()),
    }


def time_write(dataset_path: str, reps: int, scratch: Path) -> float:
    """Seconds of one ``write_episode`` of the dataset's first episode (median of ``reps``)."""
    arrays = Dataset(dataset_path).episode(0)
    times = []
    for k in range(reps):
        t0 = time.perf_counter()
        write_episode(scratch / f"write-{k}.zip", arrays)
        times.append(time.perf_counter() - t0)
        (scratch / f"write-{k}.zip").unlink()
    return float(np.median(times))


def mode_child(mode: str, runs: list[tuple[int, int, int]], plan: Plan, tmp: str, tag: str) -> None:
    """One mode's collection measurements, in a fresh process; writes its results as JSON."""
    tmp_path = Path(tmp)
    length = runs[0][1]
    steps, elapsed = plain_loop(mode, length, plan.loop_seconds, seed=100)  # seed of parallel loop 0
    result: dict = {"single": steps / elapsed, "collect": [], "parallel": {}}
    for workers in sorted({w for _, _, w in runs if w > 1}):
        result["parallel"][str(workers)] = parallel_loops(mode, length, plan.loop_seconds, workers)
    for episodes, steps_per_episode, workers in runs:
        out = tmp_path / f"{tag}-w{workers}"
        print(f"  collect {tag}: {episodes} x {steps_per_episode}, {workers} worker(s) ...", flush=True)
        result["collect"].append(timed_collect(mode, episodes, steps_per_episode, workers, out))
    last = result["collect"][-1]
    result["write"] = time_write(last["path"], plan.write_reps[mode], tmp_path)
    result["write_length"] = last["length"]
    (tmp_path / f"{tag}.json").write_text(json.dumps(result))


def run_mode(mode: str, runs, plan: Plan, tmp: Path, tag: str, extra_env: dict[str, str]) -> dict:
    ctx = multiprocessing.get_context("spawn")
    saved = {key: os.environ.get(key) for key in extra_env}
    os.environ.update(extra_env)  # a spawned child (and its workers) inherit the environment
    try:
        proc = ctx.Process(target=mode_child, args=(mode, runs, plan, str(tmp), tag))
        proc.start()
        proc.join()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    if proc.exitcode != 0:
        raise RuntimeError(f"the {tag} measurements failed (exit code {proc.exitcode})")
    return json.loads((tmp / f"{tag}.json").read_text())


# ----- storage -----
def storage(path: str) -> tuple[float, float]:
    """(bytes per transition on disk, uncompressed bytes per transition)."""
    dataset = Dataset(path)
    summary = dataset.summary()
    transitions = sum(summary["transitions"].values())
    episodes = sum(summary["episodes_present"].values())
    raw = 0
    for key, spec in dataset.keys().items():
        frame = int(np.prod(spec["shape"], dtype=np.int64)) * np.dtype(spec["dtype"]).itemsize
        raw += frame * (transitions + episodes if key.startswith("observations") else transitions)
    return float(summary["bytes_per_transition"]), raw / transitions


# ----- samplers -----
def state_sampler(path: str, seconds: float) -> dict:
    dataset = Dataset(path)
    t0 = time.perf_counter()
    sampler = GoalConditionedSampler(dataset, SamplerConfig(batch_size=STATE_BATCH), seed=0)
    init = time.perf_counter() - t0
    obs, actions = sampler.observations, sampler.actions
    n_frames, n_actions = len(obs), len(actions)
    rng = np.random.default_rng(1)

    def baseline() -> dict:
        i = rng.integers(0, n_frames - 1, STATE_BATCH)
        g1, g2, sub = rng.integers(0, n_frames, (3, STATE_BATCH))
        return {
            "observations": obs[i],
            "next_observations": obs[i + 1],
            "value_goals": obs[g1],
            "policy_goals": obs[g2],
            "subgoals": obs[sub],
            "actions": actions[rng.integers(0, n_actions, STATE_BATCH)],
        }

    for _ in range(20):
        sampler.sample()
        baseline()
    times: dict[str, list[float]] = {"sampler": [], "baseline": []}
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(times["sampler"]) < 3:
        for name, fn in (("sampler", sampler.sample), ("baseline", baseline)):
            t = time.perf_counter()
            for _ in range(TURN):
                fn()
            times[name].append((time.perf_counter() - t) / TURN)
    s, b = np.array(times["sampler"]), np.array(times["baseline"])
    return {
        "init": init,
        "transitions": int(sampler.lengths.sum()),
        "sampler": float(np.median(s)),
        "baseline": float(np.median(b)),
        "ratio": float(np.median(s / b)),
        "turns": len(s),
    }


def timed_batches(next_batch, seconds: float, warm: int) -> tuple[float, int]:
    """Seconds per batch of ``next_batch()`` over about ``seconds``, after ``warm`` untimed batches."""
    for _ in range(warm):
        next_batch()
    n = 0
    t0 = time.perf_counter()
    while True:
        next_batch()
        n += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds and n >= 3:
            return elapsed / n, n


def to_float(batch: np.ndarray) -> np.ndarray:
    """The training input step: uint8 -> float32 in [0, 1]."""
    x = batch.astype(np.float32)
    x *= 1.0 / 255.0
    return x


def pixel_streams(path: str, seconds: float) -> dict:
    dataset = Dataset(path)
    key = "observations/observation"
    out: dict = {}
    # RAM baseline first, then freed (the stream's reader thread must not overlap other timings).
    frames = dataset.load([key])[0][key]
    out["frames"], out["frame_shape"] = len(frames), list(frames.shape[1:])
    rng = np.random.default_rng(0)

    def gather() -> np.ndarray:
        return frames[rng.integers(len(frames), size=PIXEL_BATCH)]

    out["ram_gather"], _ = timed_batches(gather, seconds, 3)
    out["ram_gather_float"], _ = timed_batches(lambda: to_float(gather()), seconds, 3)
    frames = None  # free the frames held in RAM

    buffer_frames = min(4096, out["frames"])
    stream = FrameStream(dataset, batch_size=PIXEL_BATCH, buffer_frames=buffer_frames, seed=0)
    iterator = iter(stream)
    out["stream_buffer"] = buffer_frames
    out["stream_float"], out["stream_batches"] = timed_batches(lambda: to_float(next(iterator)), seconds, 20)
    stream.close()

    pool_episodes = max(1, min(8, len(dataset) // 2))  # smaller than the dataset, so the pool refreshes
    t0 = time.perf_counter()
    sampler = GoalConditionedSampler(
        dataset,
        SamplerConfig(batch_size=PIXEL_BATCH, pool_episodes=pool_episodes),
        seed=0,
        in_memory=False,
    )
    out["pool_init"] = time.perf_counter() - t0
    out["pool_episodes"] = pool_episodes
    out["pool"], _ = timed_batches(sampler.sample, seconds, 3)
    sampler.pool.close()
    return out


# ----- report -----
def status(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def collection_table(results: dict[str, dict]) -> str:
    rows = [
        "| Mode | LP_NUM_THREADS | Workers | Episodes x steps | Single env | W plain loops at once "
        "| `collect`, total | `collect`, steady | total / (W x single) | steady / (W x single) "
        "| steady / W plain loops |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for res in results.values():
        mode, lp = res["mode"], res["lp"]
        single = res["single"]
        for run in res["collect"]:
            w = run["workers"]
            par = res["parallel"].get(str(w), single if w == 1 else float("nan"))
            total_ratio = run["rate"] / (w * single)
            steady_ratio = run["steady"] / (w * single)
            rows.append(
                f"| {mode} | {lp} | {w} | {run['episodes']} x {run['length']} | {single:,.0f} t/s "
                f"| {par:,.0f} t/s ({par / single:.2f} x single) "
                f"| {run['rate']:,.0f} t/s ({run['seconds']:.1f} s) "
                f"| {run['steady']:,.0f} t/s (start-up {run['startup']:.1f} s) "
                f"| {total_ratio:.3f} {status(total_ratio >= TARGET)} "
                f"| {steady_ratio:.3f} {status(steady_ratio >= TARGET)} "
                f"| {run['steady'] / par:.3f} |"
            )
    return "\n".join(rows)


def diagnostics_rows(results: dict[str, dict]) -> list[tuple[str, str, str, str]]:
    rows = []
    for res in results.values():
        mode, lp = res["mode"], res["lp"]
        label = f"{mode}, LP_NUM_THREADS={lp}"
        episode_seconds = res["write_length"] / res["single"]
        rows.append(
            (
                f"`write_episode`, one {mode} episode of {res['write_length']} steps",
                f"{res['write'] * 1e3:.1f} ms ({res['write'] / episode_seconds:.1%} of its collection "
                "time at the single-env rate)",
                "(context)",
                "",
            )
        )
        for run in res["collect"]:
            w = run["workers"]
            who = "in-process" if w == 1 else f"main process + {w} workers"
            rows.append(
                (
                    f"CPU during `collect`, {label}, W={w} ({who})",
                    f"main {run['cpu_main']:.1f} s, workers {run['cpu_workers']:.1f} s over "
                    f"{run['seconds']:.1f} s wall; machine busy {run['machine_busy']:.0%}, "
                    f"steal {run['machine_steal']:.1%}",
                    "(context)",
                    "",
                )
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--no-append", action="store_true", help="only print, do not append")
    parser.add_argument("--quick", action="store_true", help="short smoke run; implies --no-append")
    parser.add_argument("--keep", action="store_true", help="keep the temporary datasets (prints where)")
    args = parser.parse_args()
    plan = QUICK if args.quick else FULL
    t_start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="bench_data-", dir="/tmp"))
    try:
        modes = {
            "state": ("state", "default", [(*plan.state_w1, 1), (*plan.state_w2, 2)], {}),
            "pixels": ("pixels", "default", [(*plan.pixel_w1, 1), (*plan.pixel_w2, 2)], {}),
            "pixels-lp1": ("pixels", "1", [(*plan.pixel_w2, 2)], {"LP_NUM_THREADS": "1"}),
        }
        results = {}
        for tag, (mode, lp, runs, extra_env) in modes.items():
            print(f"Collection, {tag} (fresh process) ...", flush=True)
            res = run_mode(mode, runs, plan, tmp, tag, extra_env)
            res.update(mode=mode, lp=lp)
            results[tag] = res
        state_path = results["state"]["collect"][-1]["path"]
        pixel_path = results["pixels"]["collect"][-1]["path"]
        state_bytes = storage(state_path)
        pixel_bytes = storage(pixel_path)
        print("State sampler vs numpy baseline ...", flush=True)
        ss = state_sampler(state_path, plan.time_seconds)
        print("Pixel frame stream, RAM baseline and pool sampler ...", flush=True)
        ps = pixel_streams(pixel_path, plan.time_seconds)
    finally:
        if args.keep:
            print(f"Datasets kept in {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)

    collection = collection_table(results)
    frame_shape = "x".join(map(str, ps["frame_shape"]))
    rows = [
        (
            "Bytes per transition, state (on disk / uncompressed)",
            f"{state_bytes[0]:,.1f} / {state_bytes[1]:,.1f} B ({state_bytes[1] / state_bytes[0]:.1f}x)",
            "",
            "",
        ),
        (
            "Bytes per transition, pixels (on disk / uncompressed)",
            f"{pixel_bytes[0]:,.0f} / {pixel_bytes[1]:,.0f} B ({pixel_bytes[1] / pixel_bytes[0]:.1f}x)",
            "",
            "",
        ),
        *diagnostics_rows(results),
        (
            f"`GoalConditionedSampler`, state, batch {STATE_BATCH} ({ss['transitions']:,} transitions)",
            f"{1 / ss['sampler']:,.0f} batches/s ({ss['sampler'] * 1e3:.3f} ms); init {ss['init']:.1f} s",
            "",
            "",
        ),
        (
            "numpy baseline: 5 obs gathers + actions, same arrays",
            f"{1 / ss['baseline']:,.0f} batches/s ({ss['baseline'] * 1e3:.3f} ms)",
            "",
            "",
        ),
        (
            "sampler / baseline time per batch",
            f"{ss['ratio']:.2f} (median of {ss['turns']} turns of {TURN} batches)",
            "(context)",
            "",
        ),
        (
            f"`FrameStream` + float32/255, batch {PIXEL_BATCH}, frames {frame_shape} uint8",
            f"{PIXEL_BATCH / ps['stream_float']:,.0f} frames/s ({ps['stream_float'] * 1e3:.1f} ms/batch; "
            f"buffer {ps['stream_buffer']} of {ps['frames']} frames)",
            "",
            "",
        ),
        (
            "RAM baseline: random gather + float32/255",
            f"{PIXEL_BATCH / ps['ram_gather_float']:,.0f} frames/s "
            f"({ps['ram_gather_float'] * 1e3:.1f} ms/batch)",
            "",
            "",
        ),
        (
            "FrameStream / RAM baseline (frames/s)",
            f"{ps['ram_gather_float'] / ps['stream_float']:.2f}",
            "(context)",
            "",
        ),
        (
            "RAM: random gather alone (uint8)",
            f"{PIXEL_BATCH / ps['ram_gather']:,.0f} frames/s ({ps['ram_gather'] * 1e3:.1f} ms/batch)",
            "",
            "",
        ),
        (
            f"`GoalConditionedSampler`, pixels, pool of {ps['pool_episodes']} episodes, batch {PIXEL_BATCH}",
            f"{1 / ps['pool']:,.1f} batches/s ({ps['pool'] * 1e3:.0f} ms; 5 x {PIXEL_BATCH} frames each); "
            f"init {ps['pool_init']:.1f} s",
            "",
            "",
        ),
    ]
    table = "\n".join(
        ["| Measurement | Value | Target | Status |", "|---|---|---|---|"]
        + [f"| {name} | {value} | {target} | {verdict} |" for name, value, target, verdict in rows]
    )
    note = (
        f"t/s: transitions per second. Target: `collect` >= {TARGET} x workers x single-env rate. "
        "Steady: transitions of the episodes finished after the first W, over the time from the W-th to "
        "the last episode file's mtime; start-up = total time - transitions / steady rate. "
        "W plain loops at once: W processes each running the plain loop, started together."
    )
    elapsed = time.perf_counter() - t_start
    print()
    print(collection)
    print()
    print(table)
    print(f"\n{note}\n({elapsed:.0f} s in all)")

    if args.no_append or args.quick:
        return
    info = machine_info(("mujoco", "gymnasium", "numpy", "hecrl-data", "zstandard"))
    body = f"{collection}\n\n{table}\n\n{note}"
    append_section("bench_data.py", info, body, (f"run time {elapsed:.0f} s",))


if __name__ == "__main__":
    main()
