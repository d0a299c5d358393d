"""Scene configurations: the five evaluation tasks, random scenes, success components and subtasks.

A *configuration* is what the success test looks at: cube positions, the drawer and window slide
positions and the two button (lock) states. Its vector form, the GoalEnv ``achieved_goal`` /
``desired_goal``, is ``[cube_0 xyz, ..., drawer q, window q, button_0, button_1]``: 3 n + 4 numbers.

Button states: 1 = unlocked, 0 = locked; button 0 locks the drawer, button 1 the window. The drawer
slides over [-0.16, 0] (-0.16 = open), the window over [0, 0.2] (0.2 = open).

The task table is the paper's (HECRL's changes to OGBench's scene tasks: task 3 starts with the cube at
y = 0, tasks 4 and 5 end with the cube in an *open, locked* drawer so the goal image shows it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DRAWER_RANGE = (-0.16, 0.0)
WINDOW_RANGE = (0.0, 0.2)
CUBE_Z = 0.02
# Cube start/target region of random scenes (x, y), from OGBench's scene.
OBJECT_BOUNDS = np.array([[0.30, -0.07], [0.45, 0.18]])
SUCCESS_DISTANCE = 0.04  # cube (3-D), drawer and window (joint) tolerance
DRAWER_CENTRE = np.array([0.33, -0.24, 0.066])  # a cube target inside the open drawer
IN_DRAWER_GOAL = (0.33, -0.256, 0.065986)  # tasks 4 and 5 (HECRL: open drawer; OGBench: y -0.356, closed)
MIN_CUBE_SEPARATION = 0.05  # two cubes of a random scene start at least this far apart (xy)


@dataclass(frozen=True)
class Configuration:
    """One scene configuration (see the module docstring for units)."""

    cubes: tuple[tuple[float, float, float], ...]
    buttons: tuple[int, int]
    drawer: float
    window: float

    def vector(self) -> np.ndarray:
        return configuration_vector(np.array(self.cubes), self.drawer, self.window, np.array(self.buttons))


def configuration_vector(cubes: np.ndarray, drawer: float, window: float, buttons: np.ndarray) -> np.ndarray:
    return np.concatenate([np.asarray(cubes, dtype=np.float64).ravel(), [drawer, window], buttons]).astype(
        np.float64
    )


@dataclass(frozen=True)
class Task:
    name: str
    init: Configuration
    goal: Configuration
    chains: tuple[tuple[str, ...], ...]
    """Subtasks: each chain is done in order, chains are independent of each other."""


# Second cube rows (num_cubes = 2): (init, goal) per task, from the reference.
_SECOND_CUBE = {
    1: ((0.35, -0.05, 0.02), (0.35, -0.05, 0.02)),
    2: ((0.35, 0.05, 0.02), (0.35, 0.05, 0.02)),
    3: ((0.30, 0.00, 0.02), (0.30, 0.15, 0.02)),
    4: ((0.35, 0.15, 0.02), (0.35, 0.05, 0.02)),
    5: ((0.35, 0.05, 0.02), (0.35, 0.15, 0.02)),
}
_FIRST_CUBE = {
    1: ((0.35, 0.05, 0.02), (0.35, 0.05, 0.02)),
    2: ((0.35, -0.05, 0.02), (0.35, -0.05, 0.02)),
    3: ((0.40, 0.00, 0.02), (0.40, 0.15, 0.02)),
    4: ((0.35, 0.05, 0.02), IN_DRAWER_GOAL),
    5: ((0.35, 0.15, 0.02), IN_DRAWER_GOAL),
}
# (name, init buttons, init drawer, init window, goal buttons, goal drawer, goal window, subtask chains)
_TABLE = {
    1: ("task1_open", (1, 1), 0.0, 0.0, (1, 1), -0.16, 0.2, (("open_drawer",), ("open_window",))),
    2: (
        "task2_unlock_and_lock",
        (0, 0),
        -0.16,
        0.2,
        (0, 0),
        0.0,
        0.0,
        (("unlock_drawer", "close_drawer", "lock_drawer"), ("unlock_window", "close_window", "lock_window")),
    ),
    3: (
        "task3_rearrange_medium",
        (1, 0),
        0.0,
        0.2,
        (1, 1),
        -0.16,
        0.0,
        (("open_drawer",), ("unlock_window", "close_window"), ("move_cube",)),
    ),
    # Task 4 starts with the drawer locked (as the reference codes it), so it needs an unlock first.
    4: (
        "task4_put_in_drawer",
        (0, 0),
        0.0,
        0.0,
        (0, 0),
        -0.16,
        0.0,
        (("unlock_drawer", "open_drawer", "lock_drawer"), ("move_cube",)),
    ),
    5: (
        "task5_rearrange_hard",
        (0, 0),
        0.0,
        0.0,
        (0, 0),
        -0.16,
        0.2,
        (
            ("unlock_drawer", "open_drawer", "lock_drawer"),
            ("move_cube",),
            ("unlock_window", "open_window", "lock_window"),
        ),
    ),
}
TASK_IDS = tuple(_TABLE)


def task(task_id: int, num_cubes: int = 1) -> Task:
    """The evaluation task ``task_id`` (1..5) for one or two cubes."""
    if isinstance(task_id, bool) or not isinstance(task_id, (int, np.integer)) or task_id not in _TABLE:
        raise ValueError(f"task_id={task_id!r} is not a Scene task; use an integer in 1..5")
    name, b0, d0, w0, b1, d1, w1, chains = _TABLE[int(task_id)]
    rows = [_FIRST_CUBE[int(task_id)], _SECOND_CUBE[int(task_id)]][:num_cubes]
    init = Configuration(tuple(r[0] for r in rows), b0, d0, w0)
    goal = Configuration(tuple(r[1] for r in rows), b1, d1, w1)
    return Task(name, init, goal, chains)


def random_configuration(rng: np.random.Generator, num_cubes: int) -> Configuration:
    """A random scene (the data-collection start): cubes in OBJECT_BOUNDS, random locks and slides."""
    cubes: list[np.ndarray] = []
    while len(cubes) < num_cubes:  # (the reference draws two cubes without a collision check)
        xy = rng.uniform(OBJECT_BOUNDS[0], OBJECT_BOUNDS[1])
        if all(np.linalg.norm(xy - c[:2]) >= MIN_CUBE_SEPARATION for c in cubes):
            cubes.append(np.array([xy[0], xy[1], CUBE_Z]))
    buttons = rng.integers(0, 2, size=2)
    drawer = rng.uniform(*DRAWER_RANGE)
    window = rng.uniform(*WINDOW_RANGE)
    return Configuration(
        tuple(tuple(float(v) for v in c) for c in cubes), (int(buttons[0]), int(buttons[1])), drawer, window
    )


# ----- success -----
def split_vector(goal: np.ndarray, num_cubes: int):
    """(cubes (..., n, 3), drawer (...), window (...), buttons (..., 2)) views of configuration vectors."""
    g = np.asarray(goal, dtype=np.float64)
    if g.shape[-1] != 3 * num_cubes + 4:
        raise ValueError(
            f"a Scene goal vector with {num_cubes} cube(s) has {3 * num_cubes + 4} entries "
            f"(cube xyz..., drawer, window, button_0, button_1); got shape {g.shape}"
        )
    n3 = 3 * num_cubes
    return g[..., :n3].reshape(*g.shape[:-1], num_cubes, 3), g[..., n3], g[..., n3 + 1], g[..., n3 + 2 :]


def success_components(achieved: np.ndarray, desired: np.ndarray, num_cubes: int) -> np.ndarray:
    """(..., n + 4) bool: each cube within 4 cm, drawer and window within 0.04, each button state equal."""
    cube_a, drawer_a, window_a, buttons_a = split_vector(achieved, num_cubes)
    cube_d, drawer_d, window_d, buttons_d = split_vector(desired, num_cubes)
    diff = cube_a - cube_d
    cubes = np.einsum("...i,...i->...", diff, diff) <= SUCCESS_DISTANCE**2
    drawer = np.abs(drawer_a - drawer_d) <= SUCCESS_DISTANCE
    window = np.abs(window_a - window_d) <= SUCCESS_DISTANCE
    buttons = np.abs(buttons_a - buttons_d) < 0.5
    return np.concatenate([cubes, drawer[..., None], window[..., None], buttons], axis=-1)


# ----- subtasks -----
def subtask_holds(name: str, current: np.ndarray, goal: np.ndarray, num_cubes: int) -> bool:
    """Whether subtask ``name`` is satisfied by the current configuration vector."""
    cubes, drawer, window, buttons = split_vector(current, num_cubes)
    if name == "move_cube":
        return bool(success_components(current, goal, num_cubes)[:num_cubes].all())
    checks = {
        "open_drawer": lambda: drawer <= DRAWER_RANGE[0] + SUCCESS_DISTANCE,
        "close_drawer": lambda: drawer >= DRAWER_RANGE[1] - SUCCESS_DISTANCE,
        "open_window": lambda: window >= WINDOW_RANGE[1] - SUCCESS_DISTANCE,
        "close_window": lambda: window <= WINDOW_RANGE[0] + SUCCESS_DISTANCE,
        "unlock_drawer": lambda: buttons[0] == 1,
        "lock_drawer": lambda: buttons[0] == 0,
        "unlock_window": lambda: buttons[1] == 1,
        "lock_window": lambda: buttons[1] == 0,
    }
    return bool(checks[name]())


class SubtaskTracker:
    """Per-episode progress through a task's subtask chains.

    A subtask counts as done once it holds while every earlier subtask of its chain is done (so
    ``lock_drawer`` at the start of task 2, where the drawer is already locked, does not count).
    """

    def __init__(self, chains: tuple[tuple[str, ...], ...], goal: np.ndarray, num_cubes: int):
        self.chains = chains
        self.goal = goal
        self.num_cubes = num_cubes
        self.reached = [0] * len(chains)  # number of leading subtasks done, per chain

    def update(self, current: np.ndarray) -> None:
        for c, chain in enumerate(self.chains):
            while self.reached[c] < len(chain) and subtask_holds(
                chain[self.reached[c]], current, self.goal, self.num_cubes
            ):
                self.reached[c] += 1

    @property
    def done(self) -> dict[str, bool]:
        return {
            name: k < self.reached[c] for c, chain in enumerate(self.chains) for k, name in enumerate(chain)
        }

    @property
    def progress(self) -> float:
        total = sum(len(chain) for chain in self.chains)
        return sum(self.reached) / total
