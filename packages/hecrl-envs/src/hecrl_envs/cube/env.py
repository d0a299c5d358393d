"""PPP-Cube and Stack-Cube: a UR5e moves 1-6 coloured cubes to goal positions (or into towers).

Observation (a Dict, GoalEnv style):

- ``observation``: the current state in the chosen modality.
  ``obs_type="state"``: float32 (1 + n, 6 + K): the agent row [x', y', z', cos yaw, sin yaw, 3 * opening]
  then one row per cube [x', y', z', cos yaw, sin yaw, 0], each followed by an identity one-hot of length
  K (``identity="color"``: K = 7, slot 0 the agent, slot 1 + palette index for a cube; the paper's
  version. ``identity="random_slot"``: K = 9, the agent in slot 0 and the cubes in random distinct slots
  1-8 drawn per episode; the reference code's version). x' = (x - 0.425) * 10, y' = 10 y, z' = 10 z.
  ``obs_type="pixels"``: uint8 (2, H, W, 3): the front view and the side view (the low stack camera for
  Stack-Cube).
- ``goal``: the goal in the same modality (what an agent conditions on; G = S). Drop it with
  ``goal_observation=False``.
- ``achieved_goal`` / ``desired_goal``: float64 (3n,) cube positions now / at the goal, in metres.
  ``compute_reward`` on them is the success test: every cube within 0.04 m (3-D) of its goal.

Episodes never terminate at the goal unless ``terminate_at_goal=True``: success is judged at the end.

``render_subgoal(subgoal)`` draws a state-shaped entity array (e.g. an agent's subgoal) into the camera
images as translucent ghosts: a box of each cube's colour at its subgoal pose and a sphere at the subgoal's
gripper position. Rows are matched to the entities by their identity features, so their order is free.
"""

from __future__ import annotations

import functools
import itertools

import mujoco
import numpy as np
from gymnasium import spaces

from hecrl_envs.cube import layout
from hecrl_envs.ur5e.assets import CameraSpec
from hecrl_envs.ur5e.base_env import (
    HOME_QPOS,
    POS_OFFSET,
    POS_SCALE,
    UR5eEnv,
    quat_of_yaw,
    rot_z,
    yaw_of_quat,
)
from hecrl_envs.ur5e.rendering import SceneGeom

FRONT_CAMERA = CameraSpec("front_pixels", (1.053, -0.014, 0.639), (0, 1, 0, -0.628, 0.001, 0.778))
SIDE_CAMERA = CameraSpec("side_pixels", (0.414, -0.753, 0.639), (1, 0, 0, -0.001, 0.628, 0.778))
SIDE_STACK_CAMERA = CameraSpec("side_pixels_stack", (0.400, -0.987, 0.509), (1, 0, 0, 0, 0.342, 0.940))

OBS_TYPES = ("state", "pixels")
IDENTITIES = {"color": 1 + len(layout.PALETTE), "random_slot": 9}
REWARD_TYPES = ("sparse", "step")
FIRST_CUBE_QPOS = 14  # robot qpos come first: 6 arm + 8 gripper joints
AGENT_FEATURES = 6
CUBE_FEATURES = 5
# Subgoal ghosts (render_subgoal): cube boxes slightly larger than the cubes, so that a ghost on top of its
# cube tints it instead of flickering against its faces; the gripper as a small sphere.
GHOST_CUBE_SCALE = 1.05
GHOST_CUBE_ALPHA = 0.45
GHOST_AGENT_RADIUS = 0.015
GHOST_AGENT_RGBA = (1.0, 1.0, 1.0, 0.55)


@functools.cache
def _permutations(size: int) -> np.ndarray:
    return np.array(list(itertools.permutations(range(size))), dtype=np.intp)


