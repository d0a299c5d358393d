"""Memory benchmark of the training data path: peak RSS of hecrl-train, RAM vs memmap storage, cache builds.

Synthetic datasets of the real layouts, written with hecrl-data's writer (episodes of 400 transitions,
401 frames; every key a PPP-Cube-3 dataset has that the sampler reads, plus the constant goal keys):

- ``state``: PPP-Cube-3 entity states (4, 13) float32;
- ``dlp``: DLP latents of two views, 2 x 20 particles x 14 features = (40, 14) float32;
- ``vq``: VQ-VAE latents of two views, 2 x 1024 = (2048,) float16 (as ``hecrl-train encode`` writes them
  with ``storage_dtype=float16``);

at 0.25M, 1M and 3M frames. Frame values are random (rolled copies of a few random episodes), so they
compress as badly as real latents can: the 3M-frame VQ dataset takes about 12 GB on disk.

For each dataset, one at a time (each is deleted before the next is written):

1. Cache build: a fresh process opens the sampler's keys with ``storage="memmap"`` (one pass over the
   episode files; the time is the build) and then again (the reopen: fingerprint and CRC check).
2. Peak RSS of training: a fresh process runs what ``hecrl-train`` runs (``tune_malloc()``, the config
   from the library's dotted keys, ``Trainer(config).run()``), batch 512, until the 200th update, where
   its first evaluation would start. Peak RSS is the kernel's ``VmHWM`` of that process; the benchmark
   also samples ``RssAnon`` (the process's own memory) and ``RssFile`` (mapped file pages: the memmap
   cache, libraries) every 20 ms. With ``data.storage=memmap`` and ``data.storage=ram`` (RAM only where
   the keys fit comfortably: 1.5 x their size + 4 GB within the available memory). Updates/s is over
   the 200 updates.
3. Sampler speed: batches of 512 per second of ``GoalConditionedSampler`` (the WindowSampler is not
   measured) on the RAM store against the memmap store, in one process, taking turns
   of 50 batches; the ratio is the median of per-turn ratios (target >= 0.7 while the cache fits in the
   page cache).

Every layout trains GCIQL (the paper's MLPs, on the flattened frames): the data path, which is what is
measured, is the same for every agent but EC-Diffuser, and the entity agents' updates are too slow on a
shared 2-core CPU for 18 runs. The memory slope is a least-squares line through the three sizes of one
layout (MB per million frames).
Datasets go to ``--data-dir`` (default /work/bench-data, outside the repository) and are removed.

    .venv/bin/python benchmarks/bench_memory.py          # full run (~1 h), appends to docs/benchmarks.md
    .venv/bin/python benchmarks/bench_memory.py --quick  # 10k and 20k frames, 10 updates, never appends
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ENV_ID = "hecrl_envs:HECRL/PPP-Cube-3-v0"
STEPS = 400
BATCH = 512
UPDATES = 200
TURN = 50
TURNS = 8
ACHIEVED = (9,)
ACTIONS = (5,)
POOL = 8  # random episodes the synthetic episodes are rolled copies of


@dataclass(frozen=True)
class Layout:
    """One observation layout and the agent trained on it."""

    shape: tuple[int, ...]
    dtype: str
    agent: str


LAYOUTS = {
    "state": Layout((4, 13), "float32", "gciql"),
    "dlp": Layout((40, 14), "float32", "gciql"),
    "vq": Layout((2048,), "float16", "gciql"),
}
FULL_SIZES = (250_000, 1_000_000, 3_000_000)
QUICK_SIZES = (10_000, 20_000)
QUICK_UPDATES = 10
SAMPLED = ("actions", "observations/achieved_goal", "observations/observation")


# ----- synthetic datasets -----
def synthetic_dataset(root: Path, layout: Layout, frames: int) -> dict:
    """A dataset of ``frames`` frames (episodes of STEPS transitions) in ``layout``."""
    from hecrl_data.dataset import write_dataset

    episodes = max(1, round(frames / (STEPS + 1)))
    rng = np.random.default_rng(0)
    dtype = np.dtype(layout.dtype)
    pool = [
        rng.standard_normal((STEPS + 1, *layout.shape), dtype=np.float32).astype(dtype) for _ in range(POOL)
    ]
    achieved = rng.uniform(-0.3, 0.3, (STEPS + 1, *ACHIEVED))
    actions = rng.uniform(-1, 1, (STEPS, *ACTIONS)).astype(np.float32)

    def episode(e: int) -> dict[str, np.ndarray]:
        obs = np.roll(pool[e % POOL], e, axis=0)
        return {
            "observations/observation": obs,
            "observations/goal": np.repeat(obs[-1:], STEPS + 1, axis=0),
            "observations/achieved_goal": np.roll(achieved, e, axis=0),
            "observations/desired_goal": np.repeat(achieved[-1:], STEPS + 1, axis=0),
            "actions": np.roll(actions, e, axis=0),
            "rewards": np.full(STEPS, -1.0, np.float32),
            "terminations": np.zeros(STEPS, bool),
            "truncations": np.r_[np.zeros(STEPS - 1, bool), True],
        }

    started = time.perf_counter()
    meta = {"env_id": ENV_ID, "env_kwargs": {"obs_type": "state"}, "episode_length": STEPS, "synthetic": True}
    write_dataset(root, (episode(e) for e in range(episodes)), meta)
    size = sum(f.stat().st_size for f in (root / "episodes").iterdir())
    return {
        "episodes": episodes,
        "frames": episodes * (STEPS + 1),
        "disk": size,
        "write_s": time.perf_counter() - started,
    }


# ----- child processes -----
def child_build(dataset: str) -> dict:
    from hecrl_data.dataset import Dataset
    from hecrl_data.storage import open_store

    started = time.perf_counter()
    store = open_store(Dataset(dataset), list(SAMPLED), storage="memmap")
    built = time.perf_counter() - started
    cache = sum(a.nbytes for a in store.arrays.values())
    del store
    started = time.perf_counter()
    open_store(Dataset(dataset), list(SAMPLED), storage="memmap")
    return {"build_s": built, "reopen_s": time.perf_counter() - started, "cache_bytes": cache}


class _Done(Exception):
    """Raised where the run's first evaluation would start: the updates to measure are done."""


