"""Joints from the end-effector pose (data/pose_joints.py, the embodiment's `joints_from_pose:`), issue 15 §1."""

import json
import shutil
import sys

import numpy as np
import pytest
import yaml
from lerobot_temporalflow.data.synthetic import LIBERO_YAML, make_libero_like_dataset
from data_fixtures import REPO, rewrite_column

EEF_YAML = REPO / "configs" / "embodiments" / "libero_panda_agentview_eef.yaml"
T_WORLD_BASE = np.array([-0.66, 0.0, 0.912])  # robot0_base in LIBERO's tabletop scenes (identity rotation)


@pytest.fixture(scope="module")
def eef():
    from lerobot_temporalflow.data.embodiment import Embodiment

    emb = Embodiment.load(EEF_YAML)
    emb.robot  # builds the solver and checks the joint mapping
    return emb


@pytest.fixture(scope="module")
def mj_pose():
    """q (N, 9: arm + fingers) -> LeRobot LIBERO observation.state[:6] (world frame), computed the way LIBERO and
    LeRobot do it: MuJoCo site/body poses of the same robot, quaternion wxyz -> xyzw -> LeRobot's own axis-angle."""
    import mujoco
    from lerobot.sim.integrations.libero import _quat_to_axisangle

    from lerobot_temporalflow.flow.robot import robosuite_robot_xml

    m = mujoco.MjModel.from_xml_string(robosuite_robot_xml())
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripper0_grip_site")
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot0_right_hand")

    def pose(q):
        out = np.empty((len(q), 6), np.float32)
        for i, qi in enumerate(q):
            d.qpos[:9] = qi
            mujoco.mj_kinematics(m, d)
            out[i, :3] = d.site_xpos[site] + T_WORLD_BASE
            out[i, 3:] = _quat_to_axisangle(np.r_[d.xquat[hand][1:], d.xquat[hand][0]])
        return out

    return pose


def test_robosuite_mjcf_reads_joint_ranges_in_radians():
    import mujoco

    from lerobot_temporalflow.flow.robot import robosuite_robot_xml

    m = mujoco.MjModel.from_xml_string(robosuite_robot_xml())
    np.testing.assert_allclose(m.jnt_range[0], [-2.8973, 2.8973])  # robots/panda/robot.xml; degrees would be +-0.0506
    np.testing.assert_allclose(m.jnt_range[3], [-3.0718, -0.0698])


def test_rotation_conventions_agree_and_axis_angle_beyond_pi_is_accepted():
    from lerobot_temporalflow.data.pose_joints import rotation_matrices

    rng = np.random.default_rng(0)
    aa = rng.normal(size=(20, 3))
    aa *= (rng.uniform(0.1, np.pi, 20) / np.linalg.norm(aa, axis=1))[:, None]
    beyond = aa * (1 - 2 * np.pi / np.linalg.norm(aa, axis=1))[:, None]  # same rotation, norm in (pi, 2 pi)
    np.testing.assert_allclose(rotation_matrices(beyond, "axis_angle"), rotation_matrices(aa, "axis_angle"), atol=1e-12)
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_rotvec(aa).as_quat()
    np.testing.assert_allclose(rotation_matrices(2 * xyzw, "quat_xyzw"), Rotation.from_rotvec(aa).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rotation_matrices(np.roll(xyzw, 1, axis=1), "quat_wxyz"),
                               rotation_matrices(xyzw, "quat_xyzw"), atol=1e-12)


