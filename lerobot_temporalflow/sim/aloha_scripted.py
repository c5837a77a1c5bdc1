"""Scripted bimanual policies for gym-aloha's end-effector (mocap) tasks, in the manner of ACT's scripted demos
(Zhao et al. 2023, `scripted_policy.py`): per arm a list of timed waypoints (gripper pose + normalized gripper
opening), planned once from the objects' initial poses, linearly interpolated in position and slerped in
orientation at every control step.

The action is what gym-aloha's `BimanualViperXEndEffectorTask.before_step` reads: per arm the mocap position (3),
quaternion (w, x, y, z: MuJoCo order) and gripper opening (0 closed, 1 open), left arm first -> (16,).

Both plans are expressed in `duration` control steps (default 400 = 8 s at 50 Hz, ACT's episode and LeRobot's
`AlohaEnvConfig.episode_length`); the waypoint times are fractions of it so a shorter demo keeps the same shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def quat_mul(a, b) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def quat_axis_angle(axis, degrees: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    h = np.deg2rad(degrees) / 2
    return np.r_[np.cos(h), np.sin(h) * a]


def slerp(q0, q1, s: float) -> np.ndarray:
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    d = float(q0 @ q1)
    if d < 0:  # the short way round
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - s) * th) * q0 + np.sin(s * th) * q1) / np.sin(th)


@dataclass(frozen=True)
class Waypoint:
    t: float  # fraction of the episode's duration
    xyz: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    gripper: float  # normalized opening: 0 closed, 1 open


class WaypointTrajectory:
    """One arm's timed waypoints -> the (8,) mocap action at step k (position lerp, orientation slerp, gripper lerp)."""

    def __init__(self, waypoints: list[Waypoint], duration: int):
        if [w.t for w in waypoints] != sorted(w.t for w in waypoints) or waypoints[0].t != 0.0:
            raise ValueError("waypoints must start at t=0 and be in time order")
        self.wps, self.duration = waypoints, duration

    def __call__(self, k: int) -> np.ndarray:
        t = k / self.duration
        nxt = next((i for i, w in enumerate(self.wps) if w.t > t), None)
        if nxt is None:  # past the last waypoint: hold it
            w = self.wps[-1]
            return np.r_[w.xyz, w.quat, w.gripper]
        a, b = self.wps[nxt - 1], self.wps[nxt]
        s = (t - a.t) / (b.t - a.t)
        xyz = (1 - s) * np.asarray(a.xyz) + s * np.asarray(b.xyz)
        return np.r_[xyz, slerp(a.quat, b.quat, s), (1 - s) * a.gripper + s * b.gripper]


class BimanualScript:
    """Left and right trajectories -> gym-aloha's (16,) end-effector action."""

    def __init__(self, left: WaypointTrajectory, right: WaypointTrajectory):
        self.left, self.right = left, right

    def __call__(self, k: int) -> np.ndarray:
        return np.concatenate([self.left(k), self.right(k)])


def _wp(t, xyz, quat, g) -> Waypoint:
    return Waypoint(float(t), tuple(float(v) for v in xyz), tuple(float(v) for v in quat), float(g))