def child_train(dataset: str, out: str, layout: str, storage: str, updates: str) -> dict:
    from hecrl_agents.config import build_config
    from hecrl_agents.malloc import tune_malloc
    from hecrl_agents.train import Trainer

    tune_malloc()
    spec = LAYOUTS[layout]
    updates = int(updates)
    config = build_config(
        overrides=[
            f"dataset={dataset}",
            f"out={out}",
            f"agent={spec.agent}",
            f"steps={updates}",
            f"eval_every={updates}",
            f"log_every={max(1, updates // 2)}",
            f"batch_size={BATCH}",
            f"data.storage={storage}",
        ]
    )
    started = time.perf_counter()
    trainer = Trainer(config)
    ready = time.perf_counter()
    first: list[float] = []
    update = trainer.agent.update

    def timed_update(batch):
        if not first:
            first.append(time.perf_counter())
        return update(batch)

    trainer.agent.update = timed_update

    def done():
        raise _Done

    trainer.evaluate = done
    try:
        trainer.run()
    except _Done:
        pass
    end = time.perf_counter()
    return {
        "start_s": ready - started,
        "updates_per_s": (updates - 1) / (end - first[0]),
        "storage": trainer.sampler.store.storage,
        "hwm": _status()["VmHWM"],
    }


def child_sampler(dataset: str) -> dict:
    import hecrl_envs  # noqa: F401  (the reward function's env)
    from hecrl_data.dataset import Dataset
    from hecrl_data.sampler import GoalConditionedSampler, SamplerConfig

    ds = Dataset(dataset)
    mapped = GoalConditionedSampler(ds, SamplerConfig(batch_size=BATCH), seed=0, storage="memmap")
    ram = GoalConditionedSampler(
        ds, SamplerConfig(batch_size=BATCH), seed=0, storage="ram", reward_fn=mapped.reward_fn
    )
    rates = {"ram": [], "memmap": []}
    for sampler in (ram, mapped):  # warm-up: first touches of the arrays' pages
        for _ in range(TURN):
            sampler.sample()
    for _ in range(TURNS):
        for name, sampler in (("ram", ram), ("memmap", mapped)):
            started = time.perf_counter()
            for _ in range(TURN):
                sampler.sample()
            rates[name].append(TURN / (time.perf_counter() - started))
    ratios = np.array(rates["memmap"]) / np.array(rates["ram"])
    return {
        "ram": float(np.median(rates["ram"])),
        "memmap": float(np.median(rates["memmap"])),
        "ratio": float(np.median(ratios)),
    }


