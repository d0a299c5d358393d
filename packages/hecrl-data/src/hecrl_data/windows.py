"""Short state+action windows with a hindsight goal: the EC-Diffuser training data (its ``GoalDataset``).

A row starts at a transition t drawn uniformly over all transitions of the split (the reference indexes
every (episode, start) pair, so longer episodes give more rows). For an episode of T transitions with
frames f_0..f_T and actions a_0..a_{T-1}, the window of horizon H has H slots:

- slot k = 0..H-2: (f_{t+k}, a_{t+k}) while t + k < T; past the episode end it repeats the last entry of
  the sequence, which is the goal slot (f_T, zero action), exactly as the reference pads;
- slot H-1: the goal f_T (the episode's final frame, i.e. hindsight) with a zero action placeholder.

Actions are returned raw; the agent normalises them, so the placeholder is the *normalised* raw zero,
as in the reference. Observations (states or encoded latents) and actions come from a ``FrameStore``,
in RAM or memory-mapped (``storage``), so batches are reproducible from the seed and identical either
way; float16 frames are returned as float32.
"""

from __future__ import annotations

import numpy as np

from hecrl_data.dataset import Dataset
from hecrl_data.episode_file import DatasetError
from hecrl_data.storage import open_store


class WindowSampler:
    """Batches of (B, H, M, F) observation windows whose last slot is the hindsight goal; see the module."""

    def __init__(
        self,
        dataset: Dataset,
        horizon: int = 5,
        batch_size: int = 64,
        split: str = "train",
        seed: int | None = None,
        observation_key: str = "observations/observation",
        storage: str = "auto",
        cache_dir: str | None = None,
        resident_limit: int | None = None,
    ):
        """``storage``, ``cache_dir``, ``resident_limit``: see ``hecrl_data.storage.open_store``."""
        if horizon < 2:
            raise ValueError(f"horizon={horizon}: a window needs at least 2 slots (a state and the goal)")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.horizon, self.batch_size = horizon, batch_size
        self.rng = np.random.default_rng(seed)
        self.dataset = dataset
        spec = dataset.keys().get(observation_key)
        if spec is None:
            raise DatasetError(f"{dataset.root}: no key {observation_key!r}; it has {sorted(dataset.keys())}")
        if len(spec["shape"]) != 2 or np.dtype(spec["dtype"]).kind != "f":
            raise DatasetError(
                f"{dataset.root}: {observation_key!r} frames are {spec['shape']} {spec['dtype']}; "
                "WindowSampler needs float entity frames (M, F) (states or encoded latents)"
            )
        self.store = open_store(
            dataset, [observation_key, "actions"], split, storage, cache_dir, resident_limit
        )
        self.observations = self.store.arrays[observation_key]
        self.actions = self.store.arrays["actions"]
        self._widen = self.observations.dtype.itemsize < 4  # float16 storage: float32 batches
        lengths = self.store.lengths
        self.lengths = lengths  # transitions per episode
        total = int(lengths.sum())
        if total < batch_size:
            raise ValueError(
                f"split {split!r} of {dataset.root} has {total} transitions, "
                f"fewer than batch_size={batch_size}"
            )
        self.frame_offsets = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]])
        self.action_offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])

    def sample(self, batch_size: int | None = None) -> dict[str, np.ndarray]:
        """observations (B, H, M, F) with the goal as slot H-1, actions (B, H, A), goals (B, M, F), and the
        episode position / start index of every row."""
        b = self.batch_size if batch_size is None else batch_size
        flat = self.rng.integers(0, int(self.lengths.sum()), size=b)
        episodes = np.searchsorted(self.action_offsets, flat, side="right") - 1
        t = flat - self.action_offsets[episodes]
        T = self.lengths[episodes]
        k = t[:, None] + np.arange(self.horizon)[None]  # (B, H) frame index of every slot
        real = k < T[:, None]
        real[:, -1] = False  # the goal slot
        frames = self.frame_offsets[episodes][:, None] + np.where(real, k, T[:, None])
        steps = self.action_offsets[episodes][:, None] + np.minimum(k, T[:, None] - 1)
        actions = np.where(real[..., None], self.actions[steps], 0.0).astype(np.float32)
        batch = {
            "observations": self._float32(self.observations[frames]),
            "actions": actions,
            "goals": self._float32(self.observations[self.frame_offsets[episodes] + T]),
            "episode": episodes,
            "t": t,
        }
        self.store.batch_done()
        return batch

    def _float32(self, frames: np.ndarray) -> np.ndarray:
        return frames.astype(np.float32) if self._widen else frames

    def close(self) -> None:
        """Nothing to release (kept for the trainer's sampler interface)."""
