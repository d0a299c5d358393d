"""The arrays the samplers index, held in RAM or memory-mapped from the cache (``hecrl_data.cache``).

A ``FrameStore`` holds, for a few keys of one split, all frames episode after episode (as
``Dataset.load`` returns them) and the transitions per episode. Both kinds hold the same values in the
same order, so a sampler draws bit-identical batches from either: only memory use and start-up differ.

- ``ram``: the keys are decompressed into memory at start (the peak is the arrays plus one episode).
- ``memmap``: the keys are memory-mapped from flat cache files, built once per dataset. The process's
  own (anonymous) memory does not grow with the dataset: the frames are page-cache pages, shared
  between runs on the same dataset and reclaimed by the kernel under memory pressure. They count in the
  process's RSS while mapped, though (as ``RssFile``), up to the cache's size. ``resident_limit`` caps
  that too: the store drops its page mappings whenever they add up to that many bytes (the pages stay
  cached), for schedulers that police RSS. The cap costs speed when the cache is much larger than it,
  since most reads then fault their page in again (``bench_memory.py``: about 5x slower sampling).
- ``auto``: memmap when the keys take more than ``AUTO_MEMMAP_BYTES``, else RAM.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hecrl_data.cache import cache_folder, open_cached_key
from hecrl_data.dataset import Dataset
from hecrl_data.episode_file import DatasetError
from hecrl_data.stats import FeatureStats, array_stats

STORAGES = ("auto", "ram", "memmap")
AUTO_MEMMAP_BYTES = 1 << 30
CHECK_EVERY = 4  # batches between two looks at the resident size (memmap caches over a resident_limit only)
PAGE = 4096


def rows_per_episode(key: str, transitions: np.ndarray) -> np.ndarray:
    """Frames of ``key`` per episode: T + 1 for observation keys, T for the others."""
    return transitions + 1 if key.startswith("observations") else transitions


class FrameStore:
    """Per key, all frames of one split (RAM arrays or read-only memmaps); see the module docstring."""

    def __init__(
        self,
        arrays: dict[str, np.ndarray],
        episodes: np.ndarray,
        transitions: np.ndarray,
        storage: str,
        stats: dict[str, FeatureStats] | None = None,
        mappings: list | None = None,
        resident_limit: int | None = None,
    ):
        self.arrays = arrays
        self.episodes = episodes
        """Episode index on disk of each position."""
        self.lengths = transitions
        """Transitions per episode, by position."""
        self.storage = storage
        """'ram' or 'memmap'."""
        self._stats = dict(stats or {})
        self._mappings = mappings or []
        mapped = sum(len(m.mapping) for m in self._mappings)
        self._trim = resident_limit is not None and mapped > resident_limit
        self._limit = resident_limit
        self._batches = 0
        self._baseline = (_shared_bytes() or 0) if self._trim else 0

    def stats(self, key: str) -> FeatureStats:
        """Per-feature statistics of ``key`` (one chunk per episode: identical in RAM and memmap)."""
        if key not in self._stats:
            if key not in self.arrays:
                raise KeyError(f"{key!r} is not in this store (it holds {sorted(self.arrays)})")
            self._stats[key] = array_stats(self.arrays[key], rows_per_episode(key, self.lengths))
        return self._stats[key]

    def batch_done(self) -> None:
        """Called after each batch: keeps the mapped pages under ``resident_limit`` (if one is set)."""
        if not self._trim:
            return
        self._batches += 1
        if self._batches % CHECK_EVERY:
            return
        shared = _shared_bytes()
        if shared is None or shared - self._baseline > self._limit:  # without /proc: at every look
            for cached in self._mappings:
                cached.release()
            self._baseline = _shared_bytes() or 0


def _shared_bytes() -> int | None:
    """File-backed resident bytes of this process (``/proc/self/statm``'s third field; None without /proc)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[2]) * PAGE
    except FileNotFoundError:
        return None


def stored_bytes(dataset: Dataset, keys: list[str], split: str) -> int:
    """Bytes the keys take uncompressed (from the metadata's transition count when it has one)."""
    n_episodes = len(dataset.episodes(split))
    transitions = dataset.metadata.get("transitions", {}).get(split)
    if transitions is None:
        transitions = sum(dataset.episode_length(i, split) for i in dataset.episodes(split))
    total = 0
    for key in keys:
        spec = dataset.keys()[key]
        frames = int(transitions) + (n_episodes if key.startswith("observations") else 0)
        total += frames * int(np.prod(spec["shape"], dtype=np.int64)) * np.dtype(spec["dtype"]).itemsize
    return total


def open_store(
    dataset: Dataset,
    keys: list[str],
    split: str = "train",
    storage: str = "auto",
    cache_dir: str | Path | None = None,
    resident_limit: int | None = None,
) -> FrameStore:
    """The ``keys`` of ``split`` in RAM or memory-mapped (``storage``: auto, ram or memmap).

    ``cache_dir``: where memmap caches go when the dataset directory is read-only (default: inside the
    dataset, ``DIR/memmap-cache``); ``resident_limit``: bytes of mapped cache pages the process may hold
    (None: no cap).
    """
    if storage not in STORAGES:
        raise ValueError(f"storage={storage!r} is not one of {STORAGES}")
    missing = [key for key in keys if key not in dataset.keys()]
    if missing:
        raise DatasetError(f"{dataset.root}: no key {missing[0]!r}; the dataset has {sorted(dataset.keys())}")
    if not dataset.episodes(split):
        raise DatasetError(f"{dataset.root}: split {split!r} has no complete episodes")
    if storage == "auto":
        storage = "memmap" if stored_bytes(dataset, keys, split) > AUTO_MEMMAP_BYTES else "ram"
    if storage == "ram":
        arrays, transitions = dataset.load(keys, split)
        return FrameStore(arrays, np.array(dataset.episodes(split)), transitions, "ram")
    folder = cache_folder(dataset, cache_dir)
    fingerprint = dataset.fingerprint(split)
    cached = {k: open_cached_key(dataset, split, k, folder, fingerprint) for k in keys}
    first = cached[keys[0]]
    for c in cached.values():
        if not (
            np.array_equal(c.episodes, first.episodes) and np.array_equal(c.transitions, first.transitions)
        ):
            raise DatasetError(f"{c.path} and {first.path} describe different episodes; delete {folder}")
    stats = {k: c.stats for k, c in cached.items() if c.stats is not None}
    return FrameStore(
        {k: c.array for k, c in cached.items()},
        first.episodes,
        first.transitions,
        "memmap",
        stats=stats,
        mappings=list(cached.values()),
        resident_limit=resident_limit,
    )
