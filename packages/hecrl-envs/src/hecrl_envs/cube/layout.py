"""Cube constants and placement samplers (initial states, goals, collector targets)."""

from __future__ import annotations

import numpy as np

CUBE_HALF_SIZE = 0.02
CUBE_DENSITY = 8000.0  # the reference's datasets were collected with 8000 (OGBench: 1240); mass 0.512 kg
MAX_CUBES = 6
OBJECT_SAMPLING_BOUNDS = np.array([[0.30, -0.30], [0.55, 0.30]])  # xy, also used for goals
TABLE_Z = CUBE_HALF_SIZE
# Cubes closer than one cube diagonal (in xy) would overlap at some yaw.
MIN_XY_SEPARATION = 2 * 2 * CUBE_HALF_SIZE * np.sqrt(2) / 2
SUCCESS_THRESHOLD = 0.04  # metres, 3-D distance of each cube to its goal

# (name, RGBA) in palette order; the palette index is the cube's identity in the default one-hot.
PALETTE = (
    ("red", (0.96, 0.26, 0.33, 1.0)),
    ("green", (0.06, 0.74, 0.21, 1.0)),
    ("blue", (0.35, 0.55, 0.91, 1.0)),
    ("orange", (1.00, 0.69, 0.21, 1.0)),
    ("purple", (0.61, 0.28, 0.82, 1.0)),
    ("cyan", (0.00, 0.85, 0.85, 1.0)),
)

GOAL_LAYOUTS = ("pick_place", "stack", "stack_pairs")


def sample_free_xy(
    rng: np.random.Generator, count: int, occupied: np.ndarray | None = None, max_tries: int = 10_000
) -> np.ndarray:
    """``count`` xy positions in the object bounds, each one cube diagonal away from the others.

    ``occupied`` (k, 2 or 3) are positions the new ones must also keep clear of.
    """
    placed = [] if occupied is None else [np.asarray(p)[:2] for p in occupied]
    out = []
    for _ in range(count):
        for _ in range(max_tries):
            xy = rng.uniform(OBJECT_SAMPLING_BOUNDS[0], OBJECT_SAMPLING_BOUNDS[1])
            if all(np.linalg.norm(xy - p) > MIN_XY_SEPARATION for p in placed):
                break
        else:
            raise RuntimeError(f"could not place {count} cubes without overlap in {max_tries} tries")
        placed.append(xy)
        out.append(xy)
    return np.array(out).reshape(count, 2)


def sample_goal_positions(rng: np.random.Generator, num_cubes: int, layout: str) -> np.ndarray:
    """Goal positions (num_cubes, 3) for a goal layout.

    - ``pick_place``: every cube on the table at a free random position.
    - ``stack``: one tower of all cubes, cube 0 at the bottom.
    - ``stack_pairs``: towers of two, cube 2k at the bottom and cube 2k + 1 on top.
    """
    if layout == "pick_place":
        xy = sample_free_xy(rng, num_cubes)
        return np.column_stack([xy, np.full(num_cubes, TABLE_Z)])
    if layout == "stack":
        xy = sample_free_xy(rng, 1)[0]
        return np.array([[xy[0], xy[1], TABLE_Z + 2 * CUBE_HALF_SIZE * k] for k in range(num_cubes)])
    if layout == "stack_pairs":
        positions: list[np.ndarray] = []
        for i in range(num_cubes):
            if i % 2 == 1:
                below = positions[-1]
                positions.append(np.array([below[0], below[1], TABLE_Z + 2 * CUBE_HALF_SIZE]))
            else:
                xy = sample_free_xy(rng, 1, occupied=np.array(positions) if positions else None)[0]
                positions.append(np.array([xy[0], xy[1], TABLE_Z]))
        return np.array(positions)
    raise ValueError(f"goal layout {layout!r} is not one of {GOAL_LAYOUTS}")
