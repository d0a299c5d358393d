"""Our damped-least-squares IK against the reference's controller (ogbench's DiffIKController)."""

import numpy as np
import pytest

from hecrl_envs.cube.env import CubeEnv
from hecrl_envs.ur5e.base_env import HOME_QPOS, R_DOWN, rot_z


def test_ik_matches_the_reference_controller():
    controllers = pytest.importorskip("ogbench.manipspace.controllers")
    import mujoco

    env = CubeEnv(num_cubes=1)
    reference = controllers.DiffIKController(model=env._ik.model, sites=["attachment_site"])
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(100):
        pos = rng.uniform([0.25, -0.35, 0.05], [0.6, 0.35, 0.35])
        yaw = rng.uniform(-np.pi, np.pi)
        rotation = rot_z(yaw) @ R_DOWN
        attach_pos = pos + rotation @ env._pa_translation
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, (rotation @ env._pa_rotation).ravel())
        ours = env._ik.solve(attach_pos, quat, HOME_QPOS)
        theirs = reference.solve(pos=attach_pos, quat=quat, curr_qpos=HOME_QPOS)
        worst = max(worst, float(np.abs(ours - theirs).max()))
    assert worst < 1e-6, worst
