"""Scene: a UR5e with a drawer, a sliding window, two lock buttons and a cube (OGBench's scene, HECRL tasks).

Button 0 locks and unlocks the drawer, button 1 the window: pressing a button (driving its joint past
-0.02 from above) toggles its state. A locked slide gets a joint damping of 1e6 (unlocked: 2), and the
button and handle turn red (unlocked: white).

Observation (a Dict, GoalEnv style):

- ``observation``: ``obs_type="state"``: float32 (1 + n + 4, 13), one row per entity, 6 features then a
  7-way type one-hot (agent, cube 0, cube 1, drawer, window, drawer button, window button). Positions
  are normalised as in every HECRL MuJoCo env: x' = (x - 0.425) * 10, y' = 10 y, z' = 10 z.

  ===========  =======================================================================
  row          features
  ===========  =======================================================================
  agent        x', y', z' of the pinch point, cos yaw, sin yaw, 3 * gripper opening
  cube i       x', y', z', cos yaw, sin yaw, 0
  drawer       handle x', y', z', opening (0 closed .. 1 open), unlocked (1/0), 0
  window       handle x', y', z', opening (0 closed .. 1 open), unlocked (1/0), 0
  button i     top x', y', z', unlocked (1/0), press depth (0 up .. 1 fully down), 0
  ===========  =======================================================================

  ``obs_type="pixels"``: uint8 (V, H, W, 3), the front camera (``views=("front", "side")`` adds the side
  camera, unused by the paper).
- ``goal``: the goal in the same modality (drop it with ``goal_observation=False``).
- ``achieved_goal`` / ``desired_goal``: float64 (3 n + 4,) ``[cube xyz..., drawer q, window q, button_0,
  button_1]`` (see ``tasks``). ``compute_reward`` on them is the success test: every cube within 4 cm,
  drawer and window within 0.04 of their targets, both button states equal.

``reset(options={"task_id": k})`` (k in 1..5) starts evaluation task k; without a task id, ``mode="task"``
draws one from the env's generator and ``mode="data_collection"`` starts from a random scene with a
random goal scene (what the data-collection policy runs in). Episodes do not terminate at the goal.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from gymnasium import spaces

from hecrl_envs.scene import tasks
from hecrl_envs.scene.tasks import Configuration, SubtaskTracker
from hecrl_envs.ur5e.assets import CameraSpec, descriptions_dir
from hecrl_envs.ur5e.base_env import (
    HOME_QPOS,
    POS_OFFSET,
    POS_SCALE,
    WORKSPACE_BOUNDS,
    UR5eEnv,
    quat_of_yaw,
    yaw_of_matrix,
    yaw_of_quat,
)

FRONT_CAMERA = CameraSpec("front_pixels", (0.905, 0.0, 0.762), (0, 1, 0, -0.771, 0, 0.637))
SIDE_CAMERA = CameraSpec("side_pixels", (0.400, -0.505, 0.762), (1, 0, 0, 0, 0.771, 0.637))
CAMERAS = {"front": FRONT_CAMERA, "side": SIDE_CAMERA}
OBS_TYPES = ("state", "pixels")
MODES = ("task", "data_collection")
REWARD_TYPES = ("sparse", "step")
ENTITY_TYPES = ("agent", "cube_0", "cube_1", "drawer", "window", "drawer_button", "window_button")
FEATURES = 6
CUBE_COLORS = ((0.96, 0.26, 0.33, 1.0), (0.35, 0.55, 0.91, 1.0))  # red, blue
CUBE_HALF_SIZE = 0.02
CUBE_DENSITY = 1240.0  # the XML default (0.079 kg); only the PPP/Stack cubes are made heavier
LOCKED_RGBA = np.array([0.96, 0.26, 0.33, 1.0])
UNLOCKED_RGBA = np.array([0.9, 0.9, 0.9, 1.0])
LOCKED_DAMPING = 1e6
UNLOCKED_DAMPING = 2.0
BUTTON_THRESHOLD = -0.02  # a press crosses this joint position from above
BUTTON_TRAVEL = 0.024
HEALTH_MARGIN = 0.2  # task mode: a cube this far outside the workspace is respawned (numerical blow-up)
# The parts come from ogbench's asset files, attached under these name prefixes.
PARTS = (("buttons.xml", "buttons/"), ("drawer.xml", "drawer/"), ("window.xml", "window/"))


class SceneEnv(UR5eEnv):
    """Drawer, window, buttons and cube(s); see the module docstring for the spaces."""

    # Narrowed in x (OGBench: up to 0.6) so that the arm does not hide the drawer and buttons.
    arm_sampling_bounds = np.array([[0.25, -0.2, 0.20], [0.40, 0.2, 0.35]])
    # hecrl-collect makes the env with these arguments unless told otherwise; hecrl-eval evaluates in
    # task mode, episode k on task 1 + k % 5 (the paper: 50 episodes per task).
    collection_env_kwargs = {"mode": "data_collection"}
    evaluation_env_kwargs = {"mode": "task"}
    evaluation_tasks = tasks.TASK_IDS

    def __init__(
        self,
        obs_type: str = "state",
        num_cubes: int = 1,
        mode: str = "task",
        views: tuple[str, ...] = ("front",),
        reward_type: str = "sparse",
        permute_cubes: bool = True,
        terminate_at_goal: bool = False,
        goal_observation: bool = True,
        image_size: int = 128,
        render_quality: str = "fast",
        render_mode: str | None = None,
        render_size: int | None = None,
    ):
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type={obs_type!r} is not one of {OBS_TYPES}")
        if isinstance(num_cubes, bool) or num_cubes not in (1, 2):
            raise ValueError(f"num_cubes={num_cubes!r}: Scene has 1 or 2 cubes")
        if mode not in MODES:
            raise ValueError(f"mode={mode!r} is not one of {MODES}")
        views = tuple(views)
        if not views or len(set(views)) != len(views) or any(v not in CAMERAS for v in views):
            raise ValueError(f"views={views!r} must be distinct names from {tuple(CAMERAS)}, e.g. ('front',)")
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"reward_type={reward_type!r} is not one of {REWARD_TYPES}")
        self.obs_type = obs_type
        self.num_cubes = int(num_cubes)
        self.mode = mode
        self.views = views
        self.reward_type = reward_type
        self.permute_cubes = permute_cubes
        self.terminate_at_goal = terminate_at_goal
        self.goal_observation = goal_observation
        super().__init__(
            tuple(CAMERAS[v] for v in views), image_size, render_quality, render_mode, render_size
        )
        self._find_scene_ids()

        n = self.num_cubes
        self.num_entities = 1 + n + 4
        self.feature_dim = FEATURES + len(ENTITY_TYPES)
        template = np.zeros((self.num_entities, self.feature_dim), dtype=np.float32)
        type_of_row = [0, *range(1, 1 + n), 3, 4, 5, 6]
        template[np.arange(self.num_entities), FEATURES + np.array(type_of_row)] = 1.0
        self._state_template = template
        self.button_states = np.zeros(2, dtype=np.int64)
        self.desired = np.zeros(3 * n + 4)
        self.task_id = 0
        self._goal_obs: np.ndarray | None = None
        self._tracker: SubtaskTracker | None = None

        if obs_type == "state":
            obs_space = spaces.Box(
                -np.inf, np.inf, shape=(self.num_entities, self.feature_dim), dtype=np.float32
            )
        else:
            obs_space = spaces.Box(0, 255, shape=(len(views), image_size, image_size, 3), dtype=np.uint8)
        goal_space = spaces.Box(-np.inf, np.inf, shape=(3 * n + 4,), dtype=np.float64)
        entries = {"observation": obs_space, "achieved_goal": goal_space, "desired_goal": goal_space}
        if goal_observation:
            entries["goal"] = obs_space
        self.observation_space = spaces.Dict(entries)

    # ----- model -----
    def _model_key(self):
        return ("scene", self.num_cubes)

    def _add_objects(self, spec: mujoco.MjSpec) -> None:
        root = descriptions_dir()
        for file, prefix in PARTS:  # before the cubes: buttons qpos 14-15, drawer 16, window 17
            spec.attach(
                mujoco.MjSpec.from_file(str(root / file)), frame=spec.worldbody.add_frame(), prefix=prefix
            )
        for i in range(self.num_cubes):
            body = spec.worldbody.add_body(name=f"object_{i}", pos=[0.3, 0.1 * i, CUBE_HALF_SIZE])
            body.add_freejoint(name=f"object_joint_{i}")
            body.add_geom(
                name=f"object_{i}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[CUBE_HALF_SIZE] * 3,
                density=CUBE_DENSITY,
                solref=[0.004, 1.0],
                contype=3,
                conaffinity=1,
                group=1,
                rgba=CUBE_COLORS[i],
            )

    def _find_scene_ids(self) -> None:
        m = self.model

        def joint(name: str) -> tuple[int, int]:
            j = m.joint(name).id
            return int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])

        buttons = [joint(f"buttons/buttonbox_joint_{i}") for i in range(2)]
        self._button_qpos = np.array([qpos for qpos, _ in buttons])
        self._button_dof = [dof for _, dof in buttons]
        self._drawer_qpos, self._drawer_dof = joint("drawer/drawer_slide")
        self._window_qpos, self._window_dof = joint("window/window_slide")
        self._drawer_joint = m.joint("drawer/drawer_slide").id
        self._window_joint = m.joint("window/window_slide").id
        self._cube_qpos = np.array([joint(f"object_joint_{i}")[0] for i in range(self.num_cubes)])
        self._cube_dof = np.array([joint(f"object_joint_{i}")[1] for i in range(self.num_cubes)])
        self._cube_pos_index = (self._cube_qpos[:, None] + np.arange(3)).ravel()
        self._cube_quat_index = (self._cube_qpos[:, None] + np.arange(3, 7)).ravel()
        self._button_geoms = [m.geom(f"buttons/btngeom_{i}").id for i in range(2)]
        self._button_sites = [m.site(f"buttons/btntop_{i}").id for i in range(2)]
        self._handle_materials = [
            m.material("drawer/drawer_handle").id,
            m.material("window/window_handle").id,
        ]
        self._drawer_site = m.site("drawer/drawer_handle_center").id
        self._window_site = m.site("window/window_handle_center").id

    # ----- state access -----
    @property
    def cube_positions(self) -> np.ndarray:
        """(n, 3) cube centres in metres."""
        return self.data.qpos[self._cube_pos_index].reshape(-1, 3).copy()

    @property
    def cube_yaws(self) -> np.ndarray:
        return yaw_of_quat(self.data.qpos[self._cube_quat_index].reshape(-1, 4))

    @property
    def drawer_position(self) -> float:
        """Drawer slide joint: 0 closed, -0.16 open."""
        return float(self.data.qpos[self._drawer_qpos])

    @property
    def window_position(self) -> float:
        """Window slide joint: 0 closed, 0.2 open."""
        return float(self.data.qpos[self._window_qpos])

    def button_top(self, i: int) -> np.ndarray:
        return self.data.site_xpos[self._button_sites[i]].copy()

    def handle(self, part: str) -> tuple[np.ndarray, float]:
        """World position and yaw of the drawer's or the window's handle."""
        site = self._drawer_site if part == "drawer" else self._window_site
        return self.data.site_xpos[site].copy(), yaw_of_matrix(self.data.site_xmat[site].reshape(3, 3))

    def handle_at(self, part: str, position: float) -> np.ndarray:
        """Where the handle of ``part`` would be with its slide joint at ``position``."""
        joint, now = (
            (self._drawer_joint, self.drawer_position)
            if part == "drawer"
            else (self._window_joint, self.window_position)
        )
        return self.handle(part)[0] + (position - now) * self.data.xaxis[joint]

    def cube_in_drawer(self, position: np.ndarray) -> bool:
        """Whether a point lies inside the drawer box (which moves with the drawer), now."""
        return bool(self.in_drawer_box(np.asarray(position), self.drawer_position))

    def in_drawer_box(self, points: np.ndarray, drawer: np.ndarray | float) -> np.ndarray:
        """Vectorised: whether points (..., 3) lie in the drawer box with the drawer slide at ``drawer``
        (broadcast against the points' leading axes): x in [0.21, 0.45], y within [h - 0.27, h - 0.07] of
        the handle's y, z in [0, 0.15]."""
        handle_y = (
            self.handle_at("drawer", 0.0)[1] + np.asarray(drawer) * self.data.xaxis[self._drawer_joint][1]
        )
        p = np.asarray(points)
        return (
            (p[..., 0] >= 0.21)
            & (p[..., 0] <= 0.45)
            & (p[..., 1] >= handle_y - 0.27)
            & (p[..., 1] <= handle_y - 0.07)
            & (p[..., 2] >= 0.0)
            & (p[..., 2] <= 0.15)
        )

    def configuration(self) -> np.ndarray:
        """The current configuration vector (``achieved_goal``)."""
        return tasks.configuration_vector(
            self.cube_positions, self.drawer_position, self.window_position, self.button_states
        )

    # ----- locks -----
    def _apply_button_states(self) -> None:
        m = self.model
        for i, (dof, material) in enumerate(
            zip((self._drawer_dof, self._window_dof), self._handle_materials, strict=True)
        ):
            unlocked = bool(self.button_states[i])
            m.dof_damping[dof] = UNLOCKED_DAMPING if unlocked else LOCKED_DAMPING
            rgba = UNLOCKED_RGBA if unlocked else LOCKED_RGBA
            m.geom_rgba[self._button_geoms[i]] = rgba
            m.mat_rgba[material] = rgba

    def _update_buttons(self, previous: np.ndarray) -> None:
        """Toggle each button whose joint crossed the threshold during the last control step."""
        current = self.data.qpos[self._button_qpos]
        pressed = (previous > BUTTON_THRESHOLD) & (current <= BUTTON_THRESHOLD)
        if pressed.any():
            self.button_states[pressed] = 1 - self.button_states[pressed]
            self._apply_button_states()

    def _control_step(self, action: np.ndarray) -> None:
        previous = self.data.qpos[self._button_qpos].copy()
        self._simulate(action)
        self._update_buttons(previous)

    # ----- configuration -----
    def _set_configuration(self, config: Configuration, yaws: np.ndarray) -> None:
        d = self.data
        for i in range(self.num_cubes):
            adr = self._cube_qpos[i]
            d.qpos[adr : adr + 3] = config.cubes[i]
            d.qpos[adr + 3 : adr + 7] = quat_of_yaw(yaws[i])
            d.qvel[self._cube_dof[i] : self._cube_dof[i] + 6] = 0.0
        d.qpos[self._button_qpos] = 0.0
        d.qpos[self._drawer_qpos] = config.drawer
        d.qpos[self._window_qpos] = config.window
        d.qvel[[*self._button_dof, self._drawer_dof, self._window_dof]] = 0.0
        self.button_states[:] = config.buttons
        self._apply_button_states()
        mujoco.mj_forward(self.model, d)

    # ----- observations -----
    def _state(self) -> np.ndarray:
        state = self._state_template.copy()
        self._write_agent_features(state[0])
        n = self.num_cubes
        yaws = self.cube_yaws
        state[1 : 1 + n, :3] = (self.cube_positions - POS_OFFSET) * POS_SCALE
        state[1 : 1 + n, 3] = np.cos(yaws)
        state[1 : 1 + n, 4] = np.sin(yaws)
        d = self.data
        drawer, window = 1 + n, 2 + n
        state[drawer, :3] = (d.site_xpos[self._drawer_site] - POS_OFFSET) * POS_SCALE
        state[drawer, 3] = self.drawer_position / tasks.DRAWER_RANGE[0]
        state[drawer, 4] = self.button_states[0]
        state[window, :3] = (d.site_xpos[self._window_site] - POS_OFFSET) * POS_SCALE
        state[window, 3] = self.window_position / tasks.WINDOW_RANGE[1]
        state[window, 4] = self.button_states[1]
        for i in range(2):
            row = 3 + n + i
            state[row, :3] = (d.site_xpos[self._button_sites[i]] - POS_OFFSET) * POS_SCALE
            state[row, 3] = self.button_states[i]
            state[row, 4] = -d.qpos[self._button_qpos[i]] / BUTTON_TRAVEL
        return state

    def _observe_modality(self) -> np.ndarray:
        return self._state() if self.obs_type == "state" else self.render_views()

    def _obs(self) -> dict:
        obs = {
            "observation": self._observe_modality(),
            "achieved_goal": self.configuration(),
            "desired_goal": self.desired.copy(),
        }
        if self.goal_observation:
            obs["goal"] = self._goal_obs.copy()
        return obs

    # ----- success and reward -----
    def success_components(self, achieved_goal, desired_goal) -> np.ndarray:
        """(..., n + 4) bool: per cube, drawer, window, button 0, button 1."""
        return tasks.success_components(achieved_goal, desired_goal, self.num_cubes)

    def _info(self, components: np.ndarray, achieved: np.ndarray) -> dict:
        info = {
            "is_success": bool(components.all()),
            "success_fraction": float(components.mean()),
            "successes": components,
            "button_states": self.button_states.copy(),
            "task_id": self.task_id,
        }
        if self._tracker is not None:
            self._tracker.update(achieved)
            info["subtask_progress"] = self._tracker.progress
            info["subtasks"] = self._tracker.done
        return info

    # ----- episode -----
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"task_id"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; the only option is 'task_id' (1..5)")
        rng = self.np_random
        n = self.num_cubes
        task = None
        task_id = options.get("task_id")
        if task_id is None and self.mode == "task":
            task_id = int(rng.integers(1, len(tasks.TASK_IDS) + 1))
        if task_id is not None:
            task = tasks.task(task_id, n)
        self.task_id = 0 if task is None else int(task_id)

        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._arm_qpos] = HOME_QPOS
        mujoco.mj_forward(m, d)
        qpos0, qvel0 = d.qpos.copy(), d.qvel.copy()
        if task is not None:
            init, goal = task.init, task.goal
            if n > 1 and self.permute_cubes:
                order = rng.permutation(n)
                init = Configuration(
                    tuple(init.cubes[k] for k in order), init.buttons, init.drawer, init.window
                )
                goal = Configuration(
                    tuple(goal.cubes[k] for k in order), goal.buttons, goal.drawer, goal.window
                )
            goal_yaws = np.zeros(n)
        else:
            goal = tasks.random_configuration(rng, n)
            init = tasks.random_configuration(rng, n)
            goal_yaws = rng.uniform(0, 2 * np.pi, n)

        # The goal first: a random arm, the goal configuration, two random actions to let it settle.
        self.desired = goal.vector()
        self._random_arm_pose()
        self._set_configuration(goal, goal_yaws)
        goal_frame = self._record_goal()

        # Then the start: the initial configuration (task starts jittered by up to 1 cm).
        self._restart(qpos0, qvel0)
        if task is not None:
            cubes = np.array(init.cubes)
            cubes[:, :2] += rng.uniform(-0.01, 0.01, size=(n, 2))
            drawer = float(np.clip(init.drawer + rng.uniform(-0.01, 0.01), *tasks.DRAWER_RANGE))
            window = float(np.clip(init.window + rng.uniform(-0.01, 0.01), *tasks.WINDOW_RANGE))
            init = Configuration(tuple(map(tuple, cubes)), init.buttons, drawer, window)
        self._set_configuration(init, rng.uniform(0, 2 * np.pi, n))
        self._tracker = None if task is None else SubtaskTracker(task.chains, self.desired, n)

        obs = self._obs()
        info = self._info(
            self.success_components(obs["achieved_goal"], obs["desired_goal"]), obs["achieved_goal"]
        )
        if task is not None:
            info["task_name"] = task.name
        if goal_frame is not None:
            info["goal_frame"] = goal_frame
        return obs, info

    def step(self, action):
        if self._goal_obs is None:
            raise RuntimeError("call reset() before step()")
        self._control_step(self.check_action(action))
        respawned = self.mode == "task" and self._respawn_lost_cubes()
        obs = self._obs()
        components = self.success_components(obs["achieved_goal"], obs["desired_goal"])
        terminated = bool(self.terminate_at_goal and components.all())
        info = self._info(components, obs["achieved_goal"])
        if respawned:
            info["respawned"] = True
        return obs, float(self._reward(components)), terminated, False, info

    def _respawn_lost_cubes(self) -> bool:
        """Put every cube back on the table if one left the workspace by more than 0.2 m (numerical blow-up;
        it can happen when a button is pressed while the drawer moves with a cube in it)."""
        pos = self.cube_positions
        if not np.any(
            (pos <= WORKSPACE_BOUNDS[0] - HEALTH_MARGIN) | (pos >= WORKSPACE_BOUNDS[1] + HEALTH_MARGIN)
        ):
            return False
        rng = self.np_random
        for i in range(self.num_cubes):
            xy = rng.uniform(tasks.OBJECT_BOUNDS[0], tasks.OBJECT_BOUNDS[1])
            adr = self._cube_qpos[i]
            self.data.qpos[adr : adr + 3] = [xy[0], xy[1], tasks.CUBE_Z]
            self.data.qpos[adr + 3 : adr + 7] = quat_of_yaw(rng.uniform(0, 2 * math.pi))
            self.data.qvel[self._cube_dof[i] : self._cube_dof[i] + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)
        return True

    # ----- scripted data collection -----
    def scripted_policy(self, rng: np.random.Generator | int | None = None, **settings):
        """The noisy subtask policy of the reference's Scene datasets (see ``hecrl_envs.scene.collector``)."""
        from hecrl_envs.scene.collector import make_collector

        return make_collector(self, rng, **settings)
