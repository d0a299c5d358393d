"""Scripted data-collection policies for the cube envs (the reference's "noisy" datasets).

Protocol (the same for every HECRL family, so a collector needs only the Gymnasium API)::

    policy = env.unwrapped.scripted_policy(rng)     # rng: a numpy Generator or a seed
    obs, info = env.reset(seed=...)
    policy.reset()                                   # after every env.reset
    action = policy(obs)                             # float32 (5,) in [-1, 1]

The policy reads the privileged simulator state (cube poses, effector, gripper contact) from the env
it was made by, picks sub-targets itself and never changes the env's goal. All its randomness comes
from its own generator, so (env seed, policy seed) determine the data.

- ``PickPlacePushCollector`` (PPP-Cube): each sub-task moves one random top cube, by pick-and-place
  (p = 0.3) to a free table spot or, with p_stack, onto another cube, or by a push (p = 0.7).
- ``StackCollector`` (Stack-Cube): builds a tower of all cubes with probability p_stack, re-targeting
  any lower cube that got displaced, else moves one cube by pick-and-place.

Both add the reference's noise: per episode xi ~ U(0, 0.1); per step a uniform random action with
probability p_random_action, otherwise the oracle action plus Gaussian noise with standard deviation
(xi, xi, xi, 3 xi, 5 xi), clipped to [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hecrl_envs.cube import layout
from hecrl_envs.cube.oracles import ArmState, PickPlaceOracle, PushOracle

STACK_DISPLACED = 0.02  # a tower level counts as in place within this 3-D distance
STACK_MAX_STEPS = 500  # a tower attempt is abandoned after this many env steps


@dataclass
class SubTarget:
    cube: int
    pos: np.ndarray
    yaw: float
    task: str  # "pick_place" or "push"


@dataclass
class NoiseSettings:
    """The collection noise every MuJoCo collector shares (defaults: the reference's)."""

    p_random_action: float = 0.1
    """Probability of a uniformly random action instead of the oracle's."""
    action_noise: float = 0.1
    """Upper bound of the per-episode noise level xi ~ U(0, action_noise)."""
    noise_scale: tuple[float, ...] = (1.0, 1.0, 1.0, 3.0, 5.0)
    """Per-dimension multiplier of xi (the reference uses 5 on the gripper; OGBench 10)."""


@dataclass
class CollectorSettings(NoiseSettings):
    """Noise and task-mix settings of the cube collectors (defaults: the reference's)."""

    p_pick_place: float = 0.3
    """PPP only: probability that a sub-task is pick-and-place rather than push."""
    p_stack: float | None = None
    """Probability of stacking; None = the reference's per-collector default."""
    first_p_stack: float = 0.5
    """Stack probability of the first sub-task of an episode (the reference always uses 0.5)."""


def top_cubes(positions: np.ndarray, candidates=None) -> list[int]:
    """Cubes (among ``candidates``, default all) with no other cube on top: higher and within 2 cm in xy."""
    candidates = range(len(positions)) if candidates is None else candidates
    return [
        i
        for i in candidates
        if not any(
            q[2] > positions[i][2] and np.linalg.norm(q[:2] - positions[i][:2]) < 0.02
            for j, q in enumerate(positions)
            if j != i
        )
    ]


class NoisyOracleCollector:
    """A sequence of oracle subtasks with the reference's noise (the protocol in the module docstring).

    Subclasses choose subtasks (``_begin_subtask``, which sets ``self.oracle``) and compute the oracle's
    action (``_oracle_action``); on a random-action step the oracle is not consulted.
    """

    def __init__(self, env, rng: np.random.Generator, settings: NoiseSettings):
        self.env = env
        self.rng = rng
        self.settings = settings
        self.oracle = None
        self.noise_std = np.zeros(5)

    def reset(self) -> None:
        """Start a new episode: new noise level and a fresh first subtask (no state carries over)."""
        self.noise_std = self.rng.uniform(0, self.settings.action_noise) * np.asarray(
            self.settings.noise_scale
        )
        self._reset_episode_state()
        self._begin_subtask(first=True)

    def __call__(self, observation=None) -> np.ndarray:
        if self.oracle is None:
            raise RuntimeError("call policy.reset() after env.reset() before asking for actions")
        self._before_action()
        if self.oracle.done:
            self._end_subtask()
            self._begin_subtask(first=False)
        if self.rng.uniform() < self.settings.p_random_action:  # the oracle does not see this step
            action = self.rng.uniform(-1.0, 1.0, 5)
        else:
            action = self._oracle_action() + self.rng.normal(0.0, 1.0, 5) * self.noise_std
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _reset_episode_state(self) -> None:
        pass

    def _before_action(self) -> None:
        pass

    def _end_subtask(self) -> None:
        pass

    def _begin_subtask(self, first: bool) -> None:
        raise NotImplementedError

    def _oracle_action(self) -> np.ndarray:
        raise NotImplementedError


class CubeCollector(NoisyOracleCollector):
    """Shared machinery of the cube collectors: sub-targets, the pick-place and push oracles."""

    def __init__(self, env, rng: np.random.Generator, settings: CollectorSettings):
        super().__init__(env, rng, settings)
        self.pick_place = PickPlaceOracle(rng, env.arm_sampling_bounds)
        self.push = PushOracle(rng)
        self.target: SubTarget | None = None

    def _begin_subtask(self, first: bool) -> None:
        self._start(self._choose_target(first))

    def _oracle_action(self) -> np.ndarray:
        return self.oracle.act(self._arm_state(self.target.cube), self.target.pos, self.target.yaw)

    # ----- hooks -----
    def _choose_target(self, first: bool) -> SubTarget:
        raise NotImplementedError

    # ----- helpers -----
    def _start(self, target: SubTarget) -> None:
        self.target = target
        self.oracle = self.pick_place if target.task == "pick_place" else self.push
        self.oracle.reset()

    def _arm_state(self, cube: int) -> ArmState:
        env = self.env
        return ArmState(
            effector_pos=env.effector_pos,
            effector_yaw=env.effector_yaw,
            gripper_contact=env.gripper_contact,
            cube_pos=env.cube_positions[cube],
            cube_yaw=float(env.cube_yaws[cube]),
        )

    def _free_table_spot(self, positions: np.ndarray) -> np.ndarray:
        xy = layout.sample_free_xy(self.rng, 1, occupied=positions)[0]
        return np.array([xy[0], xy[1], layout.TABLE_Z])


class PickPlacePushCollector(CubeCollector):
    """PPP data: one random top cube per sub-task, pick-and-place (0.3) or push (0.7)."""

    episode_length = 400  # the reference's PPP datasets: 7500 episodes x 400 steps

    def _p_stack(self, first: bool) -> float:
        if first:
            return self.settings.first_p_stack
        if self.settings.p_stack is not None:
            return self.settings.p_stack
        return 0.5 if self.env.num_cubes > 1 else 0.0

    def _choose_target(self, first: bool) -> SubTarget:
        positions = self.env.cube_positions
        tops = top_cubes(positions)
        cube = int(self.rng.choice(tops))
        task = "pick_place" if self.rng.uniform() < self.settings.p_pick_place else "push"
        if len(tops) >= 2 and self.rng.uniform() < self._p_stack(first):
            base = int(self.rng.choice([t for t in tops if t != cube]))
            pos = positions[base] + np.array([0.0, 0.0, 2 * layout.CUBE_HALF_SIZE])
        else:
            pos = self._free_table_spot(positions)
        return SubTarget(cube, pos, float(self.rng.uniform(0, 2 * np.pi)), task)


@dataclass
class _Tower:
    order: list[int]
    levels: np.ndarray  # (k, 3) target position of each level
    yaws: np.ndarray
    level: int = 0
    steps: int = 0


class StackCollector(CubeCollector):
    """Stack data: towers of all cubes (with p_stack), else single pick-and-place moves."""

    episode_length = 1000  # the reference's Stack datasets: 3000 episodes x 1000 steps

    def _episode_p_stack(self) -> float:
        """The reference's stacking probability, drawn once per episode: 2 cubes U(0, 0.25), 3 cubes 0.9,
        4 cubes U(0.1, 0.5), otherwise 0.5 (1 cube: 0)."""
        if self.settings.p_stack is not None:
            return self.settings.p_stack
        n = self.env.num_cubes
        if n == 2:
            return float(self.rng.uniform(0.0, 0.25))
        if n == 4:
            return float(self.rng.uniform(0.1, 0.5))
        return {1: 0.0, 3: 0.9}.get(n, 0.5)

    def _p_stack(self, first: bool) -> float:
        return self.settings.first_p_stack if first else self.p_stack

    def _reset_episode_state(self) -> None:
        # The reference forgot this: an unfinished tower carried over into the next episode.
        self.tower: _Tower | None = None
        self.p_stack = self._episode_p_stack()

    def _misplaced_level(self) -> int | None:
        """Lowest tower level whose cube is not within 2 cm of its place, or None."""
        positions = self.env.cube_positions
        for k, cube in enumerate(self.tower.order):
            if np.linalg.norm(positions[cube] - self.tower.levels[k]) > STACK_DISPLACED:
                return k
        return None

    def _before_action(self) -> None:
        """Tower bookkeeping once per env step: fall back to a displaced lower level, or end the tower."""
        if self.tower is None:
            return
        misplaced = self._misplaced_level()
        if misplaced is not None and misplaced < self.tower.level:
            self.tower.level = misplaced
            self.target = self._tower_target()
        self.tower.steps += 1
        if misplaced is None or self.tower.steps > STACK_MAX_STEPS:
            self.tower = None  # the current oracle finishes its move; the next sub-task is fresh

    def _tower_target(self) -> SubTarget:
        k = self.tower.level
        return SubTarget(self.tower.order[k], self.tower.levels[k], float(self.tower.yaws[k]), "pick_place")

    def _choose_target(self, first: bool) -> SubTarget:
        if self.tower is not None:
            self.tower.level = self._misplaced_level() or 0
            return self._tower_target()
        positions = self.env.cube_positions
        tops = top_cubes(positions)
        if len(tops) >= 2 and self.rng.uniform() < self._p_stack(first):
            n = self.env.num_cubes
            base = self._free_table_spot(positions)
            levels = np.array(
                [[base[0], base[1], layout.TABLE_Z + 2 * layout.CUBE_HALF_SIZE * k] for k in range(n)]
            )
            self.tower = _Tower(list(self.rng.permutation(n)), levels, self.rng.uniform(0, 2 * np.pi, n))
            return self._tower_target()
        cube = int(self.rng.choice(tops))
        return SubTarget(
            cube, self._free_table_spot(positions), float(self.rng.uniform(0, 2 * np.pi)), "pick_place"
        )


def make_collector(env, rng: np.random.Generator | int | None = None, **settings) -> CubeCollector:
    """The collector that matches the env's goal layout, with the reference's settings by default."""
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    if env.goal_layout == "pick_place":
        return PickPlacePushCollector(env, rng, CollectorSettings(**settings))
    settings.setdefault("p_random_action", 0.02)
    return StackCollector(env, rng, CollectorSettings(**settings))
