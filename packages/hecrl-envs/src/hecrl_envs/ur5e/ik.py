"""Differential inverse kinematics for the UR5e (damped least squares on one site).

The same algorithm as the reference controller: solve J dq = e with damping 1e-12, scale each update so
that no joint moves more than 45 degrees, integrate with ``mj_integratePos``, at most 20 iterations,
stop when the position error is <= 1e-4 m and the orientation error <= 1e-4 rad.
"""

from __future__ import annotations

import mujoco
import numpy as np


class DampedLeastSquaresIK:
    """Solves joint positions that put ``site`` at a world pose, on a model of the arm alone."""

    def __init__(
        self,
        model: mujoco.MjModel,
        site: str,
        damping: float = 1e-12,
        max_step_rad: float = np.radians(45.0),
        max_iters: int = 20,
        pos_tol: float = 1e-4,
        rot_tol: float = 1e-4,
    ):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site_id = model.site(site).id
        self.max_step_rad = max_step_rad
        self.max_iters = max_iters
        self.pos_tol = pos_tol
        self.rot_tol = rot_tol
        self._damping = damping * np.eye(6)
        self._jac = np.zeros((6, model.nv))
        self._err = np.zeros(6)
        self._site_quat = np.zeros(4)
        self._err_quat = np.zeros(4)

    def solve(self, pos: np.ndarray, quat: np.ndarray, qpos_init: np.ndarray) -> np.ndarray:
        """Joint positions (nq,) reaching ``pos`` (3,) and ``quat`` (wxyz) from ``qpos_init``."""
        m, d = self.model, self.data
        d.qpos[:] = qpos_init
        for _ in range(self.max_iters):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)  # needed by mj_jacSite
            self._err[:3] = pos - d.site_xpos[self.site_id]
            mujoco.mju_mat2Quat(self._site_quat, d.site_xmat[self.site_id])
            mujoco.mju_negQuat(self._site_quat, self._site_quat)
            mujoco.mju_mulQuat(self._err_quat, quat, self._site_quat)
            mujoco.mju_quat2Vel(self._err[3:], self._err_quat, 1.0)
            if (
                np.linalg.norm(self._err[:3]) <= self.pos_tol
                and np.linalg.norm(self._err[3:]) <= self.rot_tol
            ):
                break
            mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], self.site_id)
            jac = self._jac
            dq = jac.T @ np.linalg.solve(jac @ jac.T + self._damping, self._err)
            largest = np.abs(dq).max()
            if largest > self.max_step_rad:
                dq *= self.max_step_rad / largest
            mujoco.mj_integratePos(m, d.qpos, dq, 1.0)
        return d.qpos.copy()
