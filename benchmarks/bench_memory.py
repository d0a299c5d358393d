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
   cache, the libraries) every 20 ms. Three ways: ``data.storage=memmap``; memmap with
   ``data.resident_limit_gb=1`` (only where the cache is larger than that); ``data.storage=ram`` (only
   where the keys fit comfortably: 1.5 x their size + 4 GB within the available memory). Updates/s is
   over the 200 updates.
3. Sampler speed: batches of 512 per second of ``GoalConditionedSampler`` (the WindowSampler is not
   measured) from each of those stores, in one process, taking turns of 50 batches after a warm-up
   (every page of the uncapped memmap cache read once, as a long run does, then 50 batches each); the
   ratio memmap / RAM is the median of per-turn ratios (target >= 0.7 while the cache fits in the page
   cache). The memmap store's page faults that read from disk (``ru_majflt``) are counted per batch:
   above zero, the cache did not stay in the page cache beside the RAM store's copy in the same process,
   and the ratio measures the disk, not the memmap path.

Every layout trains GCIQL (the paper's MLPs, on the flattened frames): the data path, which is what is
measured, is the same for every agent but EC-Diffuser, and the entity agents' updates are too slow on a
shared 2-core CPU for this many runs. The memory slope is a least-squares line through the sizes of one
layout (MB per million frames). Datasets go to ``--data-dir`` (default: hecrl-bench-memory in the
system's temporary directory, outside the repository) and are removed.

    .venv/bin/python benchmarks/bench_memory.py          # full run (~1 h), appends to docs/benchmarks.md
    .venv/bin/python benchmarks/bench_memory.py --quick  # 10k and 20k frames, 10 updates, never appends
    .venv/bin/python benchmarks/bench_memory.py --sampler-only --layouts dlp  # cache builds and sampler speed
                                                    # only; appends its own section
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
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
CAP_GB = 1.0  # the resident_limit_gb of the capped memmap runs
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


def child_train(dataset: str, out: str, storage: str, cap_gb: str, updates: str) -> dict:
    from hecrl_agents.config import build_config
    from hecrl_agents.malloc import tune_malloc
    from hecrl_agents.train import Trainer

    tune_malloc()
    updates = int(updates)
    config = build_config(
        overrides=[
            f"dataset={dataset}",
            f"out={out}",
            "agent=gciql",
            f"steps={updates}",
            f"eval_every={updates}",
            f"log_every={max(1, updates // 2)}",
            f"batch_size={BATCH}",
            f"data.storage={storage}",
            f"data.resident_limit_gb={cap_gb}",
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


def child_sampler(dataset: str, kinds: str, cap_gb: str) -> dict:
    """Batches/s from each store of ``kinds`` (ram, memmap, capped), in turns; and memmap / RAM per turn."""
    import hecrl_envs  # noqa: F401  (the reward function's env)
    from hecrl_data.dataset import Dataset
    from hecrl_data.sampler import GoalConditionedSampler, SamplerConfig

    ds = Dataset(dataset)
    settings = {
        "ram": ("ram", None),
        "memmap": ("memmap", None),
        "capped": ("memmap", int(float(cap_gb) * 1e9)),
    }
    samplers, reward = {}, None
    for kind in kinds.split(","):
        storage, limit = settings[kind]
        samplers[kind] = GoalConditionedSampler(
            ds,
            SamplerConfig(batch_size=BATCH),
            seed=0,
            storage=storage,
            resident_limit=limit,
            reward_fn=reward,
        )
        reward = samplers[kind].reward_fn
    rates = {kind: [] for kind in samplers}
    faults = dict.fromkeys(samplers, 0)
    if "memmap" in samplers:  # a long run maps every page of the cache once; do it here, in one pass
        for array in samplers["memmap"].store.arrays.values():
            for start in range(0, len(array), 1 << 16):
                np.asarray(array[start : start + (1 << 16)]).max()
    for sampler in samplers.values():  # warm-up: first touches of the other arrays' pages
        for _ in range(TURN):
            sampler.sample()
    for _ in range(TURNS):
        for kind, sampler in samplers.items():
            before = _major_faults()
            started = time.perf_counter()
            for _ in range(TURN):
                sampler.sample()
            rates[kind].append(TURN / (time.perf_counter() - started))
            faults[kind] += _major_faults() - before
    out = {kind: float(np.median(r)) for kind, r in rates.items()}
    # reads from disk, not from the page cache: the cache did not stay cached beside the other stores
    out["major_faults_per_batch"] = {kind: n / (TURN * TURNS) for kind, n in faults.items()}
    if "ram" in rates:
        out["ratio"] = float(np.median(np.array(rates["memmap"]) / np.array(rates["ram"])))
    return out


def _major_faults() -> int:
    """Page faults of this process that read from disk so far."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_majflt


CHILDREN = {"build": child_build, "train": child_train, "sampler": child_sampler}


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


def rss(run: dict | None) -> str:
    return f"{gb(run['hwm'])} ({gb(run['peak_anon'])} / {gb(run['peak_file'])})" if run else "-"


def table(rows: list[dict], cap_gb: float) -> str:
    lines = [
        "| layout | frames | on disk GB | cache GB | cache build s | reopen s | peak RSS GB (anon / file): "
        f"memmap | memmap, cap {cap_gb:g} GB | RAM | updates/s memmap / capped / RAM "
        "| sampler batches/s memmap / capped / RAM | memmap / RAM | memmap disk reads per batch |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        runs, speed = r["runs"], r["speed"]
        ups = " / ".join(
            f"{runs[k]['updates_per_s']:.1f}" if runs.get(k) else "-" for k in ("memmap", "capped", "ram")
        )
        bps = " / ".join(f"{speed[k]:.0f}" if k in speed else "-" for k in ("memmap", "capped", "ram"))
        layout = LAYOUTS[r["layout"]]
        ratio = f"{speed['ratio']:.2f}" if "ratio" in speed else "-"
        reads = speed.get("major_faults_per_batch", {}).get("memmap")
        reads = "-" if reads is None else f"{reads:.1f}"
        lines.append(
            f"| {r['layout']} {layout.shape} {layout.dtype} | {r['frames']:,} | {gb(r['disk'])} "
            f"| {gb(r['cache_bytes'])} | {r['build_s']:.1f} | {r['reopen_s']:.1f} "
            f"| {rss(runs.get('memmap'))} | {rss(runs.get('capped'))} | {rss(runs.get('ram'))} "
            f"| {ups} | {bps} | {ratio} | {reads} |"
        )
    return "\n".join(lines)


def slopes(rows: list[dict]) -> list[str]:
    out = []
    for name in dict.fromkeys(r["layout"] for r in rows):
        mine = [r for r in rows if r["layout"] == name]
        parts = []
        for label, kind, field in (
            ("memmap peak RSS", "memmap", "hwm"),
            ("memmap anonymous", "memmap", "peak_anon"),
            ("RAM peak RSS", "ram", "hwm"),
        ):
            points = [(r["frames"], r["runs"][kind][field]) for r in mine if r["runs"].get(kind)]
            parts.append(f"{label} {slope(points):.0f}")
        out.append(f"- {name}, MB per million frames: " + ", ".join(parts))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--quick", action="store_true", help="small sizes; never appends")
    parser.add_argument(
        "--data-dir",
        default=str(Path(tempfile.gettempdir()) / "hecrl-bench-memory"),
        help="where the datasets go (removed after; needs about 12 GB free)",
    )
    parser.add_argument("--layouts", default=",".join(LAYOUTS), help="comma-separated subset of layouts")
    parser.add_argument("--sizes", default=None, help="comma-separated frame counts (default: 0.25M, 1M, 3M)")
    parser.add_argument("--sampler-only", action="store_true", help="cache builds and sampler speed only")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("args", nargs="*", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(CHILDREN[args.child](*args.args)))
        return

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from report import append_section, machine_info

    sizes = QUICK_SIZES if args.quick else FULL_SIZES
    if args.sizes:
        sizes = tuple(int(n) for n in args.sizes.split(","))
    some_layouts = args.layouts != ",".join(LAYOUTS)
    partial = args.quick or args.sizes is not None or (some_layouts and not args.sampler_only)
    updates = str(QUICK_UPDATES if args.quick else UPDATES)
    cap = CAP_GB * 1e-3 if args.quick else CAP_GB  # quick: a cap the small caches exceed
    base = Path(args.data_dir) / "bench_memory"
    if base.exists():
        shutil.rmtree(base)
    started = time.perf_counter()
    rows = []
    for name in args.layouts.split(","):
        layout = LAYOUTS[name]
        for frames in sizes:
            root = base / f"{name}-{frames}"
            print(f"{name} {frames} frames: writing ...", flush=True)
            written = synthetic_dataset(root / "data", layout, frames)
            build = run_child("build", str(root / "data"))
            kinds = ["memmap"]
            if build["cache_bytes"] > cap * 1e9:
                kinds.append("capped")
            if 1.5 * build["cache_bytes"] + 4e9 < available_bytes():
                kinds.append("ram")
            runs = {}
            for kind in [] if args.sampler_only else kinds:
                storage, limit = (
                    ("ram", "none") if kind == "ram" else ("memmap", str(cap) if kind == "capped" else "none")
                )
                runs[kind] = run_child(
                    "train", str(root / "data"), str(root / f"run-{kind}"), storage, limit, updates
                )
            speed = run_child("sampler", str(root / "data"), ",".join(kinds), str(cap))
            row = {"layout": name, **written, **build, "runs": runs, "speed": speed}
            rows.append(row)
            print(json.dumps(row), flush=True)
            shutil.rmtree(root)
    shutil.rmtree(base, ignore_errors=True)
    elapsed = time.perf_counter() - started

    body = table(rows, cap) + "\n\n" + ("" if args.sampler_only else "\n".join(slopes(rows)) + "\n")
    print(body)
    if partial:
        print("(a partial run: --quick, --sizes, or --layouts without --sampler-only; not appended)")
        return
    info = machine_info(("numpy", "torch"))
    work = "sampler speed only, no training" if args.sampler_only else f"{UPDATES} updates; agent: GCIQL"
    extra = (
        f"run time {elapsed:.0f} s; batch {BATCH}; {work}",
        f"memory available at the end: {gb(available_bytes())} GB",
    )
    name = "bench_memory.py --sampler-only" if args.sampler_only else "bench_memory.py"
    append_section(name, info, body, extra)


if __name__ == "__main__":
    main()
