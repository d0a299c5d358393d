"""Which compression for pixel episodes? Bytes per frame and encode/decode time, measured on real frames.

Collects pixel observations of HECRL/PPP-Cube-3-v0 (two 128x128 views) with the scripted policy and
compresses them in chunks of ~1 MB (the dataset's chunk size) with each candidate:

- zstd levels 1, 3, 6, 9 (the ``zstandard`` package; what hecrl-data uses, at level 3);
- zlib levels 1 and 6 (what ``np.savez_compressed`` and HDF5's gzip filter use);
- lzma preset 1 (slow, for scale).

    uv run python benchmarks/bench_compression.py            # records the run (benchmarks/report.py)
    uv run python benchmarks/bench_compression.py --quick    # fewer frames, prints only
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"  # before anything imports mujoco

import argparse  # noqa: E402
import lzma  # noqa: E402
import time  # noqa: E402
import zlib  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import zstandard  # noqa: E402
from report import append_section, machine_info  # noqa: E402  (benchmarks/report.py)

import hecrl_envs  # noqa: E402, F401


def frames(count: int, seed: int = 0) -> np.ndarray:
    env = gym.make("HECRL/PPP-Cube-3-v0", obs_type="pixels", max_episode_steps=400)
    out = []
    episode = 0
    while len(out) < count:
        obs, _ = env.reset(seed=seed + episode)
        policy = env.unwrapped.scripted_policy(seed + 1000 + episode)
        policy.reset()
        for _ in range(min(400, count - len(out))):
            out.append(obs["observation"])
            obs, *_ = env.step(policy(obs))
        episode += 1
    return np.stack(out)


def codecs():
    for level in (1, 3, 6, 9):
        c, d = zstandard.ZstdCompressor(level=level), zstandard.ZstdDecompressor()
        yield f"zstd level {level}", c.compress, d.decompress
    for level in (1, 6):
        yield f"zlib level {level}", (lambda b, lv=level: zlib.compress(b, lv)), zlib.decompress
    yield "lzma preset 1", (lambda b: lzma.compress(b, preset=1)), lzma.decompress


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=800)
    parser.add_argument("--quick", action="store_true", help="200 frames, print only")
    args = parser.parse_args()
    n = 200 if args.quick else args.frames
    x = frames(n)
    per_chunk = max(1, (1 << 20) // x[0].nbytes)
    chunks = [x[i : i + per_chunk].tobytes() for i in range(0, n, per_chunk)]
    rows = ["| codec | bytes/frame | ratio | encode ms/frame | decode ms/frame |", "|---|---|---|---|---|"]
    for name, encode, decode in codecs():
        t0 = time.perf_counter()
        packed = [encode(c) for c in chunks]
        t1 = time.perf_counter()
        for p in packed:
            decode(p)
        t2 = time.perf_counter()
        size = sum(map(len, packed))
        encode_ms, decode_ms = (t1 - t0) / n * 1e3, (t2 - t1) / n * 1e3
        rows.append(
            f"| {name} | {size / n:,.0f} | {x.nbytes / size:.1f} | {encode_ms:.3f} | {decode_ms:.3f} |"
        )
    table = "\n".join(rows)
    print(table)
    if not args.quick:
        extra = (
            f"{n} frames of PPP-Cube-3 pixels, (2, 128, 128, 3) uint8 = {x[0].nbytes} raw bytes, "
            f"in chunks of {per_chunk} frames",
        )
        append_section("bench_compression.py", machine_info(("zstandard", "numpy")), table, extra)


if __name__ == "__main__":
    main()
