"""Damped least-squares inverse kinematics for one ViperX arm, on a kinematics-only copy of the model."""

from __future__ import annotations

import mujoco
import numpy as np


def rotation_error(target_quat: np.ndarray, current_quat: np.ndarray) -> np.ndarray:
    """World-frame rotation vector that takes the current orientation to the target one."""
    inv = np.empty(4)
    mujoco.mju_negQuat(inv, current_quat)
    diff = np.empty(4)
    mujoco.mju_mulQuat(diff, target_quat, inv)
    err = np.empty(3)
    mujoco.mju_quat2Vel(err, diff, 1.0)
    return err


def canonical_wrist(q: np.ndarray) -> np.ndarray:
    """The wrist twin of joint angles ``q`` (waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate)
    whose forearm roll lies in [-pi/2, pi/2].

    A 6-joint arm reaches every wrist orientation in two ways: (roll, angle, rotate) and
    (roll + pi, -angle, rotate + pi) give the same tool pose. A solver warm-started along a path keeps whichever
    twin it started on, so which twin it ends on depends on the target; picking one by rule keeps joint
    targets a continuous function of the target.
    """
    q = np.array(q, float)
    if abs(q[3]) > np.pi / 2:
        q[3] -= np.copysign(np.pi, q[3])
        q[4] = -q[4]
        q[5] = (q[5] + 2 * np.pi) % (2 * np.pi) - np.pi  # rotate + pi, wrapped into [-pi, pi)
    return q


class ArmIK:
    """Solve joint angles that put a site at a target pose, warm-started from the last solution."""

    def __init__(self, model: mujoco.MjModel, joint_names: list[str], site: str, damping: float = 1e-3):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site = model.site(site).id
        joints = [model.joint(n).id for n in joint_names]
        self.qpos_idx = np.array([model.jnt_qposadr[j] for j in joints])
        self.dof_idx = np.array([model.jnt_dofadr[j] for j in joints])
        self.lower = model.jnt_range[joints, 0]
        self.upper = model.jnt_range[joints, 1]
        self.damping = damping
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def set_robot_qpos(self, qpos: np.ndarray) -> None:
        self.data.qpos[: len(qpos)] = qpos

    def site_pose(self) -> tuple[np.ndarray, np.ndarray]:
        mujoco.mj_kinematics(self.model, self.data)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, self.data.site_xmat[self.site])
        return self.data.site_xpos[self.site].copy(), quat

    def solve(self, pos: np.ndarray, quat: np.ndarray, iterations: int = 50, tol: float = 1e-4) -> np.ndarray:
        """Joint angles (in the IK data, also returned) reaching (pos, quat); best effort within limits."""
        d = self.data
        for _ in range(iterations):
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_comPos(self.model, d)
            site_quat = np.empty(4)
            mujoco.mju_mat2Quat(site_quat, d.site_xmat[self.site])
            err = np.concatenate([pos - d.site_xpos[self.site], rotation_error(quat, site_quat)])
            if np.linalg.norm(err[:3]) < tol and np.linalg.norm(err[3:]) < 10 * tol:
                break
            mujoco.mj_jacSite(self.model, d, self._jacp, self._jacr, self.site)
            jac = np.vstack([self._jacp[:, self.dof_idx], self._jacr[:, self.dof_idx]])  # (6, 6)
            step = jac.T @ np.linalg.solve(jac @ jac.T + self.damping * np.eye(6), err)
            q = d.qpos[self.qpos_idx] + step
            d.qpos[self.qpos_idx] = np.clip(q, self.lower, self.upper)
        return d.qpos[self.qpos_idx].copy()
