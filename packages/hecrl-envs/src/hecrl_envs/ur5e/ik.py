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
        self._hessian = np.zeros((6, 6))
        self._weights = np.zeros(6)

    def solve(self, pos: np.ndarray, quat: np.ndarray, qpos_init: np.ndarray) -> np.ndarray:
        """Joint positions (nq,) reaching ``pos`` (3,) and ``quat`` (wxyz) from ``qpos_init``."""
        m, d, err, jac = self.model, self.data, self._err, self._jac
        pos_tol2, rot_tol2 = self.pos_tol**2, self.rot_tol**2
        d.qpos[:] = qpos_init
        for _ in range(self.max_iters):
            mujoco.mj_kinematics(m, d)
            np.subtract(pos, d.site_xpos[self.site_id], out=err[:3])
            mujoco.mju_mat2Quat(self._site_quat, d.site_xmat[self.site_id])
            mujoco.mju_negQuat(self._site_quat, self._site_quat)
            mujoco.mju_mulQuat(self._err_quat, quat, self._site_quat)
            mujoco.mju_quat2Vel(err[3:], self._err_quat, 1.0)
            if err[:3] @ err[:3] <= pos_tol2 and err[3:] @ err[3:] <= rot_tol2:
                break
            mujoco.mj_comPos(m, d)  # needed by mj_jacSite
            mujoco.mj_jacSite(m, d, jac[:3], jac[3:], self.site_id)
            # dq = J^T (J J^T + damping)^-1 e, with MuJoCo's Cholesky solver (cheaper than numpy's for 6x6).
            np.matmul(jac, jac.T, out=self._hessian)
            self._hessian += self._damping
            mujoco.mju_cholFactor(self._hessian, 0.0)
            mujoco.mju_cholSolve(self._weights, self._hessian, err)
            dq = jac.T @ self._weights
            largest = np.abs(dq).max()
            if largest > self.max_step_rad:
                dq *= self.max_step_rad / largest
            mujoco.mj_integratePos(m, d.qpos, dq, 1.0)
        return d.qpos.copy()
