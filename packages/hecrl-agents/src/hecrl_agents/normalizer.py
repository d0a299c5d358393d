"""Observation normalisation from dataset statistics (the reference's RMS normaliser).

One mean and one (unbiased) variance per feature column, i.e. per entry of the last axis, computed
once from all dataset frames; for entity observations (entities, features) the statistics are pooled
over the entities. Normalised x = clip((x - mean) / sqrt(var + 1e-6), -5, 5), for observations, goals
and subgoals alike; subgoals are produced and consumed in this space. The statistics are streamed
(``hecrl_data.stats``): chunk by chunk in float64, never a float64 copy of the whole dataset.
"""

from __future__ import annotations

import numpy as np
import torch

from hecrl_data.stats import FeatureStats, merged

EPS = 1e-6
CLIP = 5.0
CHUNK_ROWS = 1 << 16  # frames per float64 chunk in from_frames


class ObsNormalizer(torch.nn.Module):
    """Normalises (..., F) observations with per-feature statistics; saved in checkpoints as buffers."""

    def __init__(self, mean: np.ndarray | torch.Tensor, var: np.ndarray | torch.Tensor):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32))
        self.register_buffer("var", torch.as_tensor(np.asarray(var), dtype=torch.float32))

    @classmethod
    def from_stats(cls, stats: FeatureStats) -> ObsNormalizer:
        """From streamed per-feature statistics (``FrameStore.stats`` or ``hecrl_data.stats``)."""
        return cls(stats.mean, stats.var)

    @classmethod
    def from_frames(cls, frames: np.ndarray) -> ObsNormalizer:
        """Statistics of ``frames`` (N, ..., F), pooled over every axis but the last (in chunks)."""
        return cls.from_stats(merged(frames[i : i + CHUNK_ROWS] for i in range(0, len(frames), CHUNK_ROWS)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.clamp((x - self.mean) / torch.sqrt(self.var + EPS), -CLIP, CLIP)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sqrt(self.var + EPS) + self.mean