def child_sampler_memmap_only(dataset: str) -> dict:
    import hecrl_envs  # noqa: F401
    from hecrl_data.dataset import Dataset
    from hecrl_data.sampler import GoalConditionedSampler, SamplerConfig

    mapped = GoalConditionedSampler(
        Dataset(dataset), SamplerConfig(batch_size=BATCH), seed=0, storage="memmap"
    )
    for _ in range(TURN):
        mapped.sample()
    rates = []
    for _ in range(TURNS):
        started = time.perf_counter()
        for _ in range(TURN):
            mapped.sample()
        rates.append(TURN / (time.perf_counter() - started))
    return {"memmap": float(np.median(rates))}


CHILDREN = {
    "build": child_build,
    "train": child_train,
    "sampler": child_sampler,
    "sampler-memmap": child_sampler_memmap_only,
}


# ----- measuring a child -----
def _status(pid: int | str = "self") -> dict[str, int]:
    """VmHWM, VmRSS, RssAnon, RssFile of a process, in bytes."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            name, _, value = line.partition(":")
            if name in ("VmHWM", "VmRSS", "RssAnon", "RssFile"):
                out[name] = int(value.split()[0]) * 1024
    return out


def run_child(kind: str, *args: str) -> dict:
    """Run ``kind`` in a fresh process; its JSON result plus the sampled peaks of RssAnon and RssFile."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    command = [sys.executable, __file__, "--child", kind, *args]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    peaks = {"RssAnon": 0, "RssFile": 0, "VmHWM": 0}
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            try:
                status = _status(proc.pid)
            except (FileNotFoundError, ProcessLookupError):
                return
            for key in peaks:
                peaks[key] = max(peaks[key], status.get(key, 0))
            stop.wait(0.02)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    stdout, _ = proc.communicate()
    stop.set()
    watcher.join()
    if proc.returncode != 0:
        raise RuntimeError(f"{kind} child failed (exit {proc.returncode}): {command}")
    result = json.loads(stdout.strip().splitlines()[-1])
    return {**result, "peak_anon": peaks["RssAnon"], "peak_file": peaks["RssFile"]}


def available_bytes() -> int:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 0


# ----- the table -----
def gb(n: float) -> str:
    return f"{n / 1e9:.2f}"


