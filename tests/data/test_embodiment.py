import numpy as np
import pytest
import yaml
from lerobot_temporalflow.data.synthetic import LIBERO_YAML

from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError
from lerobot_temporalflow.data.label_store import LabelStore
from lerobot_temporalflow.data.labelling import label_dataset
from lerobot_temporalflow.data.scenes import load_embodiment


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


def _load_edited(tmp_path, edit):
    raw = yaml.safe_load(LIBERO_YAML.read_text())
    edit(raw)
    p = tmp_path / "emb.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


@pytest.mark.parametrize(
    "edit,field,allowed",
    [
        # `image_op` (typo of image_ops) used to label LIBERO without the flip, i.e. mirrored, without a word
        (lambda r: r["camera"].update(image_op=r["camera"].pop("image_ops")), "camera.image_op",
         "key, width, height, K, fovy_deg, T_cam_from_base, extrinsics_key, image_ops"),
        (lambda r: r["robot"].update(visual_group=[1]), "robot.visual_group",
         "urdf, package_dirs, mjcf, base_body, visual_groups, robosuite"),
        # a typo of the only source key used to read "needs exactly one of (urdf, mjcf, robosuite)", naming nothing
        (lambda r: r.update(robot={"urdff": "arm.urdf"}), "robot.urdff",
         "urdf, package_dirs, mjcf, base_body, visual_groups, robosuite"),
        (lambda r: r["robot"]["robosuite"].update(gripperr="PandaGripper"), "robot.robosuite.gripperr",
         "robot, gripper, idn"),
        (lambda r: r["joints"]["robot0_joint1"].update(sclae=2.0), "joints.robot0_joint1.sclae",
         "key, index, name, scale, offset, value"),
        (lambda r: r["labels"].update(min_coverag=0.2), "labels.min_coverag", "max_residual_m, min_coverage, cull"),
        (lambda r: r.update(camera_key="x"), "camera_key", "name, robot, joints, joints_from_pose, camera, labels, notes"),
    ],
)
def test_unknown_keys_are_refused_in_every_section(tmp_path, edit, field, allowed):
    p = _load_edited(tmp_path, edit)
    with pytest.raises(EmbodimentError) as e:
        Embodiment.load(p)
    assert str(e.value) == f"{p}: field `{field}`: unknown field; allowed: {allowed}"


def test_robot_fields_of_another_source_and_ignored_joint_fields_are_refused(tmp_path):
    p = _load_edited(tmp_path, lambda r: r["robot"].update(base_body="robot0_base"))
    with pytest.raises(EmbodimentError, match=r"field `robot.base_body`: not used by a `robosuite` robot; allowed "
                                              r"with `robosuite`: robosuite$"):
        Embodiment.load(p)
    p = _load_edited(tmp_path, lambda r: r["joints"].__setitem__("robot0_joint1", {"value": 0.0, "scale": 2.0}))
    with pytest.raises(EmbodimentError, match=r"field `joints.robot0_joint1.scale`: a constant `value` takes no other"):
        Embodiment.load(p)


@pytest.mark.parametrize(
    "edit,field,shown",
    [
        (lambda r: r["joints"]["robot0_joint1"].update(scale="abc"), "joints.robot0_joint1.scale", "'abc'"),
        (lambda r: r["joints"]["robot0_joint2"].update(offset="abc"), "joints.robot0_joint2.offset", "'abc'"),
        (lambda r: r["joints"]["robot0_joint3"].update(index="abc"), "joints.robot0_joint3.index", "'abc'"),
        (lambda r: r["joints"].__setitem__("robot0_joint4", {"value": "abc"}), "joints.robot0_joint4.value", "'abc'"),
        (lambda r: r["camera"].update(fovy_deg="abc"), "camera.fovy_deg", "'abc'"),
        (lambda r: r["labels"].update(max_residual_m="abc"), "labels.max_residual_m", "'abc'"),
        (lambda r: r["joints"]["robot0_joint1"].update(scale=True), "joints.robot0_joint1.scale", "True"),
    ],
)
def test_non_numbers_name_the_file_and_field(tmp_path, edit, field, shown):
    p = _load_edited(tmp_path, edit)
    with pytest.raises(EmbodimentError) as e:
        Embodiment.load(p)
    assert str(e.value).startswith(f"{p}: field `{field}`: expected ") and shown in str(e.value)
    assert "could not convert" not in str(e.value)


