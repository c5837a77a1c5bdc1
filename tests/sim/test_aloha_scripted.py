"""The scripted bimanual policy's pieces (sim/aloha_scripted.py), exactly: quaternion maths in MuJoCo's (w, x, y, z)
order, waypoint interpolation and the (16,) action layout gym-aloha's end-effector task reads."""

import numpy as np
import pytest

from lerobot_temporalflow.flow.robot import quat_matrix
from lerobot_temporalflow.sim.aloha_scripted import (
    Waypoint,
    WaypointTrajectory,
    quat_axis_angle,
    quat_mul,
    slerp,
    transfer_cube_script,
)


def test_quaternions_compose_and_rotate_as_mujoco_does():
    qx90 = quat_axis_angle([1, 0, 0], 90)
    np.testing.assert_allclose(quat_matrix(qx90) @ [0, 1, 0], [0, 0, 1], atol=1e-12)  # y -> z
    qy = quat_axis_angle([0, 1, 0], -60)
    np.testing.assert_allclose(quat_matrix(quat_mul(qx90, qy)), quat_matrix(qx90) @ quat_matrix(qy), atol=1e-12)
    half = slerp([1, 0, 0, 0], qx90, 0.5)
    np.testing.assert_allclose(half, quat_axis_angle([1, 0, 0], 45), atol=1e-12)
    # the short way round: -q is the same rotation
    np.testing.assert_allclose(quat_matrix(slerp([1, 0, 0, 0], -qx90, 0.5)), quat_matrix(half), atol=1e-12)


def test_waypoints_interpolate_position_orientation_and_gripper_then_hold():
    q0, q1 = (1.0, 0.0, 0.0, 0.0), tuple(quat_axis_angle([0, 0, 1], 90))
    traj = WaypointTrajectory([Waypoint(0.0, (0, 0, 0), q0, 0.0), Waypoint(0.5, (1, 2, 3), q1, 1.0)], duration=100)
    np.testing.assert_allclose(traj(0), [0, 0, 0, *q0, 0])
    a = traj(25)  # halfway through the only segment
    np.testing.assert_allclose(a[:3], [0.5, 1.0, 1.5])
    np.testing.assert_allclose(a[3:7], quat_axis_angle([0, 0, 1], 45), atol=1e-12)
    assert a[7] == pytest.approx(0.5)
    np.testing.assert_allclose(traj(80), [1, 2, 3, *q1, 1.0])  # past the last waypoint: held
    with pytest.raises(ValueError, match="waypoints must start at t=0 and be in time order"):
        WaypointTrajectory([Waypoint(0.5, (0, 0, 0), q0, 0.0), Waypoint(0.2, (0, 0, 0), q0, 0.0)], 10)


def test_transfer_cube_script_starts_at_the_mocap_poses_and_picks_with_the_right_arm():
    left0 = np.r_[-0.317, 0.5, 0.295, 1, 0, 0, 0]
    right0 = np.r_[0.317, 0.5, 0.295, 1, 0, 0, 0]
    box = np.r_[0.1, 0.55, 0.02, 1, 0, 0, 0]
    script = transfer_cube_script(left0, right0, box, duration=400)
    a0 = script(0)
    assert a0.shape == (16,)  # left (xyz, quat, gripper), right (xyz, quat, gripper): BimanualViperXEndEffectorTask
    np.testing.assert_allclose(a0, np.r_[left0, 0.0, right0, 0.0])
    # step 130 of 400 (ACT's times): right fingers around the cube, open; step 170: closed on it
    np.testing.assert_allclose(script(130)[8:11], box[:3] + [0, 0, -0.015], atol=1e-12)
    assert script(130)[15] == pytest.approx(1.0) and script(170)[15] == pytest.approx(0.0)
    # the same plan at half the duration reaches the same waypoint at half the step
    np.testing.assert_allclose(transfer_cube_script(left0, right0, box, duration=200)(65), script(130))
