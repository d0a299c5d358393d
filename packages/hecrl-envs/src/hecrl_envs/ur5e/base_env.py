"""The UR5e + Robotiq 2F-85 base environment: relative end-effector control, proprioception, rendering.

Control follows the reference exactly: a 5-D action in [-1, 1] scaled by (0.05 m, 0.05 m, 0.05 m,
0.3 rad, 1.0) is a relative target for the pinch point (position clipped to the workspace), its yaw
(gripper pointing down) and the gripper opening; differential IK turns the target into arm joint
position targets; the physics then runs 25 substeps of 2 ms (20 Hz control).

Subclasses add their objects to the ``MjSpec`` and define observations, goals and success.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Callable, Hashable

import gymnasium as gym
import mujoco
import numpy as np

from hecrl_envs.goal_env import GoalEnv
from hecrl_envs.ur5e.assets import CameraSpec, build_arena, build_ik_model
from hecrl_envs.ur5e.ik import DampedLeastSquaresIK
from hecrl_envs.ur5e.rendering import RENDER_QUALITIES, MultiViewRenderer

ACTION_SCALE = np.array([0.05, 0.05, 0.05, 0.3, 1.0])
WORKSPACE_BOUNDS = np.array([[0.25, -0.35, 0.02], [0.6, 0.35, 0.35]])
HOME_QPOS = np.array([-np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
ARM_KP = np.array([4500.0, 4500.0, 4500.0, 2000.0, 2000.0, 500.0])
PHYSICS_TIMESTEP = 0.002
CONTROL_TIMESTEP = 0.05
N_SUBSTEPS = 25
# Gripper pointing down: a 180 degree rotation about x (quaternion wxyz (0, 1, 0, 0)).
R_DOWN = np.diag([1.0, -1.0, -1.0])
# State normalisation shared by the MuJoCo envs: xyz' = (p - (0.425, 0, 0)) * 10.
POS_OFFSET = np.array([0.425, 0.0, 0.0])
POS_SCALE = 10.0


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of_matrix(rotation: np.ndarray) -> float:
    """ZYX-Euler yaw of a 3x3 rotation matrix, in (-pi, pi]."""
    return math.atan2(rotation[1, 0], rotation[0, 0])


def yaw_of_quat(quat: np.ndarray) -> np.ndarray:
    """ZYX-Euler yaw of wxyz quaternions (..., 4): atan2(2(wz + xy), 1 - 2(y^2 + z^2))."""
    q = np.asarray(quat)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_of_yaw(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


_COMPILED: dict[Hashable, mujoco.MjModel] = {}


def compiled_model(key: Hashable, build: Callable[[], mujoco.MjSpec]) -> mujoco.MjModel:
    """A private copy of the model compiled from ``build()``; compiled once per process per ``key``.

    Compiling the arm's meshes takes about a second, and tests and collectors make many envs.
    """
    if key not in _COMPILED:
        model = build().compile()
        model.opt.timestep = PHYSICS_TIMESTEP
        _COMPILED[key] = model
    return copy.deepcopy(_COMPILED[key])


class UR5eEnv(GoalEnv):
    """Base class; subclasses implement ``_add_objects``, ``_model_key`` and the episode logic.

    A ``GoalEnv``: the subclasses' ``reset`` calls ``super().reset``, where GoalEnv checks that the
    observation space is a Dict with ``observation``, ``achieved_goal`` and ``desired_goal``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / CONTROL_TIMESTEP))}

    arm_sampling_bounds = np.array([[0.25, -0.35, 0.20], [0.6, 0.35, 0.35]])

    def __init__(
        self,
        cameras: tuple[CameraSpec, ...],
        image_size: int = 128,
        render_quality: str = "fast",
        render_mode: str | None = None,
    ):
        if render_quality not in RENDER_QUALITIES:
            raise ValueError(f"render_quality={render_quality!r} is not one of {RENDER_QUALITIES}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not supported; use None or 'rgb_array'")
        if not isinstance(image_size, int) or image_size < 16:
            raise ValueError(f"image_size={image_size!r} must be an int >= 16")
        self.cameras = cameras
        self.image_size = image_size
        self.render_quality = render_quality
        self.render_mode = render_mode

        key = self._model_key()
        self.model = compiled_model(("physics", cameras, key), lambda: self._build_spec(decimate=False))
        self.data = mujoco.MjData(self.model)
        if render_quality == "fast":
            render_model = compiled_model(("render", cameras, key), lambda: self._build_spec(decimate=True))
        else:
            render_model = self.model
        self._renderer = MultiViewRenderer(
            self.model, render_model, [c.name for c in cameras], image_size, image_size, render_quality
        )
        self._ik = DampedLeastSquaresIK(_ik_model(), "attachment_site")
        self._find_ids()

        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(5,), dtype=np.float32)

    # ----- model -----
    def _model_key(self) -> Hashable:
        raise NotImplementedError

    def _add_objects(self, spec: mujoco.MjSpec) -> None:
        raise NotImplementedError

    def _build_spec(self, decimate: bool) -> mujoco.MjSpec:
        spec = build_arena(self.cameras, decimate_meshes=decimate)
        self._add_objects(spec)
        return spec

    def _find_ids(self) -> None:
        m = self.model
        self._arm_qpos = np.arange(6)  # the arm is assembled first: its joints are qpos 0-5
        self._arm_actuators = np.array(
            [
                m.actuator(f"ur5e/{n}").id
                for n in ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
            ]
        )
        self._gripper_actuator = m.actuator("ur5e/robotiq/fingers_actuator").id
        self._gripper_qpos = m.jnt_qposadr[m.joint("ur5e/robotiq/right_driver_joint").id]
        self._gripper_dof = m.jnt_dofadr[m.joint("ur5e/robotiq/right_driver_joint").id]
        self._pinch_site = m.site("ur5e/robotiq/pinch").id
        self._attach_site = m.site("ur5e/attachment_site").id
        self._right_pad_body = m.body("ur5e/robotiq/right_pad").id
        # Position servos with the reference's gains (velocity bias stays at the XML values).
        m.actuator_gainprm[self._arm_actuators, 0] = ARM_KP
        m.actuator_biasprm[self._arm_actuators, 1] = -ARM_KP
        # The fixed pinch -> attachment transform, from the compiled home pose.
        d = self.data
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        r_p, r_a = d.site_xmat[self._pinch_site].reshape(3, 3), d.site_xmat[self._attach_site].reshape(3, 3)
        self._pa_rotation = r_p.T @ r_a
        self._pa_translation = r_p.T @ (d.site_xpos[self._attach_site] - d.site_xpos[self._pinch_site])

    # ----- robot -----
    @property
    def effector_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._pinch_site].copy()

    @property
    def effector_yaw(self) -> float:
        xmat = self.data.site_xmat[self._pinch_site]  # row-major 3x3: R[0, 0] = xmat[0], R[1, 0] = xmat[3]
        return math.atan2(xmat[3], xmat[0])

    @property
    def gripper_opening(self) -> float:
        """0 = open, 1 = closed."""
        return min(max(float(self.data.qpos[self._gripper_qpos]) / 0.8, 0.0), 1.0)

    @property
    def gripper_contact(self) -> float:
        """Contact force on the right finger pad, clip(|f| / 50, 0, 1) (valid after a step)."""
        return float(np.clip(np.linalg.norm(self.data.cfrc_ext[self._right_pad_body]) / 50.0, 0.0, 1.0))

    def _solve_arm(self, pos: np.ndarray, yaw: float, qpos_init: np.ndarray) -> np.ndarray:
        """Arm joint positions that put the pinch point at ``pos`` with the gripper down at ``yaw``."""
        rotation = rot_z(yaw) @ R_DOWN  # gripper pointing down, turned by yaw
        attach_pos = pos + rotation @ self._pa_translation
        attach_quat = np.empty(4)
        mujoco.mju_mat2Quat(attach_quat, (rotation @ self._pa_rotation).ravel())
        return self._ik.solve(attach_pos, attach_quat, qpos_init)

    def _set_control(self, action: np.ndarray) -> None:
        delta = action * ACTION_SCALE
        target_pos = np.clip(self.effector_pos + delta[:3], WORKSPACE_BOUNDS[0], WORKSPACE_BOUNDS[1])
        yaw = self.effector_yaw + delta[3]
        target_yaw = math.atan2(math.sin(yaw), math.cos(yaw))  # wrapped to (-pi, pi]
        target_opening = min(max(self.gripper_opening + delta[4], 0.0), 1.0)
        arm_qpos = self.data.qpos[self._arm_qpos]
        self.data.ctrl[self._arm_actuators] = self._solve_arm(target_pos, target_yaw, arm_qpos)
        self.data.ctrl[self._gripper_actuator] = 255.0 * target_opening

    def _simulate(self, action: np.ndarray) -> None:
        """One control step: IK to joint targets, then 25 physics substeps."""
        self._set_control(action)
        mujoco.mj_step(self.model, self.data, nstep=N_SUBSTEPS)
        mujoco.mj_rnePostConstraint(self.model, self.data)  # contact forces for gripper_contact

    def _control_step(self, action: np.ndarray) -> None:
        """One env step's simulation; subclasses add what follows the physics (Scene: button toggles)."""
        self._simulate(action)

    def _observe_modality(self) -> np.ndarray:
        """The observation (state array or camera images) of the current state."""
        raise NotImplementedError

    def _record_goal(self) -> np.ndarray | None:
        """With the goal scene set: two random actions to let it settle (as the reference), then store the
        goal observation; returns the front view for videos when render_mode is 'rgb_array'."""
        for _ in range(2):
            self._control_step(self.np_random.uniform(-1.0, 1.0, 5))
        self._goal_obs = self._observe_modality()
        return self.render_views([0])[0] if self.render_mode == "rgb_array" else None

    def _restart(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Back to the saved reset state with the clock at 0 and a new random arm pose (the episode start)."""
        self.data.qpos[:], self.data.qvel[:] = qpos, qvel
        self.data.time = 0.0
        self._random_arm_pose()

    def _random_arm_pose(self, bounds: np.ndarray | None = None) -> None:
        """Put the arm at a uniformly random effector position and yaw (IK from the home pose)."""
        bounds = self.arm_sampling_bounds if bounds is None else bounds
        pos = self.np_random.uniform(bounds[0], bounds[1])
        yaw = self.np_random.uniform(-np.pi, np.pi)
        self.data.qpos[self._arm_qpos] = self._solve_arm(pos, yaw, HOME_QPOS)
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _write_agent_features(self, row: np.ndarray) -> None:
        """Write [x', y', z', cos(yaw), sin(yaw), 3 * opening] of the pinch point into ``row[:6]``."""
        row[:3] = (self.data.site_xpos[self._pinch_site] - POS_OFFSET) * POS_SCALE
        yaw = self.effector_yaw
        row[3] = math.cos(yaw)
        row[4] = math.sin(yaw)
        row[5] = 3.0 * self.gripper_opening

    def check_action(self, action) -> np.ndarray:
        """The action as a float64 (5,) array; a clear error for a wrong shape, NaN or out-of-range value."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (5,):
            raise ValueError(
                f"action has shape {a.shape}; expected (5,): (dx, dy, dz, dyaw, dgripper), each in [-1, 1]"
            )
        if np.abs(a).max() <= 1.0 + 1e-6:  # the common case in one test (False for NaN too)
            return a
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {a} contains NaN or inf; every component must be finite, in [-1, 1]")
        raise ValueError(f"action {a} is outside [-1, 1]; clip it (np.clip(action, -1, 1)) before stepping")

    # ----- success and reward, from per-component success flags -----
    def success_components(self, achieved_goal, desired_goal) -> np.ndarray:
        """(..., components) bool: which parts of the goal hold (subclasses: cubes; Scene: also locks...)."""
        raise NotImplementedError

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        """Vectorised: sparse 0 if every component holds else -1; step (satisfied - total) / total."""
        return self._reward(self.success_components(achieved_goal, desired_goal))

    def _reward(self, components: np.ndarray) -> np.ndarray:
        """Reward from the (..., k) component flags (shared by step and compute_reward)."""
        if self.reward_type == "sparse":
            return np.where(components.all(axis=-1), 0.0, -1.0)
        return components.mean(axis=-1) - 1.0

    def compute_terminated(self, achieved_goal, desired_goal, info=None):
        """Vectorised like compute_reward: True where every component holds, if terminate_at_goal."""
        done = self.success_components(achieved_goal, desired_goal).all(axis=-1)
        return np.logical_and(self.terminate_at_goal, done)

    def compute_truncated(self, achieved_goal, desired_goal, info=None):
        """Vectorised: all False, as in step (the TimeLimit wrapper truncates)."""
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)

    # ----- rendering -----
    def render_views(self, views: list[int] | None = None) -> np.ndarray:
        """Camera images (views, H, W, 3) uint8 of the current state."""
        return self._renderer.render(self.data, views)

    def render(self):
        """The front view (H, W, 3) uint8, for videos."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array' to gym.make")
            return None
        return self.render_views([0])[0]

    def close(self):
        self._renderer.close()


@functools.cache
def _ik_model() -> mujoco.MjModel:
    return build_ik_model()
