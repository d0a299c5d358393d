"""One episode on disk: a zip archive of zstd-compressed chunks, one series of chunks per key.

Layout of ``episodes/<index>.zip`` (zip members are stored, not deflated: the chunks are already
compressed)::

    index.json         {"format": 1, "keys": {key: {"shape", "dtype", "chunks": [[start, n], ...]}}}
    <key>/<start>.zst  frames [start, start + n) of <key>, C-order bytes, zstd level 3

A key whose frames are all equal (a goal image, the desired goal) is stored as one frame with
``"constant": true`` in its index entry.

Keys are ``/``-separated paths such as ``observations/observation`` or ``actions``. Chunks hold about
``CHUNK_BYTES`` of raw data, so a pixel series splits into chunks of ~10 frames (fast random reads)
and a state series is one chunk. The zip's CRC-32 of every member catches corrupted or truncated
files, and files are written under a temporary name and renamed when complete, so an episode file
either exists whole or not at all.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np
import zstandard

FORMAT_VERSION = 1
CHUNK_BYTES = 1 << 20
ZSTD_LEVEL = 3  # chosen by measurement (docs/data.md): 10x on pixel frames at ~0.15 ms per frame


class DatasetError(Exception):
    """A dataset on disk is missing, malformed or does not match what was asked of it."""


def frames_per_chunk(frame_shape: tuple[int, ...], dtype: np.dtype) -> int:
    frame_bytes = max(1, int(np.prod(frame_shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
    return max(1, CHUNK_BYTES // frame_bytes)


def write_episode(path: Path, arrays: dict[str, np.ndarray]) -> int:
    """Write ``arrays`` (key -> array, leading time axis) atomically to ``path``; returns its size."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    index: dict[str, dict] = {}
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as archive:
        for key, array in arrays.items():
            array = np.ascontiguousarray(array)
            entry = {"shape": list(array.shape), "dtype": array.dtype.str}
            if _is_constant(array):  # e.g. the goal image: one frame stands for all
                archive.writestr(f"{key}/0.zst", compressor.compress(array[:1].tobytes()))
                entry.update(constant=True, chunks=[[0, 1]])
            else:
                step = frames_per_chunk(array.shape[1:], array.dtype)
                entry["chunks"] = []
                for start in range(0, max(len(array), 1), step):
                    part = array[start : start + step]
                    archive.writestr(f"{key}/{start}.zst", compressor.compress(part.tobytes()))
                    entry["chunks"].append([start, len(part)])
            index[key] = entry
        archive.writestr("index.json", json.dumps({"format": FORMAT_VERSION, "keys": index}))
    with open(tmp, "rb+") as f:  # the bytes must be on disk before the rename makes the episode visible
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_directory(path.parent)
    return path.stat().st_size


def fsync_directory(folder: Path) -> None:
    """Make a rename inside ``folder`` durable (a power loss could otherwise undo it)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _is_constant(array: np.ndarray) -> bool:
    if len(array) < 2 or not (
        np.array_equal(array[0], array[-1]) and np.array_equal(array[0], array[len(array) // 2])
    ):
        return False  # the cheap checks reject most series at once
    return bool((array == array[0]).all())


class EpisodeFile:
    """Read access to one episode file: whole keys or frame ranges, decompressing only the chunks needed."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            self._zip = zipfile.ZipFile(self.path)
            self.index = json.loads(self._zip.read("index.json"))["keys"]
        except (OSError, zipfile.BadZipFile, KeyError, json.JSONDecodeError) as error:
            raise DatasetError(f"{self.path}: not a readable episode file ({error})") from error
        self._decompressor = zstandard.ZstdDecompressor()

    def keys(self) -> list[str]:
        return list(self.index)

    def length(self, key: str) -> int:
        return self._entry(key)["shape"][0]

    def entry(self, key: str) -> dict:
        """How ``key`` is stored: ``shape`` (frames first), ``dtype``, ``chunks`` ([first frame, frames]
        per stored chunk) and ``constant`` (one stored frame stands for all). A copy, safe to change."""
        entry = self._entry(key)
        return {**entry, "shape": list(entry["shape"]), "chunks": [list(c) for c in entry["chunks"]]}

    def _entry(self, key: str) -> dict:
        if key not in self.index:
            raise DatasetError(f"{self.path}: no key {key!r}; the episode has {sorted(self.index)}")
        return self.index[key]

    def _chunk(self, key: str, start: int, count: int, entry: dict) -> np.ndarray:
        member = f"{key}/{start}.zst"
        try:
            raw = self._decompressor.decompress(self._zip.read(member))
        except (zipfile.BadZipFile, KeyError, zstandard.ZstdError, OSError) as error:
            raise DatasetError(f"{self.path}: chunk {member} is corrupted or missing ({error})") from error
        shape = (count, *entry["shape"][1:])
        dtype = np.dtype(entry["dtype"])
        if len(raw) != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
            raise DatasetError(
                f"{self.path}: chunk {member} has {len(raw)} bytes, expected shape {shape} {dtype}"
            )
        return np.frombuffer(raw, dtype=dtype).reshape(shape)

    def read(self, key: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Frames ``[start, stop)`` of ``key`` as a new array."""
        entry = self._entry(key)
        total = entry["shape"][0]
        stop = total if stop is None else stop
        if not 0 <= start <= stop <= total:
            raise DatasetError(
                f"{self.path}: frames [{start}, {stop}) of {key!r} out of range (length {total})"
            )
        if entry.get("constant"):
            return np.repeat(self._chunk(key, 0, 1, entry), stop - start, axis=0)
        parts = [
            self._chunk(key, first, count, entry)[max(start - first, 0) : stop - first]
            for first, count in entry["chunks"]
            if first < stop and first + count > start
        ]
        if not parts:
            return np.empty((0, *entry["shape"][1:]), dtype=np.dtype(entry["dtype"]))
        return np.concatenate(parts) if len(parts) > 1 else parts[0].copy()

    def read_all(self) -> dict[str, np.ndarray]:
        return {key: self.read(key) for key in self.index}

    def verify(self) -> None:
        """Decompress every chunk (zip CRC and size checks); raise DatasetError at the first problem."""
        bad = self._zip.testzip()
        if bad is not None:
            raise DatasetError(f"{self.path}: member {bad} fails its CRC check (corrupted file)")
        for key, entry in self.index.items():
            for first, count in entry["chunks"]:
                self._chunk(key, first, count, entry)

    def close(self) -> None:
        self._zip.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