def test_solution_reproduces_the_pose_at_the_inertia_weighted_projection_of_the_posture(eef, mj_pose):
    """FK(q) = pose, and M(q) (q - q0) lies in range(J^T): the stationarity condition of min (q-q0)^T M (q-q0) on
    the pose's self-motion manifold, where robosuite's OSC null-space torque N^T M kp (q0 - q) vanishes."""
    import torch

    solver = eef.pose_solver
    rng = np.random.default_rng(1)
    n = 40
    q_true = np.c_[solver.q0 + np.cumsum(rng.normal(0, 0.03, (n, 7)), 0), np.full((n, 1), 0.02), np.full((n, 1), -0.02)]
    rows = mj_pose(q_true)
    sol = solver.solve(rows, q_other={"gripper0_finger_joint1": q_true[:, 7], "gripper0_finger_joint2": q_true[:, 8]})
    assert sol.position_error_m.max() < 1e-6 and sol.rotation_error_deg.max() < 1e-4
    M = solver.inertia(sol.q, {"gripper0_finger_joint1": q_true[:, 7], "gripper0_finger_joint2": q_true[:, 8]})
    J = solver.serial.jacobian(torch.from_numpy(sol.q)).numpy()  # (n, 6, 7)
    g = (M @ (sol.q - solver.q0)[:, :, None])[..., 0]  # (n, 7)
    for i in range(n):
        lam = np.linalg.lstsq(J[i].T, g[i], rcond=None)[0]
        assert np.linalg.norm(J[i].T @ lam - g[i]) < 1e-6 * max(np.linalg.norm(g[i]), 1e-3)
    # the weighting matters: the plain joint-space projection is another joint vector for the same poses
    from dataclasses import replace

    from lerobot_temporalflow.data.pose_joints import PoseJointSolver

    plain = PoseJointSolver.__new__(PoseJointSolver)
    plain.__dict__.update(solver.__dict__, _mj=None, source=replace(solver.source, posture_weight="identity"))
    q_plain = plain.solve(rows).q
    assert plain.errors(q_plain, *solver.targets(rows))[0].max() < 1e-6
    assert np.abs(q_plain - sol.q).max() > 1e-2


def _eef_raw(**changes):
    raw = yaml.safe_load(EEF_YAML.read_text())
    raw["joints_from_pose"].update(changes)
    return raw


@pytest.mark.parametrize("changes,field,expect", [
    ({"rotaton": [3, 6]}, "joints_from_pose.rotaton", "unknown field"),
    ({"position": [0, 2]}, "joints_from_pose.position", "stop - start = 3"),
    ({"convention": "quat_xyzw"}, "joints_from_pose.rotation", "stop - start = 4"),
    ({"convention": "euler"}, "joints_from_pose.convention", "allowed: axis_angle, quat_xyzw, quat_wxyz"),
    ({"frame": "base"}, "joints_from_pose.T_world_base", "only with frame `world`"),
    ({"posture_weight": "mass"}, "joints_from_pose.posture_weight", "allowed: inertia, identity"),
    ({"max_position_error_m": 0}, "joints_from_pose.max_position_error_m", "must be > 0"),
])
def test_joints_from_pose_section_refuses_bad_fields(changes, field, expect):
    from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError

    with pytest.raises(EmbodimentError, match=f"field `{field}`: .*{expect}"):
        Embodiment.from_dict(_eef_raw(**changes), EEF_YAML)


def test_world_frame_needs_the_base_pose_and_a_joint_cannot_come_from_both():
    from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError

    raw = _eef_raw()
    del raw["joints_from_pose"]["T_world_base"]
    with pytest.raises(EmbodimentError, match="field `joints_from_pose.T_world_base`: missing"):
        Embodiment.from_dict(raw, EEF_YAML)
    raw = _eef_raw()
    raw["joints"]["robot0_joint4"] = {"key": "observation.state", "index": 0}
    with pytest.raises(EmbodimentError, match="field `joints.robot0_joint4`: this joint is solved from the pose"):
        Embodiment.from_dict(raw, EEF_YAML).robot
    raw = _eef_raw(position_link="gripper0_grip_sight")
    with pytest.raises(EmbodimentError, match="field `joints_from_pose`: .*'gripper0_grip_sight' is not a link"):
        Embodiment.from_dict(raw, EEF_YAML).robot


# ------------------------------------------------------------------------------------------------- labelling
@pytest.fixture(scope="module")
def eef_dataset(tmp_path_factory, eef, mj_pose):
    """A LIBERO-like dataset whose `observation.state` holds LeRobot's eef pose and whose `observation.joint_pos`
    holds the joints that pose was made from (the solver's own projection of a random walk, so recovering them
    is exact up to the solver's tolerance)."""
    root = make_libero_like_dataset(tmp_path_factory.mktemp("eef") / "libero_eef")
    q_true = {}

    def joints(col):
        q_walk = col.astype(np.float64)
        rows = mj_pose(np.c_[q_walk, np.zeros((len(col), 2))])
        q_true["arm"] = eef.pose_solver.solve(rows).q
        return q_true["arm"].astype(np.float32)

    rewrite_column(root, "observation.joint_pos", joints)

    def state(col):
        q = np.c_[q_true["arm"].astype(np.float32).astype(np.float64), col[:, 6], col[:, 7]]
        return np.c_[mj_pose(q), col[:, 6:8]].astype(np.float32)

    rewrite_column(root, "observation.state", state)
    return root


