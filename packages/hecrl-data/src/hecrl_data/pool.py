"""Disk-backed observation access with high throughput: episode pools and frame streams.

Random single-frame reads from compressed files are slow (each decompresses a whole chunk), so
neither reader does them. Both read whole compressed units in a background thread and sample from
what is already decompressed in memory:

- ``EpisodePool``: a set of decompressed episodes for the goal-conditioned sampler (goals and
  subgoals must come from the same episode). After each batch the thread swaps one pool episode for a
  fresh random one, so over training every episode takes its turn.
- ``FrameStream``: an endless iterator of shuffled frame batches for encoder training; a thread
  decodes chunks in random order into a shuffle buffer.
"""

from __future__ import annotations

import queue
import threading

import numpy as np

from hecrl_data.dataset import Dataset
from hecrl_data.episode_file import DatasetError


class EpisodePool:
    """``size`` decompressed episodes of one key, refreshed one episode per finished batch."""

    def __init__(self, dataset: Dataset, split: str, key: str, size: int, seed: int | None = None):
        self.dataset, self.split, self.key = dataset, split, key
        self.all = np.array(dataset.episodes(split))
        if len(self.all) == 0:
            raise DatasetError(f"{dataset.root}: split {split!r} has no episodes")
        self.rng = np.random.default_rng(seed)
        self.size = min(size, len(self.all))
        first = self.rng.choice(self.all, size=self.size, replace=False)
        self._pool = {int(e): self._read(e) for e in first}  # replaced whole (copy on write), never mutated
        self._order = list(self._pool)
        self._wake = threading.Semaphore(0)
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = None
        if self.size < len(self.all):
            self._thread = threading.Thread(target=self._refresh_forever, daemon=True)
            self._thread.start()

    def _read(self, episode) -> np.ndarray:
        with self.dataset.open_episode(int(episode), self.split) as ep:
            return ep.read(self.key)

    def _refresh_forever(self) -> None:
        try:
            self._refresh_loop()
        except BaseException as error:  # handed to the sampling thread by snapshot()
            self._error = error

    def _refresh_loop(self) -> None:
        while not self._stop.is_set():
            if not self._wake.acquire(timeout=0.5):
                continue
            current = self._pool
            candidates = np.setdiff1d(self.all, np.fromiter(current, dtype=np.int64))
            fresh = int(self.rng.choice(candidates))
            frames = self._read(fresh)
            victim = self._order.pop(0)
            pool = {k: v for k, v in current.items() if k != victim}
            pool[fresh] = frames
            self._order.append(fresh)
            self._pool = pool

    def snapshot(self) -> dict[int, np.ndarray]:
        """The pool as it is now: episode index -> frames (T + 1, ...). Later swaps do not change it."""
        if self._error is not None:
            raise DatasetError(f"the episode pool's reader thread failed: {self._error}") from self._error
        return self._pool

    def batch_done(self) -> None:
        if self._thread is not None:
            self._wake.release()

    def close(self) -> None:
        self._stop.set()


class FrameStream:
    """Endless shuffled batches of single frames of one key (for encoder training)."""

    def __init__(
        self,
        dataset: Dataset,
        key: str = "observations/observation",
        split: str = "train",
        batch_size: int = 256,
        buffer_frames: int = 8192,
        seed: int | None = None,
    ):
        self.dataset, self.key, self.split = dataset, key, split
        self.batch_size = batch_size
        self.rng = np.random.default_rng(seed)
        self.units = [(e, first, count) for e in dataset.episodes(split) for first, count in self._chunks(e)]
        if not self.units:
            raise DatasetError(f"{dataset.root}: split {split!r} has no frames of {key!r}")
        self.buffer_frames = buffer_frames
        self._queue: queue.Queue = queue.Queue(maxsize=64)
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(
            target=self._produce, args=(int(self.rng.integers(2**63)),), daemon=True
        )
        self._thread.start()

    def _chunks(self, episode: int) -> list[tuple[int, int]]:
        with self.dataset.open_episode(episode, self.split) as ep:
            return [tuple(c) for c in ep.entry(self.key)["chunks"]]

    def _produce(self, seed: int) -> None:
        try:
            self._produce_loop(seed)
        except BaseException as error:  # handed to the consumer by __iter__
            self._error = error

    def _next_chunk(self) -> np.ndarray:
        while True:
            try:
                return self._queue.get(timeout=0.5)
            except queue.Empty:
                if self._error is not None:
                    raise DatasetError(
                        f"the frame stream's reader thread failed: {self._error}"
                    ) from self._error
                if not self._thread.is_alive():
                    raise DatasetError("the frame stream's reader thread stopped") from None

    def _produce_loop(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        open_files: dict[int, object] = {}
        while not self._stop.is_set():
            for k in rng.permutation(len(self.units)):  # one epoch over all chunks, in random order
                episode, first, count = self.units[k]
                ep = open_files.get(episode)
                if ep is None:
                    if len(open_files) > 64:
                        for old in open_files.values():
                            old.close()
                        open_files.clear()
                    ep = open_files[episode] = self.dataset.open_episode(episode, self.split)
                frames = ep.read(self.key, first, first + count)
                while not self._stop.is_set():
                    try:
                        self._queue.put(frames, timeout=0.5)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set():
                    return

    def __iter__(self):
        buffer = None
        filled = 0
        while True:
            # Take in what the reader thread has decoded (at least one chunk per batch).
            incoming = [self._next_chunk()]
            while True:
                try:
                    incoming.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            for frames in incoming:
                if buffer is None:
                    buffer = np.empty((self.buffer_frames, *frames.shape[1:]), dtype=frames.dtype)
                fill = min(len(frames), self.buffer_frames - filled)  # first fill the buffer in order,
                buffer[filled : filled + fill] = frames[:fill]
                filled += fill
                rest = frames[fill:]  # then overwrite random slots
                if len(rest):
                    buffer[self.rng.integers(self.buffer_frames, size=len(rest))] = rest
            if filled < min(self.buffer_frames, self.batch_size):
                continue
            yield buffer[self.rng.integers(filled, size=self.batch_size)]

    def close(self) -> None:
        self._stop.set()
