"""The memmap cache: one flat, uncompressed file per (split, key), for sampling datasets larger than RAM.

Episode files are compressed chunks, good for storage but not for random frame reads. A cache file holds
one key of one split decompressed, every episode's frames back to back in episode order, so a sampler
indexes it as one memory-mapped array and the operating system's page cache holds what fits. Layout::

    bytes 0..27   magic b"HECRLMM1", header offset, header length (uint64 LE), header CRC-32 (uint32 LE)
    4096..        the frames (C order; page-aligned, so a 4 KB frame touches one page)
    then          the header, JSON: format, dataset fingerprint, split, key, frame shape and dtype,
                  episode indices, rows and transitions per episode, CRC-32 of the frames, and the key's
                  per-feature statistics (``hecrl_data.stats``) when it holds floats

Files are written under a temporary name, fsynced and renamed, so a cache file is whole or absent.
Opening checks the sizes, the header's CRC, the fingerprint (``Dataset.fingerprint``: a changed split,
e.g. episodes added by ``hecrl-collect --resume``, makes the file stale) and the CRC-32 of the frames;
a file that fails any check is rebuilt, never read. Concurrent builders of one file take turns on a
lock file beside it. The cache lives in ``DIR/memmap-cache/<split>/`` or, for a dataset directory that
is read-only, under a ``cache_dir`` given by the user.
"""

from __future__ import annotations

import errno
import hashlib
import json
import mmap
import os
import struct
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import numpy as np
from tqdm import tqdm

from hecrl_data.dataset import Dataset
from hecrl_data.episode_file import DatasetError, fsync_directory
from hecrl_data.stats import FeatureStats

CACHE_FORMAT = 1
CACHE_FOLDER = "memmap-cache"
MAGIC = b"HECRLMM1"
PREFIX = struct.Struct("<8sQQI")
DATA_OFFSET = 4096
READ_BYTES = 16 << 20  # CRC and copy granularity


class StaleCache(Exception):
    """A cache file that cannot be used as it is (missing, out of date, truncated or corrupted)."""

    def __init__(self, reason: str, corrupted: bool = False):
        super().__init__(reason)
        self.corrupted = corrupted


def cache_folder(dataset: Dataset, cache_dir: str | Path | None = None) -> Path:
    """Where the dataset's cache files go: beside it, or under ``cache_dir`` in a folder of its own."""
    if cache_dir is None:
        return dataset.root / CACHE_FOLDER
    resolved = dataset.root.resolve()
    tag = hashlib.sha256(str(resolved).encode()).hexdigest()[:16]
    return Path(cache_dir) / f"{resolved.name}-{tag}"


def cache_path(folder: Path, split: str, key: str) -> Path:
    return folder / split / f"{quote(key, safe='')}.bin"


@dataclass
class CachedKey:
    """One opened cache file: the frames as a read-only array over a shared, read-only mapping."""

    path: Path
    array: np.ndarray
    """All frames of the key, (rows, *frame shape), episode after episode."""
    episodes: np.ndarray
    """Episode index on disk of each position."""
    transitions: np.ndarray
    """Transitions per episode (its ``actions`` count)."""
    rows: np.ndarray
    """Frames of this key per episode (transitions + 1 for observation keys)."""
    stats: FeatureStats | None
    """Per-feature statistics of the frames (float keys)."""
    mapping: mmap.mmap

    def release(self) -> None:
        """Drop this process's page mappings (the pages stay in the page cache; the next read maps
        them again), which keeps the process's resident size bounded on caches larger than RAM."""
        self.mapping.madvise(mmap.MADV_DONTNEED)


def open_cached_key(
    dataset: Dataset,
    split: str,
    key: str,
    folder: Path,
    fingerprint: str | None = None,
    verify: bool = True,
) -> CachedKey:
    """The cache file of ``key``, built (or rebuilt) first if it is missing, stale or damaged."""
    fingerprint = fingerprint or dataset.fingerprint(split)
    path = cache_path(folder, split, key)
    try:
        return _open(path, dataset, split, key, fingerprint, verify)
    except StaleCache as first:
        reason = first
    _prepare_folder(path.parent, dataset)
    with _locked(path):
        try:  # another process may have built it while we waited for the lock
            return _open(path, dataset, split, key, fingerprint, verify)
        except StaleCache as again:
            reason = again if path.exists() else reason
        if reason.corrupted:
            warnings.warn(f"{path}: {reason}; rebuilding it", stacklevel=2)
        build_cached_key(dataset, split, key, path, fingerprint)
    return _open(path, dataset, split, key, fingerprint, verify=False)