def transfer_cube_script(mocap_left, mocap_right, box_pose, duration: int = 400) -> BimanualScript:
    """The right arm picks the cube (tilted 60° about its y axis to reach down), carries it to a meeting point above
    the table centre and opens once the left arm, turned 90° about its x axis so its fingers close across the
    cube, has closed on it (the order gym-aloha's TransferCubeTask rewards: right touch, lift, left touch, off the
    table). Times follow ACT's plan (of 400 steps)."""
    box = np.asarray(box_pose[:3])
    ql, qr = np.asarray(mocap_left[3:7]), np.asarray(mocap_right[3:7])
    pick = quat_mul(qr, quat_axis_angle([0, 1, 0], -60))
    meet_left = quat_axis_angle([1, 0, 0], 90)
    meet = np.array([0.0, 0.5, 0.25])
    T = 1 / 400  # ACT's step times below, as fractions
    left = [
        _wp(0, mocap_left[:3], ql, 0),
        _wp(100 * T, meet + [-0.1, 0, -0.02], meet_left, 1),  # approach the meeting point, open
        _wp(260 * T, meet + [0.02, 0, -0.02], meet_left, 1),  # move in around the cube
        _wp(310 * T, meet + [0.02, 0, -0.02], meet_left, 0),  # close
        _wp(360 * T, meet + [-0.1, 0, -0.02], meet_left, 0),  # pull the cube away
        _wp(1.0, meet + [-0.1, 0, -0.02], meet_left, 0),
    ]
    right = [
        _wp(0, mocap_right[:3], qr, 0),
        _wp(90 * T, box + [0, 0, 0.08], pick, 1),  # above the cube, open
        _wp(130 * T, box + [0, 0, -0.015], pick, 1),  # down
        _wp(170 * T, box + [0, 0, -0.015], pick, 0),  # close
        _wp(200 * T, meet + [0.05, 0, 0], pick, 0),  # lift towards the meeting point
        _wp(220 * T, meet, pick, 0),
        _wp(310 * T, meet, pick, 1),  # open once the left gripper holds it
        _wp(360 * T, meet + [0.1, 0, 0], pick, 1),  # back off
        _wp(1.0, meet + [0.1, 0, 0], pick, 1),
    ]
    return BimanualScript(WaypointTrajectory(left, duration), WaypointTrajectory(right, duration))


def insertion_script(mocap_left, mocap_right, env_state, duration: int = 400) -> BimanualScript:
    """Left arm grasps the socket, right arm the peg (each tilted 60° to reach down), both lift and meet above the
    table centre, the peg raised 7 mm so it enters the socket's opening, then push together until the peg touches
    the pin inside (gym-aloha's InsertionTask success)."""
    peg, socket = np.asarray(env_state[:3]), np.asarray(env_state[7:10])
    ql, qr = np.asarray(mocap_left[3:7]), np.asarray(mocap_right[3:7])
    pick_l = quat_mul(ql, quat_axis_angle([0, 1, 0], 60))
    pick_r = quat_mul(qr, quat_axis_angle([0, 1, 0], -60))
    meet = np.array([0.0, 0.5, 0.15])
    lift_right = 0.00715  # the peg's grasp point sits this much below the socket opening's centre
    T = 1 / 400
    left = [
        _wp(0, mocap_left[:3], ql, 0),
        _wp(120 * T, socket + [0, 0, 0.08], pick_l, 1),
        _wp(170 * T, socket + [0, 0, -0.03], pick_l, 1),
        _wp(220 * T, socket + [0, 0, -0.03], pick_l, 0),
        _wp(285 * T, meet + [-0.1, 0, 0], pick_l, 0),
        _wp(340 * T, meet + [-0.05, 0, 0], pick_l, 0),
        _wp(1.0, meet + [-0.05, 0, 0], pick_l, 0),
    ]
    right = [
        _wp(0, mocap_right[:3], qr, 0),
        _wp(120 * T, peg + [0, 0, 0.08], pick_r, 1),
        _wp(170 * T, peg + [0, 0, -0.03], pick_r, 1),
        _wp(220 * T, peg + [0, 0, -0.03], pick_r, 0),
        _wp(285 * T, meet + [0.1, 0, lift_right], pick_r, 0),
        _wp(340 * T, meet + [0.05, 0, lift_right], pick_r, 0),
        _wp(1.0, meet + [0.05, 0, lift_right], pick_r, 0),
    ]
    return BimanualScript(WaypointTrajectory(left, duration), WaypointTrajectory(right, duration))


SCRIPTS = {"transfer_cube": transfer_cube_script, "insertion": insertion_script}
