"""Scripted expert for cube transfer: end-effector waypoints turned into joint targets by inverse kinematics.

As in ACT, the right arm grasps and lifts the cube, meets the left arm in the middle and hands it over.
Unlike ACT's two-pass recipe (a soft mocap weld, then a joint replay), the plan is solved here once per
episode as joint targets and executed directly in the joint-control environment, so the recorded episode is
exactly the rollout. The plan depends only on the cube's initial pose: with visual-only distractors a seed
gives the same actions in every scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from causal_act.expert.ik import ArmIK, canonical_wrist
from causal_act.sim import constants as C
from causal_act.sim.model import TOOL_SITES, build_model


def _quat_from_axes(x_axis, y_axis) -> np.ndarray:
    x = np.asarray(x_axis, float) / np.linalg.norm(x_axis)
    y = np.asarray(y_axis, float)
    y = y - x * (x @ y)
    y /= np.linalg.norm(y)
    mat = np.stack([x, y, np.cross(x, y)], axis=1)  # columns are the frame's axes in world coordinates
    import mujoco

    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, mat.ravel())
    return quat


@dataclass(frozen=True)
class ExpertParams:
    """Waypoint geometry (metres, world frame, of the point between the finger pads) and timing (steps)."""

    pick_pitch_deg: float = 60.0  # right gripper tilted down towards the cube
    approach_height: float = 0.10  # above the cube before descending
    grasp_height: float = 0.035  # tool point above the table when closing (cube centre is at 0.02)
    meet: tuple[float, float, float] = (0.0, 0.5, 0.25)  # where the right arm brings the cube
    left_offset: tuple[float, float, float] = (-0.015, 0.0, 0.0)  # left tool point relative to the held cube
    left_standoff: float = 0.10  # left gripper waits this far out before moving in
    t_above: int = 90
    t_down: int = 130
    t_close: int = 165
    t_lift: int = 200
    t_meet: int = 230
    t_left_ready: int = 100
    t_left_replan: int = 235  # the left arm aims at where the cube really is in the right gripper
    t_left_in: int = 262
    t_left_closed: int = 282
    t_right_open_start: int = 290
    t_right_open: int = 310
    t_right_retreat: int = 345
    t_left_retreat_start: int = 320
    t_left_retreat: int = 365


class ScriptedExpert:
    """An expert with full state: ``reset(cube_pose)``, then ``select_action(t, cube_pose)`` each step.

    The plan (joint targets from inverse kinematics of end-effector waypoints) is fixed at reset from the
    cube's initial pose, except that the left arm re-aims once, at ``t_left_replan``, at the cube's actual
    position in the right gripper (the arms lag their targets a little because of joint friction, and the
    cube settles in the grasp). A joint-error integrator was tried and made the hand-over less reliable
    (97 vs 100 of 100 seeds holding the cube at the end), so the targets are executed as planned.
    """

    def __init__(self, params: ExpertParams | None = None):
        self.params = params or ExpertParams()
        model = build_model(None).model
        self._ik = {
            arm: ArmIK(model, [f"vx300s_{arm}/{j}" for j in C.ARM_JOINTS], TOOL_SITES[arm]) for arm in C.ARMS
        }
        self._plan: np.ndarray | None = None

    def reset(self, cube_pose: np.ndarray) -> np.ndarray:
        cube = np.asarray(cube_pose, float)
        self._plan = np.zeros((C.EPISODE_STEPS, C.ACTION_DIM))
        self._plan[:, 7:14] = self._solve("right", self._right_waypoints(cube))
        self._plan[:, 0:7] = self._solve("left", self._left_waypoints(self.params.meet))
        return self._plan

    def select_action(self, t: int, cube_pose: np.ndarray) -> np.ndarray:
        if self._plan is None:
            raise RuntimeError("call reset(cube_pose) before select_action")
        p = self.params
        if t == p.t_left_replan:
            held = np.asarray(cube_pose[:3], float)
            self._plan[t:, 0:7] = self._solve("left", self._left_waypoints(held), start=t)
        return self._plan[min(t, C.EPISODE_STEPS - 1)].copy()

    # ------------------------------------------------------------------------------------------------------
    def _rest_pose(self, arm: str):
        ik = self._ik[arm]
        ik.set_robot_qpos(C.START_ARM_POSE)
        return ik.site_pose()

    def _right_waypoints(self, cube: np.ndarray):
        p = self.params
        pitch = np.deg2rad(p.pick_pitch_deg)
        # Right fingers point towards -x and down; they close along world y.
        quat = _quat_from_axes([-np.cos(pitch), 0, -np.sin(pitch)], [0, -1, 0])
        rest_pos, rest_quat = self._rest_pose("right")
        grasp = np.array([cube[0], cube[1], p.grasp_height])
        meet = np.array(p.meet)
        retreat = meet + [0.10, 0, 0]
        return [  # (t, tool position, tool orientation, gripper 0 closed .. 1 open)
            (0, rest_pos, rest_quat, _START_GRIP),
            (p.t_above, grasp + [0, 0, p.approach_height], quat, 1.0),
            (p.t_down, grasp, quat, 1.0),
            (p.t_close, grasp, quat, 0.0),
            (p.t_lift, grasp + [0, 0, 0.10], quat, 0.0),
            (p.t_meet, meet, quat, 0.0),
            (p.t_right_open_start, meet, quat, 0.0),
            (p.t_right_open, meet, quat, 1.0),
            (p.t_right_retreat, retreat, quat, 1.0),
            (C.EPISODE_STEPS, retreat, quat, 1.0),
        ]

    def _left_waypoints(self, held):
        p = self.params
        # Left fingers point towards +x, rolled 90 degrees so they close on the cube's top and bottom faces
        # while the right fingers hold its sides.
        quat = _quat_from_axes([1, 0, 0], [0, 0, 1])
        rest_pos, rest_quat = self._rest_pose("left")
        grip_at = np.asarray(held, float) + p.left_offset
        out = grip_at - [p.left_standoff, 0, 0]
        return [
            (0, rest_pos, rest_quat, _START_GRIP),
            (p.t_left_ready, np.array(p.meet) + p.left_offset - [p.left_standoff, 0, 0], quat, 1.0),
            (p.t_left_replan, out, quat, 1.0),
            (p.t_left_in, grip_at, quat, 1.0),
            (p.t_left_closed, grip_at, quat, 0.0),
            (p.t_left_retreat_start, grip_at, quat, 0.0),
            (p.t_left_retreat, out, quat, 0.0),
            (C.EPISODE_STEPS, out, quat, 0.0),
        ]

    def _solve(self, arm: str, waypoints, start: int = 0) -> np.ndarray:
        """(EPISODE_STEPS - start, 7) joint targets + gripper, warm-started along the trajectory.

        From rest (``start == 0``) the arm first moves in joint space to its first waypoint, solved on the
        canonical wrist twin (``canonical_wrist``); from there the tool follows the waypoints in Cartesian
        space. Solving the whole path in Cartesian space from rest would put the wrist on either twin
        depending on the cube's position (the rest pose's wrist angle has the opposite sign to most
        targets'), so that neighbouring cubes got joint targets about pi apart.
        """
        ik = self._ik[arm]
        out = np.zeros((C.EPISODE_STEPS - start, 7))
        first = 0
        if start == 0:
            t_first, pos, quat, _ = waypoints[1]
            rest = C.START_ARM_POSE[:6]
            ik.set_robot_qpos(C.START_ARM_POSE)
            target = canonical_wrist(ik.solve(pos, quat, iterations=100))
            ik.data.qpos[ik.qpos_idx] = target
            target = ik.solve(pos, quat, iterations=100)  # polish the twin (it is exact up to joint limits)
            for t in range(t_first):
                a = (t + 1) / t_first
                out[t, :6] = (1 - a) * rest + a * target
                out[t, 6] = _interpolate(waypoints, t + 1)[2]
            first = t_first
        for i, t in enumerate(range(start + first, C.EPISODE_STEPS), start=first):
            pos, quat, grip = _interpolate(waypoints, t + 1)  # where the arm should be after step t
            out[i, :6] = ik.solve(pos, quat, iterations=30 if i == 0 else 10)
            out[i, 6] = grip
        return out


_START_GRIP = float(C.normalize_gripper(C.START_ARM_POSE[6]))


def _interpolate(waypoints, t: float):
    for (t0, p0, q0, g0), (t1, p1, q1, g1) in zip(waypoints, waypoints[1:]):
        if t0 <= t <= t1:
            a = (t - t0) / max(t1 - t0, 1)
            return (1 - a) * np.asarray(p0) + a * np.asarray(p1), _slerp(q0, q1, a), (1 - a) * g0 + a * g1
    t_last, p_last, q_last, g_last = waypoints[-1]
    return np.asarray(p_last), np.asarray(q_last), g_last


def _slerp(q0, q1, a: float) -> np.ndarray:
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)
