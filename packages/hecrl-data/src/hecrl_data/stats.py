"""Per-feature statistics of a key in one streaming pass: count, mean, variance, min and max.

The agents normalise with per-feature statistics of the dataset (the feature is the last axis; entity
frames (M, F) pool their M entities). Holding every frame as float64 to compute them costs eight bytes
per value, more than the dataset itself, so they are computed chunk by chunk instead, each chunk in
float64 and merged exactly into the running moments (Chan, Golub and LeVeque's pairwise update of the
mean and of the sum of squared deviations, numerically stable). Every path (arrays in RAM, the memmap
cache, episode files) takes one chunk per episode in episode order, so all give bit-identical results.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from hecrl_data.dataset import Dataset
from hecrl_data.episode_file import DatasetError


@dataclass
class FeatureStats:
    """Running moments and range of per-feature values (float64 arrays of the last axis' size)."""

    count: int
    """Values seen per feature (frames x entities)."""
    mean: np.ndarray
    """Mean per feature."""
    m2: np.ndarray
    """Sum of squared deviations from the mean per feature (variance = m2 / (count - 1))."""
    minimum: np.ndarray
    """Smallest value per feature."""
    maximum: np.ndarray
    """Largest value per feature."""

    @classmethod
    def of(cls, frames: np.ndarray) -> FeatureStats:
        """The statistics of one chunk ``frames`` (N, ..., F), pooled over every axis but the last."""
        frames = np.asarray(frames)
        width = frames.shape[-1] if frames.ndim > 1 else 1
        flat = frames.reshape(-1, width).astype(np.float64)
        if len(flat) == 0:
            raise ValueError(f"no values to take statistics of (frames of shape {frames.shape})")
        mean = flat.mean(axis=0)
        deviation = flat - mean
        return cls(
            count=len(flat),
            mean=mean,
            m2=np.einsum("ij,ij->j", deviation, deviation),
            minimum=flat.min(axis=0),
            maximum=flat.max(axis=0),
        )

    def merge(self, other: FeatureStats) -> FeatureStats:
        """The statistics of both sets of values together."""
        if self.mean.shape != other.mean.shape:
            raise ValueError(f"cannot merge statistics of {self.mean.shape} and {other.mean.shape} features")
        count = self.count + other.count
        delta = other.mean - self.mean
        return FeatureStats(
            count=count,
            mean=self.mean + delta * (other.count / count),
            m2=self.m2 + other.m2 + delta**2 * (self.count * other.count / count),
            minimum=np.minimum(self.minimum, other.minimum),
            maximum=np.maximum(self.maximum, other.maximum),
        )

    @property
    def var(self) -> np.ndarray:
        """Unbiased variance per feature (ddof = 1), as ``np.var(..., ddof=1)``."""
        return self.m2 / (self.count - 1) if self.count > 1 else np.full_like(self.m2, np.nan)

    def to_json(self) -> dict:
        """Plain lists (JSON keeps float64 values exactly)."""
        return {
            "count": self.count,
            **{k: getattr(self, k).tolist() for k in ("mean", "m2", "minimum", "maximum")},
        }

    @classmethod
    def from_json(cls, data: dict) -> FeatureStats:
        arrays = {k: np.asarray(data[k], dtype=np.float64) for k in ("mean", "m2", "minimum", "maximum")}
        return cls(count=int(data["count"]), **arrays)


def merged(chunks: Iterable[np.ndarray]) -> FeatureStats:
    """Statistics over all ``chunks`` (each (N, ..., F)), merged in order."""
    total = None
    for chunk in chunks:
        if len(chunk) == 0:
            continue
        part = FeatureStats.of(chunk)
        total = part if total is None else total.merge(part)
    if total is None:
        raise ValueError("no values to take statistics of (every chunk is empty)")
    return total


def array_stats(array: np.ndarray, rows_per_episode: np.ndarray) -> FeatureStats:
    """Statistics of a key's concatenated episodes, one chunk per episode (``rows_per_episode``)."""
    starts = np.concatenate([[0], np.cumsum(rows_per_episode)])
    return merged(array[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True))


def dataset_stats(dataset: Dataset, key: str, split: str = "train") -> FeatureStats:
    """Statistics of ``key`` over the split's episode files, reading one episode at a time."""

    def episodes():
        for index in dataset.episodes(split):
            with dataset.open_episode(index, split) as ep:
                yield ep.read(key)

    try:
        return merged(episodes())
    except ValueError as error:
        raise DatasetError(f"{dataset.root}: split {split!r} has no frames of {key!r}") from error
