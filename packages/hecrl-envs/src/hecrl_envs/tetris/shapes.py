"""The seven Tetris blocks of Push-Tetris: cells, colours, polygons and centres of gravity.

Body-local coordinates in world pixels (the world is 512 x 512, y down), 30 px per cell, every block
4 cells (3600 px^2) and mass 1. A block's reported position is the world location of its local origin
(0, 0); a local vertex v is at p + R(theta) v. The polygons and colours are the reference's
(../shared/spec/envs.md 4.3).

Centre of gravity: the reference takes the unweighted mean of the polygon centroids, which is the true
centroid for S, Z, L and J (equal-area parts) but not for T ((0, 30) instead of (0, 22.5)). The T's
true centroid is our default; ``reference_cog=True`` restores the reference's (it changes how a pushed
T turns).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CELL = 30.0
SAMPLES_PER_CELL = 10  # coverage quadrature: 400 points per block


def _box(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


@dataclass(frozen=True)
class Shape:
    name: str
    index: int
    """Type index: the state one-hot sets slot index + 1 (slot 0 is the agent)."""
    color: tuple[int, int, int]
    """RGB, exact in rendered images (masks are taken by colour)."""
    polygons: tuple[np.ndarray, ...]
    """Convex parts, (V, 2) local vertices each."""

    def centroid(self) -> np.ndarray:
        """Area-weighted centroid of the parts: the true centre of gravity."""
        areas = np.array([_area(p) for p in self.polygons])
        centres = np.array([p.mean(axis=0) for p in self.polygons])  # rectangles: the mean of the corners
        return (areas[:, None] * centres).sum(axis=0) / areas.sum()

    def reference_cog(self) -> np.ndarray:
        """The reference's centre of gravity: the unweighted mean of the part centroids."""
        return np.mean([p.mean(axis=0) for p in self.polygons], axis=0)

    def area(self) -> float:
        return float(sum(_area(p) for p in self.polygons))

    def boxes(self) -> np.ndarray:
        """(parts, 4) local [x0, x1, y0, y1] of the axis-aligned rectangular parts."""
        return np.array([[p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max()] for p in self.polygons])

    def sample_points(self, per_cell: int = SAMPLES_PER_CELL) -> np.ndarray:
        """(K, 2) local points on a regular grid, ``per_cell`` x ``per_cell`` per 30 px cell: the
        quadrature of the coverage integral."""
        points = []
        for x0, x1, y0, y1 in self.boxes():
            step = CELL / per_cell
            xs = np.arange(x0 + step / 2, x1, step)
            ys = np.arange(y0 + step / 2, y1, step)
            points.append(np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2))
        return np.concatenate(points)


def _area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


SHAPES: dict[str, Shape] = {
    s.name: s
    for s in (
        Shape("O", 0, (255, 255, 0), (_box(-30, 30, -30, 30),)),
        Shape("I", 1, (0, 255, 255), (_box(-15, 15, -60, 60),)),
        Shape("S", 2, (255, 0, 0), (_box(-60, 0, 0, 30), _box(-30, 30, -30, 0))),
        Shape("Z", 3, (0, 255, 0), (_box(0, 60, 0, 30), _box(-30, 30, -30, 0))),
        Shape("L", 4, (0, 0, 255), (_box(-30, 0, 0, 60), _box(-60, 0, -30, 0))),
        Shape("J", 5, (255, 165, 0), (_box(0, 30, 0, 60), _box(0, 60, -30, 0))),
        Shape("T", 6, (160, 32, 240), (_box(-45, 45, 0, 30), _box(-15, 15, 30, 60))),
    )
}
NAMES = tuple(SHAPES)


def world_polygons(shape: Shape, pose: np.ndarray) -> list[np.ndarray]:
    """The parts of ``shape`` at pose (x, y, theta) in world pixels."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rotation = np.array([[c, -s], [s, c]])
    return [p @ rotation.T + pose[:2] for p in shape.polygons]
