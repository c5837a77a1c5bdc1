"""configs/embodiments/aloha_top.yaml against gym-aloha itself: the camera numbers are the model's, the joint mapping
is gym-aloha's (order and gripper normalisation), the rendered silhouette of both arms matches MuJoCo's segmentation
of the frames gym-aloha returns (IoU >= 0.99 over random poses of both arms), and the flow labels match the MuJoCo
reference (flow/mujoco_reference.py) within the oracle tests' thresholds (tests/flow/test_oracle.py)."""

import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gym_aloha")
os.environ.setdefault("MUJOCO_GL", "egl")
from lerobot_temporalflow.sim.aloha import load_triton_before_egl  # noqa: E402

load_triton_before_egl()  # these tests render through EGL in the pytest process; later LeRobot imports load triton

REPO = Path(__file__).resolve().parents[2]
YAML = REPO / "configs" / "embodiments" / "aloha_top.yaml"


@pytest.fixture(scope="module")
def emb():
    from lerobot_temporalflow.data.embodiment import Embodiment

    return Embodiment.load(YAML)


def _random_pose(rng, n):
    """(n, 14) observation.state vectors around gym-aloha's start pose (both arms), grippers anywhere in [0, 1]."""
    from gym_aloha.constants import START_ARM_POSE

    arm = np.asarray(START_ARM_POSE[:6])
    x = np.empty((n, 14))
    for side in (0, 7):
        x[:, side: side + 6] = arm + rng.uniform(-0.5, 0.5, (n, 6)) * [1.2, 0.5, 0.5, 1.5, 0.8, 1.5]
        x[:, side + 6] = rng.uniform(0.0, 1.0, n)
    return x


def _qpos(x):
    """observation.state (14) -> the 16 arm qpos gym-aloha's physics holds (its own gripper un-normalisation)."""
    from gym_aloha.constants import unnormalize_puppet_gripper_position as unnorm

    q = []
    for side in (0, 7):
        g = unnorm(x[side + 6])
        q += [*x[side: side + 6], g, -g]
    return np.asarray(q)


def test_camera_block_is_read_from_gym_aloha_model(emb):
    from lerobot_temporalflow.flow.camera import fovy_intrinsics
    from lerobot_temporalflow.sim.aloha import top_camera_calibration

    cal = top_camera_calibration()
    np.testing.assert_allclose(emb.T_cam_from_base, cal["T_cam_from_base"], atol=1e-12)
    np.testing.assert_allclose(emb.K, fovy_intrinsics(78.0, 640, 480), atol=1e-12)
    assert (emb.width, emb.height, emb.camera_key, emb.image_ops) == (640, 480, "observation.images.top", ())
    # the insertion scene (the other lerobot-eval task) has the same camera
    np.testing.assert_allclose(top_camera_calibration("insertion")["T_cam_from_base"], cal["T_cam_from_base"])


def test_joint_mapping_is_gym_aloha_order_and_gripper_unnormalisation(emb):
    x = _random_pose(np.random.default_rng(0), 5).astype(np.float32)
    feats = {"observation.state": {"dtype": "float32", "shape": (14,), "names": None}}
    q = emb.joint_positions({"observation.state": x}, feats)
    assert emb.robot.joint_names == [f"vx300s_{s}/{j}" for s in ("left", "right") for j in
                                     ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate",
                                      "left_finger", "right_finger")]
    np.testing.assert_allclose(q, np.stack([_qpos(r) for r in x.astype(np.float64)]), atol=1e-6)
    # one link-id space across the two chains: 10 links with geometry per arm
    assert emb.robot.num_links == 20
    assert {n.split("/")[0] for n in emb.robot.link_names} == {"vx300s_left", "vx300s_right"}


def _physics_without_objects():
    """gym-aloha's joint-task physics (the env lerobot-eval steps), the cube moved out of view so that MuJoCo's
    segmentation sees the arms unoccluded."""
    from dm_control import mujoco as dm_mujoco

    from lerobot_temporalflow.sim.aloha import assets_dir

    physics = dm_mujoco.Physics.from_xml_path(str(assets_dir() / "bimanual_viperx_transfer_cube.xml"))
    physics.named.data.qpos["red_box_joint"][:3] = (5.0, 5.0, -5.0)
    return physics


def test_silhouette_matches_mujoco_segmentation_in_lerobot_frame(emb):
    import mujoco

    from lerobot_temporalflow.flow import Camera, ImageTransform
    from lerobot_temporalflow.flow.render import Renderer

    physics = _physics_without_objects()
    m = physics.model.ptr
    arm_geom = np.array([m.body(int(m.geom_bodyid[g])).name.startswith(("vx300s_left", "vx300s_right"))
                         for g in range(m.ngeom)])
    robot = emb.robot
    # our renderer draws a square plane: the 640x480 image sits in rows [80, 560) of a 640 plane (pad, ratio 1)
    cam = Camera(emb.K, 640, 480, emb.T_cam_from_base, ImageTransform(emb.image_ops, size=640))
    renderer = Renderer(robot, 640)
    x = _random_pose(np.random.default_rng(1), 6)
    ious = []
    for row in x:
        physics.data.qpos[:16] = _qpos(row)
        physics.forward()
        # physics.render(camera_id="top") is the call gym-aloha's tasks make for observation["images"]["top"], which
        # LeRobot stores unchanged (canonical_observation): the same call with segmentation is in the stored frame
        seg = physics.render(height=480, width=640, camera_id="top", segmentation=True)
        gid = seg[..., 0]
        theirs = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (gid >= 0) & arm_geom[np.maximum(gid, 0)]
        q = emb.joint_positions({"observation.state": row[None]},
                                {"observation.state": {"shape": (14,), "names": None}})
        mine = renderer.render_camera(cam, robot.fk(q)[0]).link[80:560] >= 0
        ious.append((mine & theirs).sum() / (mine | theirs).sum())
        assert theirs.sum() > 20000  # both arms well in view
    print(f"aloha top silhouette IoU over {len(ious)} poses: min {min(ious):.4f}, mean {np.mean(ious):.4f}")
    assert min(ious) >= 0.99, ious