def match_rows(cost: np.ndarray) -> np.ndarray:
    """``assigned[i]``: the column given to row i of a square cost matrix, minimising the total cost.

    The Hungarian method (scipy) where scipy is installed, else an exhaustive search (7 rows at most here).
    """
    try:
        from scipy.optimize import linear_sum_assignment
    except ImportError:  # scipy is not a dependency of hecrl-envs
        perms = _permutations(len(cost))
        return perms[np.argmin(cost[np.arange(len(cost)), perms].sum(axis=1))]
    rows, cols = linear_sum_assignment(cost)
    assigned = np.empty(len(cost), dtype=np.intp)
    assigned[rows] = cols
    return assigned


class CubeEnv(UR5eEnv):
    """Multi-cube manipulation with a UR5e; see the module docstring for the spaces."""

    def __init__(
        self,
        num_cubes: int = 3,
        goal_layout: str = "pick_place",
        obs_type: str = "state",
        identity: str = "color",
        random_colors: bool = True,
        reward_type: str = "sparse",
        terminate_at_goal: bool = False,
        goal_observation: bool = True,
        show_goal_markers: bool = False,
        image_size: int = 128,
        render_quality: str = "fast",
        render_mode: str | None = None,
        render_size: int | None = None,
    ):
        if not isinstance(num_cubes, (int, np.integer)) or not 1 <= num_cubes <= layout.MAX_CUBES:
            raise ValueError(f"num_cubes={num_cubes!r} must be an integer in 1..{layout.MAX_CUBES}")
        if goal_layout not in layout.GOAL_LAYOUTS:
            raise ValueError(f"goal_layout={goal_layout!r} is not one of {layout.GOAL_LAYOUTS}")
        if goal_layout == "stack_pairs" and num_cubes % 2:
            raise ValueError(f"goal_layout='stack_pairs' needs an even num_cubes, got {num_cubes}")
        if goal_layout == "stack" and num_cubes < 2:
            raise ValueError("goal_layout='stack' needs num_cubes >= 2")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type={obs_type!r} is not one of {OBS_TYPES}")
        if identity not in IDENTITIES:
            raise ValueError(f"identity={identity!r} is not one of {tuple(IDENTITIES)}")
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"reward_type={reward_type!r} is not one of {REWARD_TYPES}")
        self.num_cubes = int(num_cubes)
        self.goal_layout = goal_layout
        self.obs_type = obs_type
        self.identity = identity
        self.random_colors = random_colors
        self.reward_type = reward_type
        self.terminate_at_goal = terminate_at_goal
        self.goal_observation = goal_observation
        self.show_goal_markers = show_goal_markers
        side = SIDE_STACK_CAMERA if goal_layout != "pick_place" else SIDE_CAMERA
        super().__init__((FRONT_CAMERA, side), image_size, render_quality, render_mode, render_size)

        n = self.num_cubes
        m = self.model
        self._cube_geoms = np.array([m.geom(f"object_{i}").id for i in range(n)])
        self._marker_geoms = np.array([m.geom(f"target_object_{i}").id for i in range(n)])
        self._marker_mocaps = np.array([m.body_mocapid[m.body(f"object_target_{i}").id] for i in range(n)])
        self._cube_qpos = FIRST_CUBE_QPOS + 7 * np.arange(n)
        self._cube_pos_index = (self._cube_qpos[:, None] + np.arange(3)).ravel()
        self._cube_quat_index = (self._cube_qpos[:, None] + np.arange(3, 7)).ravel()

        self.num_identities = IDENTITIES[identity]
        self.feature_dim = AGENT_FEATURES + self.num_identities
        self.colors = np.arange(n)  # palette index per cube, redrawn at reset
        self.goal_positions = np.zeros((n, 3))
        self._state_template = np.zeros((1 + n, self.feature_dim), dtype=np.float32)
        self._goal_obs: np.ndarray | None = None
        self._prev_cube_pos = np.zeros((n, 3))

        if obs_type == "state":
            obs_space = spaces.Box(-np.inf, np.inf, shape=(1 + n, self.feature_dim), dtype=np.float32)
        else:
            obs_space = spaces.Box(0, 255, shape=(2, image_size, image_size, 3), dtype=np.uint8)
        position_space = spaces.Box(-np.inf, np.inf, shape=(3 * n,), dtype=np.float64)
        entries = {"observation": obs_space, "achieved_goal": position_space, "desired_goal": position_space}
        if goal_observation:
            entries["goal"] = obs_space
        self.observation_space = spaces.Dict(entries)

    # ----- model -----
    def _model_key(self):
        return ("cube", self.num_cubes, self.show_goal_markers)

    def _add_objects(self, spec: mujoco.MjSpec) -> None:
        h = layout.CUBE_HALF_SIZE
        for i in range(self.num_cubes):
            body = spec.worldbody.add_body(
                name=f"object_{i}", pos=[0.3, -0.05 * (self.num_cubes - 1) + 0.1 * i, h]
            )
            body.add_freejoint(name=f"object_joint_{i}")
            body.add_geom(
                name=f"object_{i}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[h, h, h],
                density=layout.CUBE_DENSITY,
                solref=[0.004, 1.0],
                contype=3,
                conaffinity=1,
                group=1,
                rgba=layout.PALETTE[i][1],
            )
            # Goal marker: a mocap ghost cube that never collides; drawn only with show_goal_markers.
            target = spec.worldbody.add_body(name=f"object_target_{i}", pos=[0.45, 0.0, h], mocap=True)
            target.add_geom(
                name=f"target_object_{i}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[h, h, h],
                contype=0,
                conaffinity=0,
                group=1 if self.show_goal_markers else 5,
                rgba=[0.5, 0.5, 0.5, 0.2],
            )

    # ----- state access -----
    @property
    def cube_positions(self) -> np.ndarray:
        """(n, 3) cube centres in metres."""
        return self.data.qpos[self._cube_pos_index].reshape(-1, 3).copy()

    @property
    def cube_yaws(self) -> np.ndarray:
        return yaw_of_quat(self.data.qpos[self._cube_quat_index].reshape(-1, 4))

    def _set_cube_poses(self, positions: np.ndarray, yaws: np.ndarray) -> None:
        for i in range(self.num_cubes):
            adr = self._cube_qpos[i]
            self.data.qpos[adr : adr + 3] = positions[i]
            self.data.qpos[adr + 3 : adr + 7] = quat_of_yaw(yaws[i])
        dof = self.model.jnt_dofadr[self.model.joint("object_joint_0").id]
        self.data.qvel[dof : dof + 6 * self.num_cubes] = 0.0

    # ----- observations -----
    def _state(self) -> np.ndarray:
        state = self._state_template.copy()  # zeros, with the identity one-hots of this episode
        self._write_agent_features(state[0])
        yaws = self.cube_yaws
        state[1:, :3] = (self.data.qpos[self._cube_pos_index].reshape(-1, 3) - POS_OFFSET) * POS_SCALE
        state[1:, 3] = np.cos(yaws)
        state[1:, 4] = np.sin(yaws)
        return state

    def _observe_modality(self) -> np.ndarray:
        return self._state() if self.obs_type == "state" else self.render_views()

    def _obs(self) -> dict:
        obs = {
            "observation": self._observe_modality(),
            "achieved_goal": self.cube_positions.ravel(),
            "desired_goal": self.goal_positions.ravel().copy(),
        }
        if self.goal_observation:
            obs["goal"] = self._goal_obs.copy()
        return obs

    # ----- subgoal rendering -----
    def render_subgoal(
        self, subgoal: np.ndarray, views: list[int] | None = None, size: int | None = None
    ) -> np.ndarray:
        """``render_views(views, size)`` with ``subgoal`` drawn in as translucent ghosts: (V, H, W, 3) uint8.

        ``subgoal``: an entity array shaped like the state observation, (1 + n, 6 + K), in the same
        normalised units. Each cube is drawn as a translucent box of its colour at the position and yaw of
        the subgoal row whose identity one-hot (columns 6:) is closest to the cube's own (one row per
        entity, total squared distance minimised), so the row order does not matter; the agent's row
        (identity slot 0) is drawn as a small translucent sphere at its gripper position. Only the picture
        changes: the ghosts are added to the rendered scene, never to the model or the physics state.
        """
        return self.renderer(size).render(self.data, views, extra_geoms=self._subgoal_geoms(subgoal))

    def _subgoal_geoms(self, subgoal: np.ndarray) -> list[SceneGeom]:
        n, f = self.num_cubes, self.feature_dim
        array = np.asarray(subgoal)
        if array.shape != (1 + n, f):
            raise ValueError(
                f"subgoal has shape {array.shape}; expected ({1 + n}, {f}): 1 agent + {n} cube rows of "
                f"{AGENT_FEATURES} features + {self.num_identities} identity features, like the state "
                "observation"
            )
        try:
            array = array.astype(np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"subgoal of dtype {array.dtype} is not numeric") from error
        if not np.all(np.isfinite(array)):
            raise ValueError(
                f"subgoal contains NaN or inf at (row, column) {np.argwhere(~np.isfinite(array)).tolist()}"
            )
        # Entity e (0 the agent, 1 + i cube i) gets subgoal row rows[e].
        identities = self._state_template[:, AGENT_FEATURES:].astype(np.float64)
        cost = ((identities[:, None, :] - array[None, :, AGENT_FEATURES:]) ** 2).sum(axis=-1)
        rows = array[match_rows(cost)]
        positions = rows[:, :3] / POS_SCALE + POS_OFFSET
        geoms = []
        size = np.full(3, GHOST_CUBE_SCALE * layout.CUBE_HALF_SIZE)
        for i in range(n):
            yaw = np.arctan2(rows[1 + i, 4], rows[1 + i, 3])
            rgba = self.model.geom_rgba[self._cube_geoms[i]].copy()
            rgba[3] = GHOST_CUBE_ALPHA
            geoms.append(
                SceneGeom(mujoco.mjtGeom.mjGEOM_BOX, size, positions[1 + i], rot_z(yaw).ravel(), rgba)
            )
        geoms.append(
            SceneGeom(
                mujoco.mjtGeom.mjGEOM_SPHERE,
                np.full(3, GHOST_AGENT_RADIUS),
                positions[0],
                np.eye(3).ravel(),
                np.array(GHOST_AGENT_RGBA),
            )
        )
        return geoms

    # ----- success and reward -----
    def cube_success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """(..., n) bool: each cube within 0.04 m of its goal."""
        achieved, desired = np.asarray(achieved_goal), np.asarray(desired_goal)
        diff = achieved.reshape(*achieved.shape[:-1], -1, 3) - desired.reshape(*desired.shape[:-1], -1, 3)
        return np.einsum("...i,...i->...", diff, diff) <= layout.SUCCESS_THRESHOLD**2

    def success_components(self, achieved_goal, desired_goal) -> np.ndarray:
        """The components of the success test (and of compute_reward): one per cube."""
        return self.cube_success(achieved_goal, desired_goal)

    def _info(self, placed: np.ndarray, moved: bool) -> dict:
        return {
            "is_success": bool(placed.all()),
            "success_fraction": int(placed.sum()) / len(placed),
            "cubes_placed": placed,
            "was_agent_object_interaction": moved,
        }

    # ----- episode -----
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options:
            unknown = set(options) - {"goal_positions"}
            if unknown:
                raise ValueError(
                    f"unknown reset options {sorted(unknown)}; the only option is 'goal_positions'"
                )
        rng = self.np_random
        n = self.num_cubes
        m, d = self.model, self.data

        # Colours and identity slots come from their own generator, so that the physical episode (arm,
        # goal, start) a seed gives is the same whatever the identity and colour options.
        appearance = np.random.default_rng(rng.integers(2**63))
        palette = appearance.permutation(len(layout.PALETTE))[:n] if self.random_colors else np.arange(n)
        self.colors = palette
        for i in range(n):
            rgba = layout.PALETTE[palette[i]][1]
            m.geom_rgba[self._cube_geoms[i]] = rgba
            m.geom_rgba[self._marker_geoms[i], :3] = rgba[:3]
        onehot = self._state_template[:, AGENT_FEATURES:]
        onehot[:] = 0.0
        onehot[0, 0] = 1.0
        if self.identity == "color":
            onehot[1 + np.arange(n), 1 + palette] = 1.0
        else:
            slots = 1 + appearance.permutation(self.num_identities - 1)[:n]
            onehot[1 + np.arange(n), slots] = 1.0

        mujoco.mj_resetData(m, d)
        d.qpos[self._arm_qpos] = HOME_QPOS
        mujoco.mj_forward(m, d)
        qpos0, qvel0 = d.qpos.copy(), d.qvel.copy()

        # Goal first: a random arm, the goal cube poses, two random actions to let the scene settle.
        if options and "goal_positions" in options:
            goal = np.array(
                options["goal_positions"], dtype=np.float64
            )  # a copy: later edits must not leak in
            if goal.shape != (n, 3):
                raise ValueError(f"goal_positions has shape {goal.shape}; expected ({n}, 3)")
            if not np.all(np.isfinite(goal)):
                raise ValueError(f"goal_positions {goal.tolist()} contains NaN or inf")
        else:
            goal = layout.sample_goal_positions(rng, n, self.goal_layout)
        self.goal_positions = goal
        self._random_arm_pose()
        goal_yaws = rng.uniform(0, 2 * np.pi, n)
        self._set_cube_poses(goal, goal_yaws)
        d.mocap_pos[self._marker_mocaps] = goal
        d.mocap_quat[self._marker_mocaps] = [quat_of_yaw(yaw) for yaw in goal_yaws]
        mujoco.mj_forward(m, d)
        goal_frame = self._record_goal()

        # Then the initial state, independent of the goal.
        self._restart(qpos0, qvel0)
        self._set_cube_poses(
            np.column_stack([layout.sample_free_xy(rng, n), np.full(n, layout.TABLE_Z)]),
            rng.uniform(0, 2 * np.pi, n),
        )
        d.mocap_pos[self._marker_mocaps] = goal
        d.mocap_quat[self._marker_mocaps] = [quat_of_yaw(yaw) for yaw in goal_yaws]
        mujoco.mj_forward(m, d)
        self._prev_cube_pos = self.cube_positions
        obs = self._obs()
        info = self._info(self.cube_success(obs["achieved_goal"], obs["desired_goal"]), moved=False)
        info["colors"] = [layout.PALETTE[k][0] for k in palette]
        if goal_frame is not None:
            info["goal_frame"] = goal_frame  # what render() showed at the goal, for videos
        return obs, info

    def step(self, action):
        if self._goal_obs is None:
            raise RuntimeError("call reset() before step()")
        self._simulate(self.check_action(action))
        obs = self._obs()
        cube_pos = obs["achieved_goal"].reshape(-1, 3)
        moved = bool(np.any(np.linalg.norm(cube_pos - self._prev_cube_pos, axis=1) >= 1e-4))
        self._prev_cube_pos = cube_pos.copy()
        placed = self.cube_success(obs["achieved_goal"], obs["desired_goal"])
        terminated = bool(self.terminate_at_goal and placed.all())
        return obs, float(self._reward(placed)), terminated, False, self._info(placed, moved)

    # ----- scripted data collection -----
    def scripted_policy(self, rng: np.random.Generator | int | None = None, **settings):
        """The reference's noisy data-collection policy for this env (see ``hecrl_envs.cube.collector``).

        PPP-Cube envs get the pick-place / push collector, Stack-Cube envs the tower-building one.
        """
        from hecrl_envs.cube.collector import make_collector

        return make_collector(self, rng, **settings)
