import numpy as np
import pytest
import yaml
from data_fixtures import LIBERO_YAML

from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError
from lerobot_temporalflow.data.label_store import LabelStore
from lerobot_temporalflow.data.labelling import label_dataset


def _emb(tmp_path, edit):
    raw = yaml.safe_load(LIBERO_YAML.read_text())
    edit(raw)
    p = tmp_path / "emb.yaml"
    p.write_text(yaml.safe_dump(raw))
    return Embodiment.load(p)


def test_gripper_width_maps_to_two_finger_joints_and_names_resolve(tmp_path):
    def edit(r):
        r["joints"]["gripper0_finger_joint1"] = {"key": "observation.gripper", "name": "width", "scale": 0.5}
        r["joints"]["gripper0_finger_joint2"] = {"key": "observation.gripper", "index": 0, "scale": -0.5, "offset": 0.001}

    emb = _emb(tmp_path, edit)
    feats = {"observation.gripper": {"dtype": "float32", "shape": [1], "names": ["width"]}}
    cols = {"observation.joint_pos": np.arange(14.0).reshape(2, 7), "observation.gripper": np.array([[0.06], [0.02]])}
    q = emb.joint_positions(cols, feats)
    assert q.shape == (2, 9)
    np.testing.assert_array_equal(q[:, :7], cols["observation.joint_pos"])
    np.testing.assert_array_equal(q[:, 7], [0.03, 0.01])
    np.testing.assert_array_equal(q[:, 8], [-0.03 + 0.001, -0.01 + 0.001])


def test_unknown_feature_name_is_refused(tmp_path):
    emb = _emb(tmp_path, lambda r: r["joints"].__setitem__("gripper0_finger_joint1",
                                                           {"key": "observation.state", "name": "finger"}))
    feats = {"observation.images.image": {"dtype": "image", "shape": [256, 256, 3], "names": ["height", "width", "c"]},
             "observation.state": {"dtype": "float32", "shape": [8], "names": ["x", "y"]},
             "observation.joint_pos": {"dtype": "float32", "shape": [7], "names": None}}
    with pytest.raises(EmbodimentError, match=r"`joints.gripper0_finger_joint1.name`: 'finger' is not among"):
        emb.check_dataset_features(feats, "ds")


def test_camera_resolution_must_match_the_stored_frames(tmp_path):
    emb = _emb(tmp_path, lambda r: r["camera"].update(width=320, height=240))
    feats = {"observation.images.image": {"dtype": "video", "shape": [256, 256, 3], "names": ["height", "width", "channels"]}}
    with pytest.raises(EmbodimentError, match=r"320x240, but ds stores observation.images.image at 256x256"):
        emb.check_dataset_features(feats, "ds")


def test_per_frame_extrinsics_column_equals_the_static_camera(labelled_reference, dataset_copy, tmp_path):
    raw = yaml.safe_load(LIBERO_YAML.read_text())
    raw["camera"].pop("T_cam_from_base")
    raw["camera"]["extrinsics_key"] = "labels.T_agentview_from_base"
    p = tmp_path / "moving.yaml"
    p.write_text(yaml.safe_dump(raw))
    label_dataset(dataset_copy, p, num_workers=1, progress=False)
    got = LabelStore.open(dataset_copy).arrays()
    ref = LabelStore.open(labelled_reference[0]).arrays()
    # the column holds the float32-rounded static pose: the same view to < 1e-7 rad, so the masks agree
    assert np.mean(np.asarray(got["mask_8"]) == np.asarray(ref["mask_8"])) > 0.999
    both = np.asarray(got["mask_8"]) & np.asarray(ref["mask_8"])
    d = np.abs(np.asarray(got["flow_8"])[both] - np.asarray(ref["flow_8"])[both]) * 224
    assert d.mean() < 1e-3 and d.max() < 0.1  # at most a silhouette pixel or two differs
    assert LabelStore.open(dataset_copy).manifest["source_keys"][-1] == "labels.T_agentview_from_base"


def test_shipped_urdf_embodiment_sees_its_arm():
    from data_fixtures import REPO

    from lerobot_temporalflow.flow import compute_flow_labels

    emb = Embodiment.load(REPO / "configs" / "embodiments" / "so101_front.yaml")
    assert emb.robot.joint_names == ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
    q = np.zeros((1, 6))
    out = compute_flow_labels(emb.robot, emb.camera(), q, q + 0.05)
    assert out.mask.sum() >= 10 and np.abs(out.flow[out.mask]).max() > 0