def _prepare_folder(folder: Path, dataset: Dataset) -> None:
    """Create ``folder`` and check that files can be written in it, or say how to put the cache elsewhere."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test.{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError as error:
        if error.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise
        where = (
            "the dataset directory is read-only" if folder.is_relative_to(dataset.root) else "it is read-only"
        )
        raise DatasetError(
            f"cannot write the memmap cache of {dataset.root} in {folder} ({error.strerror}): {where}; pass "
            "cache_dir=DIR (hecrl-train: --data.cache-dir DIR), a writable directory for the cache, or load "
            "the data into RAM instead (storage='ram', hecrl-train: --data.storage ram)"
        ) from error


class _locked:
    """An exclusive lock on ``<path>.lock`` (builders of the same file take turns)."""

    def __init__(self, path: Path):
        self.lock = path.with_name(f".{path.name}.lock")

    def __enter__(self):
        import fcntl  # POSIX only: imported here so that the rest of hecrl-data imports anywhere

        self.fd = os.open(self.lock, os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        os.close(self.fd)  # closing the descriptor releases the lock


def _frame_layout(dataset: Dataset, key: str) -> tuple[tuple[int, ...], np.dtype]:
    spec = dataset.keys().get(key)
    if spec is None:
        raise DatasetError(
            f"{dataset.root}: no key {key!r} to cache; the dataset has {sorted(dataset.keys())}"
        )
    return tuple(spec["shape"]), np.dtype(spec["dtype"])


def build_cached_key(dataset: Dataset, split: str, key: str, path: Path, fingerprint: str) -> Path:
    """Write the cache file of ``key`` (one pass over the split's episodes), atomically."""
    shape, dtype = _frame_layout(dataset, key)
    episodes = dataset.episodes(split)
    if not episodes:
        raise DatasetError(f"{dataset.root}: split {split!r} has no complete episodes")
    transitions, rows = [], []
    for index in episodes:  # the frame counts first: the progress bar needs the total
        with dataset.open_episode(index, split) as ep:
            transitions.append(ep.length("actions"))
            rows.append(ep.length(key))
    frame_bytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    crc, stats = 0, None
    bar = tqdm(total=sum(rows) * frame_bytes, unit="B", unit_scale=True, desc=f"memmap cache {key} ({split})")
    try:
        with open(tmp, "wb") as f:
            f.write(b"\0" * DATA_OFFSET)
            for index, count in zip(episodes, rows, strict=True):
                with dataset.open_episode(index, split) as ep:
                    frames = ep.read(key)
                if frames.shape != (count, *shape) or frames.dtype != dtype:
                    raise DatasetError(
                        f"{ep.path}: key {key!r} is {frames.shape} {frames.dtype}; "
                        f"the metadata says [{count}, *{list(shape)}] {dtype}"
                    )
                data = memoryview(np.ascontiguousarray(frames)).cast("B")
                f.write(data)
                crc = zlib.crc32(data, crc)
                if dtype.kind == "f" and count:
                    part = FeatureStats.of(frames)
                    stats = part if stats is None else stats.merge(part)
                bar.update(len(data))
            header = {
                "format": CACHE_FORMAT,
                "fingerprint": fingerprint,
                "split": split,
                "key": key,
                "shape": list(shape),
                "dtype": dtype.str,
                "episodes": [int(e) for e in episodes],
                "transitions": [int(t) for t in transitions],
                "rows": [int(r) for r in rows],
                "crc32": crc,
                "stats": None if stats is None else stats.to_json(),
                "dataset": str(dataset.root.resolve()),
            }
            blob = json.dumps(header).encode()
            header_offset = DATA_OFFSET + sum(rows) * frame_bytes
            f.write(blob)
            f.seek(0)
            f.write(PREFIX.pack(MAGIC, header_offset, len(blob), zlib.crc32(blob)))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_directory(path.parent)
    finally:
        bar.close()
        if tmp.exists():
            tmp.unlink()
    return path


def _open(path: Path, dataset: Dataset, split: str, key: str, fingerprint: str, verify: bool) -> CachedKey:
    if not path.is_file():
        raise StaleCache("no cache file yet")
    shape, dtype = _frame_layout(dataset, key)
    frame_bytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        raw = f.read(PREFIX.size)
        if len(raw) < PREFIX.size:
            raise StaleCache(f"truncated ({size} bytes)", corrupted=True)
        magic, header_offset, header_length, header_crc = PREFIX.unpack(raw)
        if magic != MAGIC:
            raise StaleCache("not a hecrl-data memmap cache file (bad magic)", corrupted=True)
        if header_offset + header_length != size:
            raise StaleCache(
                f"truncated or overwritten ({size} bytes, its header says {header_offset + header_length})",
                corrupted=True,
            )
        f.seek(header_offset)
        blob = f.read(header_length)
        if zlib.crc32(blob) != header_crc:
            raise StaleCache("its header fails its CRC check", corrupted=True)
        header = json.loads(blob)
        if header.get("format") != CACHE_FORMAT:
            raise StaleCache(f"cache format {header.get('format')!r}, this hecrl-data writes {CACHE_FORMAT}")
        if header["fingerprint"] != fingerprint:
            raise StaleCache("the dataset changed since it was built")
        if (header["split"], header["key"], header["shape"], header["dtype"]) != (
            split,
            key,
            list(shape),
            dtype.str,
        ):
            raise StaleCache("it holds another key or layout", corrupted=True)
        rows = np.asarray(header["rows"], dtype=np.int64)
        if DATA_OFFSET + int(rows.sum()) * frame_bytes != header_offset:
            raise StaleCache("its frame count does not match its size", corrupted=True)
        if verify and _crc_of(f, DATA_OFFSET, header_offset) != header["crc32"]:
            raise StaleCache("its frames fail their CRC check", corrupted=True)
        mapping = mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ)
    count = int(rows.sum()) * int(np.prod(shape, dtype=np.int64))
    array = np.frombuffer(mapping, dtype=dtype, count=count, offset=DATA_OFFSET).reshape(-1, *shape)
    stats = header.get("stats")
    return CachedKey(
        path=path,
        array=array,
        episodes=np.asarray(header["episodes"], dtype=np.int64),
        transitions=np.asarray(header["transitions"], dtype=np.int64),
        rows=rows,
        stats=None if stats is None else FeatureStats.from_json(stats),
        mapping=mapping,
    )


def _crc_of(f, start: int, stop: int) -> int:
    """CRC-32 of bytes [start, stop) of an open file, read in pieces (into the page cache, not the heap)."""
    f.seek(start)
    crc, left = 0, stop - start
    buffer = bytearray(min(READ_BYTES, max(left, 1)))
    view = memoryview(buffer)
    while left > 0:
        n = f.readinto(view[: min(left, len(buffer))])
        if not n:
            break
        crc = zlib.crc32(view[:n], crc)
        left -= n
    return crc
