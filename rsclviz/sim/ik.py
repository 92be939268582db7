"""Damped-least-squares inverse kinematics of the arm's tool centre point.

One solve takes the current joint angles and a target TCP pose and returns joint targets
[7]. Each iteration poses a private scratch `MjData` (so the simulation state is never touched),
takes the site Jacobian [6, 7] and applies

    dq = J^T (J J^T + lambda^2 I)^-1 e  +  (I - J^+ J) k (q_home - q)

where e = [position error (m); w * rotation error (axis-angle, rad)] and the second term pulls
the redundant degree of freedom towards the home posture without disturbing the TCP.
"""

from __future__ import annotations

import mujoco
import numpy as np

from rsclviz.sim import arm
from rsclviz.sim.geometry import axis_angle_from_rot


class DlsIK:
    """IK for one compiled model (arm joints must be the model's first 7 dofs)."""

    def __init__(self, model: mujoco.MjModel, *, damping: float = 0.04, rot_weight: float = 0.4,
                 posture_gain: float = 0.05, max_step: float = 0.25, iterations: int = 3):
        self.model = model
        self.scratch = mujoco.MjData(model)
        self.site = model.site("tcp").id
        self.damping, self.rot_weight = damping, rot_weight
        self.posture_gain, self.max_step, self.iterations = posture_gain, max_step, iterations
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))
        self._lo, self._hi = arm.JOINT_RANGES[:, 0], arm.JOINT_RANGES[:, 1]

    def solve(self, qpos: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray) -> np.ndarray:
        """Joint targets [7] that move the TCP towards (target_pos [3], target_rot [3, 3]).

        `qpos` is the full current qpos [nq] (objects included, they do not move here)."""
        m, d = self.model, self.scratch
        d.qpos[:] = qpos
        q = d.qpos[:arm.N_ARM].copy()
        w = self.rot_weight
        lam2 = self.damping ** 2
        for _ in range(self.iterations):
            d.qpos[:arm.N_ARM] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            pos = d.site_xpos[self.site]
            rot = d.site_xmat[self.site].reshape(3, 3)
            err = np.concatenate([target_pos - pos, w * axis_angle_from_rot(target_rot @ rot.T)])
            mujoco.mj_jacSite(m, d, self._jp, self._jr, self.site)
            J = np.vstack([self._jp[:, :arm.N_ARM], w * self._jr[:, :arm.N_ARM]])
            JJt = J @ J.T + lam2 * np.eye(6)
            J_pinv = J.T @ np.linalg.solve(JJt, np.eye(6))
            dq = J_pinv @ err
            dq += (np.eye(arm.N_ARM) - J_pinv @ J) @ (self.posture_gain * (arm.HOME_Q - q))
            dq = np.clip(dq, -self.max_step, self.max_step)
            q = np.clip(q + dq, self._lo, self._hi)
        return q
