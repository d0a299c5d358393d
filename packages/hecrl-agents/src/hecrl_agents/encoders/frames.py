"""Shuffled single-view image batches over *every* frame of a pixel dataset, resumable exactly.

Unlike the reference (which saw only the first 400 / 50 frames of each episode, quirk Q10), one epoch
here is every frame of every episode of the split, every view of each frame, once. The order is a pure
function of (seed, epoch): the epoch's chunks (about ten frames each, see hecrl_data.episode_file) are
permuted, grouped into blocks of at least ``block_images`` images, and each block's images are shuffled.
Batches are consecutive runs of that sequence (crossing block and epoch boundaries), so the whole
stream position is ``(epoch, offset)``: ``state()`` / ``set_state()`` resume it exactly. The next block
is decompressed in a background thread while the current one is consumed.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from hecrl_data.dataset import Dataset
from hecrl_data.episode_file import DatasetError

OBS_KEY = "observations/observation"


class ImageStream:
    """Endless batches of uint8 images (batch, H, W, 3) from one split of a pixel dataset."""

    def __init__(
        self,
        dataset: Dataset,
        split: str = "train",
        batch_size: int = 32,
        seed: int = 0,
        key: str = OBS_KEY,
        block_images: int = 2048,
    ):
        spec = dataset.keys().get(key)
        if spec is None:
            raise DatasetError(f"{dataset.root} has no key {key!r}; the dataset has {sorted(dataset.keys())}")
        if np.dtype(spec["dtype"]) != np.uint8 or len(spec["shape"]) != 4 or spec["shape"][-1] != 3:
            raise DatasetError(
                f"{dataset.root}: {key!r} is {spec['shape']} {spec['dtype']}, expected pixel frames "
                "(views, H, W, 3) uint8 (collect with obs_type=pixels)"
            )
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size} must be >= 1")
        self.dataset, self.split, self.key = dataset, split, key
        self.views = int(spec["shape"][0])
        self.image_shape = tuple(spec["shape"][1:])
        self.batch_size, self.seed, self.block_images = batch_size, seed, max(1, block_images)
        self.units: list[tuple[int, int, int]] = []  # (episode, first frame, frames) per stored chunk
        for episode in dataset.episodes(split):
            with dataset.open_episode(episode, split) as ep:
                entry = ep.entry(key)
                chunks = [[0, entry["shape"][0]]] if entry.get("constant") else entry["chunks"]
                self.units += [(episode, int(first), int(count)) for first, count in chunks]
        if not self.units:
            raise DatasetError(f"{dataset.root}: split {split!r} has no frames of {key!r}")
        self.epoch_images = sum(count for _, _, count in self.units) * self.views
        self.epoch, self.offset = 0, 0
        self._layouts: dict[int, tuple[list[list[int]], np.ndarray]] = {}
        self._current: tuple[tuple[int, int], np.ndarray] | None = None
        self._pool = ThreadPoolExecutor(max_workers=1)
        self._pending: dict[tuple[int, int], object] = {}

    # ----- the deterministic order -----
    def _layout(self, epoch: int) -> tuple[list[list[int]], np.ndarray]:
        """Epoch ``epoch``'s blocks (lists of unit indices) and each block's first image offset."""
        cached = self._layouts.get(epoch)
        if cached is not None:
            return cached
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.units))
        blocks, block, size = [], [], 0
        for u in order:
            block.append(int(u))
            size += self.units[u][2] * self.views
            if size >= self.block_images:
                blocks.append(block)
                block, size = [], 0
        if block:
            blocks.append(block)
        sizes = [sum(self.units[u][2] for u in b) * self.views for b in blocks]
        layout = (blocks, np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64))
        self._layouts = {k: v for k, v in self._layouts.items() if k >= epoch - 1}  # keep it small
        self._layouts[epoch] = layout
        return layout

    def _read_block(self, epoch: int, index: int, blocks: list[list[int]]) -> np.ndarray:
        parts = []
        open_files: dict[int, object] = {}
        try:
            for u in blocks[index]:
                episode, first, count = self.units[u]
                if episode not in open_files:
                    open_files[episode] = self.dataset.open_episode(episode, self.split)
                parts.append(open_files[episode].read(self.key, first, first + count))
        finally:
            for ep in open_files.values():
                ep.close()
        images = np.concatenate(parts).reshape(-1, *self.image_shape)
        return images[np.random.default_rng([self.seed, epoch, index]).permutation(len(images))]

    def _block(self, epoch: int, index: int) -> np.ndarray:
        key = (epoch, index)
        if self._current is not None and self._current[0] == key:
            return self._current[1]
        future = self._pending.pop(key, None)
        images = (
            future.result() if future is not None else self._read_block(epoch, index, self._layout(epoch)[0])
        )
        self._pending.clear()
        self._current = (key, images)
        blocks = self._layout(epoch)[0]
        nxt = (epoch, index + 1) if index + 1 < len(blocks) else (epoch + 1, 0)
        nxt_blocks = self._layout(nxt[0])[0]  # computed here, in the consumer thread
        self._pending[nxt] = self._pool.submit(self._read_block, *nxt, nxt_blocks)
        return images

    # ----- batches -----
    def next_batch(self) -> np.ndarray:
        """The next ``batch_size`` images, (batch, H, W, 3) uint8."""
        out = np.empty((self.batch_size, *self.image_shape), dtype=np.uint8)
        filled = 0
        while filled < self.batch_size:
            starts = self._layout(self.epoch)[1]
            index = int(np.searchsorted(starts, self.offset, side="right") - 1)
            images = self._block(self.epoch, index)
            within = self.offset - int(starts[index])
            take = min(self.batch_size - filled, len(images) - within)
            out[filled : filled + take] = images[within : within + take]
            filled += take
            self.offset += take
            if self.offset >= self.epoch_images:
                self.epoch, self.offset = self.epoch + 1, 0
        return out

    def __iter__(self):
        while True:
            yield self.next_batch()

    def state(self) -> dict:
        return {
            "epoch": self.epoch,
            "offset": self.offset,
            "seed": self.seed,
            "epoch_images": self.epoch_images,
        }

    def set_state(self, state: dict) -> None:
        if state.get("seed") != self.seed or state.get("epoch_images") != self.epoch_images:
            raise DatasetError(
                f"cannot resume the image stream: saved seed {state.get('seed')} over "
                f"{state.get('epoch_images')} images per epoch, this one has seed {self.seed} over "
                f"{self.epoch_images} (the dataset or the seed changed)"
            )
        self.epoch, self.offset = int(state["epoch"]), int(state["offset"])

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


def fixed_images(
    dataset: Dataset, split: str, count: int, seed: int = 12345, key: str = OBS_KEY
) -> np.ndarray:
    """The same ``count`` images every call (a validation set), or fewer if the split is smaller."""
    stream = ImageStream(dataset, split, batch_size=1, seed=seed, key=key, block_images=max(count, 1))
    count = min(count, stream.epoch_images)
    stream.batch_size = count
    try:
        return stream.next_batch()
    finally:
        stream.close()
