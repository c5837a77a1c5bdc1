"""Labels vs an independent MuJoCo reference (issue #3 "Correctness"): patch masks agree on >= 99 % of patches, mean
|dflow| <= 0.05 px and p99 <= 1 px on the 224 plane, for the LIBERO Panda MJCF and the SO-101 URDF, random joint pairs
and camera poses, a non-square camera (pad) and the image ops (180° rotation, LIBERO's mirror)."""

import numpy as np
import pytest
from flow_fixtures import PANDA_HOME, so101_urdf
from lerobot_temporalflow.flow.mujoco_reference import MujocoOracle, compile_with_camera, look_at_mj, urdf_for_mujoco

from lerobot_temporalflow.flow import Camera, ImageTransform, compute_flow_labels
from lerobot_temporalflow.flow.robot import robosuite_robot_xml

PAIRS = 6  # per case; x 4 cases x 2 robots -> 48 random pairs, ~12k patches


def _panda_case(robot, rng):
    m = compile_with_camera(robosuite_robot_xml())
    orc = MujocoOracle(m, robot.link_names, robot.joint_names, "robot0_base")

    def sample():
        ang = rng.uniform(-np.pi, np.pi)
        eye = [1.4 * np.cos(ang), 1.4 * np.sin(ang), rng.uniform(0.4, 1.3)]
        qs = PANDA_HOME + rng.normal(0, 0.3, 9)
        qs[7:] = rng.uniform(0, 0.04) * np.array([1, -1])
        qt = qs + rng.normal(0, 0.08, 9)  # ~ a 8-15 step LIBERO interval
        qt[7:] = rng.uniform(0, 0.04) * np.array([1, -1])
        return eye, [0.3, 0.0, 0.5], qs, qt

    return orc, sample


def _so101_case(robot, rng):
    path = so101_urdf()
    m = compile_with_camera(urdf_for_mujoco(path.read_text(), str(path.parent)))
    orc = MujocoOracle(m, robot.link_names, robot.joint_names, "base_link")

    def sample():
        ang = rng.uniform(-np.pi, np.pi)
        eye = [0.45 * np.cos(ang), 0.45 * np.sin(ang), rng.uniform(0.15, 0.45)]
        qs = rng.uniform(-0.8, 0.8, 6)
        qt = qs + rng.normal(0, 0.1, 6)
        return eye, [0.1, 0.0, 0.12], qs, qt

    return orc, sample


# (native width, height, op): the MuJoCo oracle renders the 224 plane directly; a centred 320x240 camera lands on
# rows [28, 196) of it (resize ratio 0.7, pad 28) and the op is applied to the oracle's arrays
CASES = [
    (224, 224, None),
    (320, 240, None),
    (256, 256, "rot180"),
    (320, 240, "flip_h"),
]


@pytest.mark.slow
@pytest.mark.parametrize("which", ["panda_mjcf", "so101_urdf"])
def test_labels_match_mujoco_oracle(which, panda, so101):
    rng = np.random.default_rng(7)
    robot = panda if which == "panda_mjcf" else so101
    orc, sample = (_panda_case if which == "panda_mjcf" else _so101_case)(robot, rng)
    agree, dflow, support = [], [], 0
    for W, H, op in CASES:
        for _ in range(PAIRS):
            eye, target, qs, qt = sample()
            fovy = rng.uniform(40, 60)
            orc.set_camera(eye, look_at_mj(eye, target), fovy)
            f_plane = 112 / np.tan(np.deg2rad(fovy) / 2)
            f = f_plane * W / 224 if W / 224 >= H / 224 else f_plane * H / 224  # native focal of the same view
            K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
            cam = Camera(K, W, H, orc.T_cam_from_base(qs), ImageTransform((op,) if op else ()))
            pad = (224 - int(H / (max(W, H) / 224))) // 2
            ref_flow, ref_mask, ref_cnt = orc.labels(qs, qt, op=op, content_rows=(pad, 224 - pad))
            out = compute_flow_labels(robot, cam, qs[None], qt[None])
            agree.append(out.mask[0] == ref_mask)
            both = out.mask[0] & ref_mask
            dflow.append(np.abs(out.flow[0][both] - ref_flow[both]).ravel() * 224)
            support += ref_cnt.sum()
            if pad:
                assert not out.mask[0][: pad // 14].any()  # pad rows hold no label
    agree = np.concatenate(agree).mean()
    dflow = np.concatenate(dflow)
    print(f"{which}: mask agreement {agree:.4%}, |dflow| mean {dflow.mean():.5f} px, p99 {np.percentile(dflow, 99):.4f} "
          f"px, max {dflow.max():.3f} px over {len(dflow)} patches valid in both, {support} oracle pixels")
    assert support > 20000, "cameras must actually see the robot for this test to mean anything"
    assert len(dflow) > 500
    assert agree >= 0.99, agree
    assert dflow.mean() <= 0.05, dflow.mean()
    assert np.percentile(dflow, 99) <= 1.0, np.percentile(dflow, 99)


@pytest.mark.slow
def test_moving_camera_matches_mujoco_oracle(panda):
    """Per-frame extrinsics (a head/wrist-like camera): the target render and projection use the camera at t."""
    rng = np.random.default_rng(3)
    orc, sample = _panda_case(panda, rng)
    agree, dflow = [], []
    for _ in range(PAIRS):
        eye, target, qs, qt = sample()
        eye_t = np.asarray(eye) + rng.normal(0, 0.05, 3)
        target_t = np.asarray(target) + rng.normal(0, 0.03, 3)
        f = 112 / np.tan(np.deg2rad(45) / 2)
        K = np.array([[f, 0, 112], [0, f, 112], [0, 0, 1]])
        orc.set_camera(eye, look_at_mj(eye, target), 45)
        fs = orc.frame(qs)
        cam_s = Camera(K, 224, 224, orc.T_cam_from_base(qs))
        orc.set_camera(eye_t, look_at_mj(eye_t, target_t), 45)
        ft = orc.frame(qt)
        cam_t = Camera(K, 224, 224, orc.T_cam_from_base(qt))
        ref_flow, ref_mask, _ = orc.pool(*orc.pixel_flow_frames(fs, ft))
        out = compute_flow_labels(panda, cam_s, qs[None], qt[None], cam_tgt=cam_t)
        agree.append(out.mask[0] == ref_mask)
        both = out.mask[0] & ref_mask
        dflow.append(np.abs(out.flow[0][both] - ref_flow[both]).ravel() * 224)
    agree, dflow = np.concatenate(agree).mean(), np.concatenate(dflow)
    print(f"moving camera: mask agreement {agree:.4%}, |dflow| mean {dflow.mean():.5f} px, "
          f"p99 {np.percentile(dflow, 99):.4f} px over {len(dflow)} patches")
    assert len(dflow) > 100 and agree >= 0.99
    assert dflow.mean() <= 0.05 and np.percentile(dflow, 99) <= 1.0