def test_non_number_matrices_name_the_file_and_field(tmp_path):
    def edit(r):
        r["camera"].pop("fovy_deg")
        r["camera"]["K"] = [[300, 0, 128], [0, "abc", 128], [0, 0, 1]]

    p = _load_edited(tmp_path, edit)
    with pytest.raises(EmbodimentError, match=rf"^{p}: field `camera.K`: expected a matrix of numbers"):
        Embodiment.load(p)
    p = _load_edited(tmp_path, lambda r: r["camera"]["T_cam_from_base"][1].__setitem__(2, "abc"))
    with pytest.raises(EmbodimentError, match=rf"^{p}: field `camera.T_cam_from_base`: expected a matrix of numbers"):
        Embodiment.load(p)


def test_every_shipped_embodiment_and_the_generators_use_known_keys(tmp_path):
    from data_fixtures import REPO

    from lerobot_temporalflow.sim import libero, so101

    files = sorted((REPO / "configs" / "embodiments").glob("*.yaml"))
    assert len(files) >= 7
    for f in files:
        load_embodiment(f)
    names = [f"robot0_joint{i}" for i in range(1, 8)] + ["gripper0_finger_joint1", "gripper0_finger_joint2"]
    calib = {"cameras": {"agentview": {"K": np.array([[309.0, 0, 128], [0, 309.0, 128], [0, 0, 1]]), "fovy_deg": 45.0,
                                       "T_cam_from_base": np.eye(4)}},
             "T_world_base": np.eye(4), "joint_names": names, "base_body": "robot0_base"}
    (tmp_path / "libero.yaml").write_text(libero.embodiment_yaml(calib))
    assert Embodiment.load(tmp_path / "libero.yaml").image_ops == ("flip_h",)
    (tmp_path / "so101.yaml").write_text(
        so101.embodiment_yaml_text({"width": 128, "height": 128, "fovy_deg": 45.0, "T_cam_from_base": np.eye(4)}))
    assert Embodiment.load(tmp_path / "so101.yaml").camera_key == "observation.images.front"



def test_dump_embodiment_writes_numbers_one_way_and_reads_back_what_it_was_given():
    from lerobot_temporalflow.data.embodiment import dump_embodiment, yaml_number

    # 12 significant digits, integers without a point, no negative zero, a point before an exponent (PyYAML reads
    # `1e-05` as a string)
    assert [yaml_number(v) for v in (45.0, -0.0, 0.1, 1e-5, 2.34600250264e-17, 128, np.float32(0.5))] == [
        "45", "0", "0.1", "1.0e-05", "2.34600250264e-17", "128", "0.5"]
    assert yaml.safe_load(yaml_number(1e-5)) == 1e-5
    with pytest.raises(ValueError, match="not a finite number"):
        yaml_number(float("nan"))
    T = np.array([[1.0, -0.0, 0, 0.1234567890123456], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    entries = {"name": "toy", "robot": {"urdf": "pkg://some_pkg/robot.urdf"},
               "joints": {"a/b": {"key": "observation.state", "index": 0}, "c": {"value": -1e-7}},
               "camera": {"key": "observation.images.top", "width": 64, "height": 48, "fovy_deg": 60.0,
                          "T_cam_from_base": T, "image_ops": []},
               "labels": {"cull": True, "note": "a: b", "other": "true", "none": None}}
    text = dump_embodiment(entries, header="line one\nline two", comments={"joints": "why", "camera.width": "px"},
                           trailing={"joints.c": "held", "camera.image_ops": "as rendered"})
    assert text.splitlines()[:4] == ["# line one", "# line two", "name: toy", ""]
    assert "# why\njoints:\n  a/b: {key: observation.state, index: 0}\n  c: {value: -1.0e-07}   # held\n" in text
    assert "  # px\n  width: 64\n" in text and "  image_ops: []   # as rendered\n" in text
    assert "  T_cam_from_base:\n    - [1, 0, 0, 0.123456789012]\n    - [0, 1, 0, 0]\n" in text
    back = yaml.safe_load(text)
    assert back["labels"] == {"cull": True, "note": "a: b", "other": "true", "none": None}  # quoted where needed
    np.testing.assert_allclose(back["camera"]["T_cam_from_base"], T, rtol=5e-12, atol=0)  # half a 12th digit
    assert back["joints"]["c"] == {"value": -1e-7} and back["robot"]["urdf"] == "pkg://some_pkg/robot.urdf"