def test_labels_match_mujoco_oracle_for_both_arms(emb):
    import mujoco

    from lerobot_temporalflow.flow import compute_flow_labels
    from lerobot_temporalflow.flow.mujoco_reference import MujocoOracle
    from lerobot_temporalflow.sim.aloha import assets_dir

    spec = mujoco.MjSpec.from_file(str(assets_dir() / "bimanual_viperx_transfer_cube.xml"))
    spec.delete(spec.body("box"))  # the oracle zeroes qpos; the cube's free joint would get a degenerate quaternion
    spec.worldbody.add_camera(name="oracle_cam", pos=[0, 0, 0], quat=[1, 0, 0, 0], fovy=45)
    m = spec.compile()
    robot = emb.robot
    orc = MujocoOracle(m, robot.link_names, robot.joint_names, "world", visual_group=0)
    # the top camera on the 224 policy plane: the native 640x480 lands on rows [28, 196) with the native focal
    # length scaled by 224/640, i.e. a square render with that focal length
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    top = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "top")
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, d.cam_xmat[top])
    f_plane = emb.K[0, 0] * 224 / 640
    orc.set_camera(d.cam_xpos[top], quat, np.rad2deg(2 * np.arctan(112 / f_plane)))
    cam = emb.camera()
    np.testing.assert_allclose(orc.T_cam_from_base(np.zeros(16)), cam.T_cam_from_base[0] if cam.per_frame else
                               emb.T_cam_from_base, atol=1e-9)
    rng = np.random.default_rng(5)
    feats = {"observation.state": {"shape": (14,), "names": None}}
    xs = _random_pose(rng, 10)
    xt = xs + rng.normal(0, 0.08, xs.shape)  # ~ a 8-15 step interval of a 50 Hz demo
    xt[:, [6, 13]] = np.clip(xt[:, [6, 13]], 0, 1)
    qs, qt = (emb.joint_positions({"observation.state": x}, feats) for x in (xs, xt))
    out = compute_flow_labels(robot, cam, qs, qt)
    agree, dflow, support, both_arms = [], [], 0, 0
    for i in range(len(qs)):
        ref_flow, ref_mask, ref_cnt = orc.labels(qs[i], qt[i], content_rows=(28, 196))
        agree.append(out.mask[i] == ref_mask)
        both = out.mask[i] & ref_mask
        dflow.append(np.abs(out.flow[i][both] - ref_flow[both]).ravel() * 224)
        support += ref_cnt.sum()
        # the left arm is imaged on the left half of the plane, the right arm on the right: both carry labels
        both_arms += bool(out.mask[i][:, :7].any() and out.mask[i][:, 9:].any())
    agree, dflow = np.concatenate(agree).mean(), np.concatenate(dflow)
    print(f"aloha top vs MuJoCo oracle: mask agreement {agree:.4%}, |dflow| mean {dflow.mean():.5f} px, "
          f"p99 {np.percentile(dflow, 99):.4f} px over {len(dflow)} patches, {support} oracle pixels")
    assert both_arms == len(qs)
    assert len(dflow) > 300
    assert agree >= 0.99, agree
    assert dflow.mean() <= 0.05, dflow.mean()
    assert np.percentile(dflow, 99) <= 1.0, np.percentile(dflow, 99)


def test_base_body_list_must_share_a_parent_and_be_names(tmp_path):
    from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError
    from lerobot_temporalflow.flow.robot import RobotModel
    from lerobot_temporalflow.sim.aloha import assets_dir

    xml = assets_dir() / "bimanual_viperx_transfer_cube.xml"
    with pytest.raises(ValueError, match=r"base bodies must share one parent body, got parents "
                                         r"\{'vx300s_left': 'world', 'vx300s_right/shoulder_link': 'vx300s_right'\}"):
        RobotModel.from_mjcf(xml, base_body=["vx300s_left", "vx300s_right/shoulder_link"], visual_groups=(0,))
    text = YAML.read_text().replace("base_body: [vx300s_left, vx300s_right]", "base_body: [vx300s_left, 3]")
    bad = tmp_path / "aloha_bad.yaml"
    bad.write_text(text)
    with pytest.raises(EmbodimentError) as e:
        Embodiment.load(bad)
    assert str(e.value) == (f"{bad}: field `robot.base_body`: expected a body name or a list of body names, "
                            f"got ['vx300s_left', 3]")


def _run(args, timeout=300):
    import subprocess
    import sys

    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)
    assert res.returncode == 0, (res.stdout + res.stderr)[-3000:]
    return res.stdout


def test_calibration_command_prints_the_yaml_camera_block():
    out = _run(["-m", "lerobot_temporalflow.sim.aloha", "calibration"])
    text = YAML.read_text()
    assert out.startswith("camera:\n  key: observation.images.top\n")
    assert out in text  # the shipped block is this command's output, verbatim


def test_scripted_success_benchmark_runs_both_tasks():
    """benchmarks/aloha_scripted_success.py (README) on one seed: the scripted run and its joint replay succeed on
    both tasks (the 20-seed figures are in the script's docstring)."""
    out = _run(["benchmarks/aloha_scripted_success.py", "--seeds", "1"])
    assert "| transfer_cube | 1/1 | 1/1 |" in out and "| insertion | 1/1 | 1/1 |" in out, out
