"""Reconstruction sheets for encoder training: input | reconstruction (| particle positions), as PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hecrl_agents.encoders.base import autocast, images_to_tensor, tensor_to_images

GAP = 2


def draw_dots(image: np.ndarray, positions: np.ndarray, radius: int = 1, color=(255, 0, 255)) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with a dot at each (y, x) position in [-1, 1] (align-corners pixels)."""
    out = image.copy()
    h, w = out.shape[:2]
    for y, x in np.asarray(positions, dtype=np.float64).reshape(-1, 2):
        if not (np.isfinite(y) and np.isfinite(x)):
            continue
        r, c = int(round((y + 1) / 2 * (h - 1))), int(round((x + 1) / 2 * (w - 1)))
        r0, r1, c0, c1 = (
            max(r - radius, 0),
            min(r + radius + 1, h),
            max(c - radius, 0),
            min(c + radius + 1, w),
        )
        if r0 < r1 and c0 < c1:
            out[r0:r1, c0:c1] = color
    return out


@torch.no_grad()
def reconstruction_sheet(model, images: np.ndarray, device="cpu", precision: str = "fp32") -> np.ndarray:
    """One row per image: input, reconstruction and, for DLP, the input with its particles as dots."""
    x = images_to_tensor(images, int(model.config.image_size), device)
    with autocast(precision, device):
        recon = tensor_to_images(model.reconstruct(x).float())
        particles = model.encode(x).float().cpu().numpy() if model.kind == "dlp" else None
    rows = []
    for i, image in enumerate(np.asarray(images)):
        columns = [image, recon[i]]
        if particles is not None:
            columns.append(draw_dots(image, particles[i, :, 0:2]))
        rows.append(_hstack(columns))
    return _vstack(rows)


def _hstack(images: list[np.ndarray]) -> np.ndarray:
    gap = np.full((images[0].shape[0], GAP, 3), 255, dtype=np.uint8)
    parts = [images[0]]
    for image in images[1:]:
        parts += [gap, image]
    return np.concatenate(parts, axis=1)


def _vstack(rows: list[np.ndarray]) -> np.ndarray:
    gap = np.full((GAP, rows[0].shape[1], 3), 255, dtype=np.uint8)
    parts = [rows[0]]
    for row in rows[1:]:
        parts += [gap, row]
    return np.concatenate(parts, axis=0)


def write_png(path: str | Path, image: np.ndarray) -> Path:
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.asarray(image, dtype=np.uint8))
    return path
