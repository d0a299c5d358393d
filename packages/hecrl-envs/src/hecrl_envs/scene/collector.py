"""The Scene data-collection policy (the reference's "noisy" Scene datasets, built on OGBench's oracles).

Each subtask is drawn with the reference's weights: move the cube (1, if a cube is outside the drawer),
press a button (1), operate the drawer (0.25 if locked, else 1) or the window (0.25 if locked, else 1).

- cube: a random top cube outside the drawer goes into the drawer with probability 0.3 when the drawer is
  open (q < -0.12) and empty, else to a uniform spot in the object bounds with a random yaw;
- button: a random button, to be toggled;
- drawer / window: closed (q >= -0.08 / q <= 0.1) -> opened, else closed.

The oracle of the subtask (``oracles``; the cube uses the PPP pick-and-place oracle) acts until it
reports done, then a new subtask is drawn. Noise as in every HECRL collector: per episode
xi ~ U(0, 0.1); per step a uniform random action with probability 0.1, else the oracle action plus
Gaussian noise of std (xi, xi, xi, 3 xi, 5 xi), clipped to [-1, 1].

Two reference bugs are fixed (docs/envs.md): the cube is put in the drawer with one cube too (the
reference required two cubes outside the drawer, so its one-cube data never do it), and the health check
really rejects episodes (``episode_ok``; the reference read the wrong qpos columns).

``stats`` counts, per subtask type, how often it was started and completed (its goal held when the
oracle finished).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from hecrl_envs.cube.collector import NoiseSettings, NoisyOracleCollector, top_cubes
from hecrl_envs.cube.oracles import ArmState, PickPlaceOracle
from hecrl_envs.scene import tasks
from hecrl_envs.scene.oracles import DRAWER, WINDOW, ButtonOracle, HandleOracle

SUBTASK_TYPES = (
    "move_cube",
    "put_cube_in_drawer",
    "press_button",
    "open_drawer",
    "close_drawer",
    "open_window",
    "close_window",
)
DRAWER_OPEN_FOR_CUBE = -0.12  # the drawer counts as open enough to take the cube


@dataclass
class SceneCollectorSettings(NoiseSettings):
    """Noise and task-mix settings of the Scene collector (defaults: the reference's)."""

    p_put_in_drawer: float = 0.3
    """Probability that a cube subtask targets the open, empty drawer."""
    locked_weight: float = 0.25
    """Weight of a drawer or window subtask while it is locked (unlocked: 1)."""
    require_two_cubes_for_drawer: bool = False
    """The reference's bug: put a cube in the drawer only when two cubes are outside it."""


@dataclass
class Subtask:
    kind: str  # "cube", "button", "drawer" or "window"
    label: str  # one of SUBTASK_TYPES
    index: int = 0  # cube or button index
    pos: np.ndarray | None = None  # cube target
    yaw: float = 0.0
    value: float = 0.0  # button state or slide position to reach


class SceneCollector(NoisyOracleCollector):
    """Noisy subtask policy for ``SceneEnv`` (protocol as in ``hecrl_envs.cube.collector``)."""

    episode_length = 1000  # the reference's Scene datasets: 1000 episodes x 1000 steps

    def __init__(self, env, rng: np.random.Generator, settings: SceneCollectorSettings):
        super().__init__(env, rng, settings)
        bounds = env.arm_sampling_bounds
        self.oracles = {
            "cube": PickPlaceOracle(rng, bounds),
            "button": ButtonOracle(rng, bounds),
            "drawer": HandleOracle(rng, bounds, DRAWER),
            "window": HandleOracle(rng, bounds, WINDOW),
        }
        self.subtask: Subtask | None = None
        self.stats = {"started": Counter(), "completed": Counter()}

    def episode_ok(self, arrays: dict[str, np.ndarray]) -> bool:
        """The reference's intended health check: reject an episode whose cube ever left the scene
        (y >= 0.29, or y <= -0.3 outside the drawer's height band 0.06-0.08). A cube inside the drawer
        box is never counted as lost (a nudged cube in an open drawer can briefly rise above the band)."""
        n = self.env.num_cubes
        goals = arrays["observations/achieved_goal"]
        cubes = goals[:, : 3 * n].reshape(len(goals), n, 3)
        y, z = cubes[..., 1], cubes[..., 2]
        lost = (y >= 0.29) | ((y <= -0.3) & ((z < 0.06) | (z > 0.08)))
        lost &= ~self.env.in_drawer_box(cubes, goals[:, 3 * n, None])
        return not bool(lost.any())

    # ----- hooks -----
    def _begin_subtask(self, first: bool) -> None:
        self._start(self._choose_subtask())

    def _end_subtask(self) -> None:
        if self._achieved():
            self.stats["completed"][self.subtask.label] += 1

    # ----- subtasks -----
    def _choose_subtask(self) -> Subtask:
        env, s, rng = self.env, self.settings, self.rng
        positions = env.cube_positions
        outside = [i for i in range(env.num_cubes) if not env.cube_in_drawer(positions[i])]
        buttons = env.button_states
        weights = np.array(
            [
                1.0 if outside else 0.0,
                1.0,
                1.0 if buttons[0] else s.locked_weight,
                1.0 if buttons[1] else s.locked_weight,
            ]
        )
        kind = ("cube", "button", "drawer", "window")[rng.choice(4, p=weights / weights.sum())]
        if kind == "cube":
            cube = int(rng.choice(top_cubes(positions, outside)))
            drawer_empty = len(outside) == env.num_cubes
            allowed = len(outside) == 2 if s.require_two_cubes_for_drawer else drawer_empty
            if env.drawer_position < DRAWER_OPEN_FOR_CUBE and allowed and rng.uniform() < s.p_put_in_drawer:
                pos = tasks.DRAWER_CENTRE.copy()
                pos[:2] += rng.uniform(-0.005, 0.005, size=2)
                label = "put_cube_in_drawer"
            else:
                xy = rng.uniform(tasks.OBJECT_BOUNDS[0], tasks.OBJECT_BOUNDS[1])
                pos = np.array([xy[0], xy[1], tasks.CUBE_Z])
                label = "move_cube"
            return Subtask("cube", label, cube, pos, float(rng.uniform(0, 2 * np.pi)))
        if kind == "button":
            i = int(rng.integers(2))
            return Subtask("button", "press_button", i, value=float(1 - buttons[i]))
        if kind == "drawer":
            opening = env.drawer_position >= -0.08
            return Subtask(
                "drawer", "open_drawer" if opening else "close_drawer", value=-0.16 if opening else 0.0
            )
        opening = env.window_position <= 0.1
        return Subtask("window", "open_window" if opening else "close_window", value=0.2 if opening else 0.0)

    def _start(self, subtask: Subtask) -> None:
        self.subtask = subtask
        self.oracle = self.oracles[subtask.kind]
        self.oracle.reset()
        self.stats["started"][subtask.label] += 1

    def _achieved(self) -> bool:
        env, t = self.env, self.subtask
        if t.kind == "cube":
            return bool(np.linalg.norm(env.cube_positions[t.index] - t.pos) <= tasks.SUCCESS_DISTANCE)
        if t.kind == "button":
            return bool(env.button_states[t.index] == t.value)
        now = env.drawer_position if t.kind == "drawer" else env.window_position
        return abs(now - t.value) <= tasks.SUCCESS_DISTANCE

    def _oracle_action(self) -> np.ndarray:
        env, t = self.env, self.subtask
        eff, eff_yaw = env.effector_pos, env.effector_yaw
        if t.kind == "cube":
            state = ArmState(
                eff, eff_yaw, env.gripper_contact, env.cube_positions[t.index], float(env.cube_yaws[t.index])
            )
            return self.oracle.act(state, t.pos, t.yaw)
        if t.kind == "button":
            achieved = env.button_states[t.index] == t.value
            return self.oracle.act(eff, eff_yaw, env.button_top(t.index), bool(achieved))
        handle, handle_yaw = env.handle(t.kind)
        return self.oracle.act(eff, eff_yaw, handle, handle_yaw, env.handle_at(t.kind, t.value))


def make_collector(env, rng: np.random.Generator | int | None = None, **settings) -> SceneCollector:
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    return SceneCollector(env, rng, SceneCollectorSettings(**settings))