def _cli(*args):
    import subprocess

    exe = REPO / ".venv" / "bin" / "lerobot-temporalflow-label"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "lerobot_temporalflow.data.label_cli"]
    return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, timeout=600)


def test_labels_from_the_pose_match_labels_from_the_true_joints(eef_dataset, tmp_path):
    from lerobot_temporalflow.data.labelling import label_dataset

    ref = tmp_path / "ref"
    shutil.copytree(eef_dataset, ref)
    label_dataset(ref, LIBERO_YAML, num_workers=1, progress=False)  # from observation.joint_pos
    root = tmp_path / "pose"
    shutil.copytree(eef_dataset, root)
    res = _cli(root, EEF_YAML, "--num-workers", "1", "--no-progress")
    assert res.returncode == 0, res.stderr
    assert "joints from pose: residual position_mm_p50" in res.stdout and "WARNING" not in res.stdout
    for r in (8, 15):
        fa, ma = (np.load(ref / "temporal_flow" / f"{k}_{r}.npy") for k in ("flow", "mask"))
        fb, mb = (np.load(root / "temporal_flow" / f"{k}_{r}.npy") for k in ("flow", "mask"))
        assert ma.sum() > 300
        iou = (ma & mb).sum() / (ma | mb).sum()
        assert iou > 0.995, iou  # float32 storage of the pose: a patch on the coverage threshold may flip
        both = ma & mb
        assert np.abs(fa[both] - fb[both]).max() * 224 < 0.05  # px on the policy plane


def test_a_frame_the_arm_cannot_reach_stops_the_run_naming_it_or_is_skipped(eef_dataset, tmp_path, capsys):
    from lerobot_temporalflow.data.label_cli import main

    root = tmp_path / "bad"
    shutil.copytree(eef_dataset, root)

    def lift(col):  # episode 1 (frames 30..51), its frame 5: 1 m above where it was, out of the Panda's reach
        col = col.copy()
        col[35, 2] += 1.0
        return col

    rewrite_column(root, "observation.state", lift)
    assert main([str(root), str(EEF_YAML), "--num-workers", "1", "--no-progress"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("lerobot-temporalflow-label: error: ")]
    assert len(err) == 1 and "episode 1, frame 5 (global index 35): position residual" in err[0], err
    assert "--skip-bad-episodes" in err[0]

    assert main([str(root), str(EEF_YAML), "--num-workers", "1", "--no-progress", "--skip-bad-episodes"]) == 0
    assert "skipped 1 episodes (labels all masked): episode 1: episode 1, frame 5" in capsys.readouterr().out
    for r in (8, 15):
        m = np.load(root / "temporal_flow" / f"mask_{r}.npy")
        assert not m[30:52].any() and m[:30].any() and m[52:].any()
    assert json.loads((root / "temporal_flow" / "manifest.json").read_text())["summary"]["nonfinite_frames"] == 22

    # the same through datatrove tasks: the failing frame is named the same way, the skipped episode is reported and
    # the sidecar is the one-process run's
    on_dt = tmp_path / "bad_datatrove"
    shutil.copytree(root, on_dt)
    shutil.rmtree(on_dt / "temporal_flow")
    assert main([str(on_dt), str(EEF_YAML), "--tasks", "2", "--no-progress"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("lerobot-temporalflow-label: error: ")]
    assert len(err) == 1 and "episode 1, frame 5 (global index 35): position residual" in err[0], err
    assert main([str(on_dt), str(EEF_YAML), "--tasks", "2", "--no-progress", "--skip-bad-episodes"]) == 0
    assert "skipped 1 episodes (labels all masked): episode 1: episode 1, frame 5" in capsys.readouterr().out
    for name in ("flow_8.npy", "mask_8.npy", "flow_15.npy", "mask_15.npy"):
        assert np.array_equal(np.load(root / "temporal_flow" / name), np.load(on_dt / "temporal_flow" / name)), name