def slope(points: list[tuple[int, float]]) -> float:
    """Least-squares MB per million frames."""
    x = np.array([p[0] for p in points], dtype=np.float64) / 1e6
    y = np.array([p[1] for p in points], dtype=np.float64) / 1e6
    return float(np.polyfit(x, y, 1)[0]) if len(points) > 1 else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--quick", action="store_true", help="small sizes; never appends")
    parser.add_argument(
        "--data-dir", default="/work/bench-data", help="where the datasets go (removed after)"
    )
    parser.add_argument("--layouts", default=",".join(LAYOUTS), help="comma-separated subset of layouts")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("args", nargs="*", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(CHILDREN[args.child](*args.args)))
        return

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from report import append_section, machine_info

    sizes = QUICK_SIZES if args.quick else FULL_SIZES
    updates = str(QUICK_UPDATES if args.quick else UPDATES)
    base = Path(args.data_dir) / "bench_memory"
    if base.exists():
        shutil.rmtree(base)
    started = time.perf_counter()
    rows, points = [], {}
    for name in args.layouts.split(","):
        layout = LAYOUTS[name]
        for frames in sizes:
            root = base / f"{name}-{frames}"
            print(f"{name} {frames} frames: writing ...", flush=True)
            written = synthetic_dataset(root / "data", layout, frames)
            build = run_child("build", str(root / "data"))
            mapped = run_child("train", str(root / "data"), str(root / "run-memmap"), name, "memmap", updates)
            fits = 1.5 * build["cache_bytes"] + 4e9 < available_bytes()
            ram = (
                run_child("train", str(root / "data"), str(root / "run-ram"), name, "ram", updates)
                if fits
                else None
            )
            speed = run_child("sampler" if fits else "sampler-memmap", str(root / "data"))
            points.setdefault(name, []).append((written["frames"], mapped["hwm"], mapped["peak_anon"]))
            row = {"layout": name, **written, **build, "memmap": mapped, "ram": ram, "speed": speed}
            rows.append(row)
            print(json.dumps(row), flush=True)
            shutil.rmtree(root)
    shutil.rmtree(base, ignore_errors=True)
    elapsed = time.perf_counter() - started

    header = (
        "| layout | frames | on disk GB | cache GB | cache build s | reopen s "
        "| peak RSS memmap GB (anon / file) | peak RSS RAM GB (anon / file) "
        "| updates/s memmap / RAM | sampler batches/s memmap / RAM | ratio |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        m, ram, s = r["memmap"], r["ram"], r["speed"]
        ram_rss = (
            f"{gb(ram['hwm'])} ({gb(ram['peak_anon'])} / {gb(ram['peak_file'])})" if ram else "does not fit"
        )
        ram_ups = f"{ram['updates_per_s']:.1f}" if ram else "-"
        ram_bps = f"{s['ram']:.0f}" if "ram" in s else "-"
        ratio = f"{s['ratio']:.2f}" if "ratio" in s else "-"
        lines.append(
            f"| {r['layout']} {LAYOUTS[r['layout']].shape} {LAYOUTS[r['layout']].dtype} | {r['frames']:,} "
            f"| {gb(r['disk'])} | {gb(r['cache_bytes'])} | {r['build_s']:.1f} | {r['reopen_s']:.1f} "
            f"| {gb(m['hwm'])} ({gb(m['peak_anon'])} / {gb(m['peak_file'])}) | {ram_rss} "
            f"| {m['updates_per_s']:.1f} / {ram_ups} | {s['memmap']:.0f} / {ram_bps} | {ratio} |"
        )
    slopes = [
        f"- memmap peak RSS slope, {name}: {slope([(f, h) for f, h, _ in p]):.0f} MB per million frames "
        f"(anonymous memory: {slope([(f, a) for f, _, a in p]):.0f} MB per million frames)"
        for name, p in points.items()
    ]
    body = header + "\n".join(lines) + "\n\n" + "\n".join(slopes) + "\n"
    print(body)
    if args.quick:
        print("(quick run: not appended)")
        return
    info = machine_info(("numpy", "torch"))
    extra = (
        f"run time {elapsed:.0f} s; batch {BATCH}; {UPDATES} updates; agent: GCIQL (defaults)",
        f"memory available at the end: {gb(available_bytes())} GB",
    )
    append_section("bench_memory.py", info, body, extra)


if __name__ == "__main__":
    main()
