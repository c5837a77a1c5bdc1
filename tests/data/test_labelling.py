import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from data_fixtures import EPISODE_LENGTHS, LIBERO_YAML, REPO, rewrite_column

from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError
from lerobot_temporalflow.data.label_store import LabelStore, read_columns
from lerobot_temporalflow.data.labelling import label_dataset, merge_parts
from lerobot_temporalflow.flow import label_sequence


def _arrays(root):
    return {k: np.array(v) for k, v in LabelStore.open(root).arrays().items()}


def test_labels_every_frame_as_the_library_does_per_episode(labelled_reference):
    root, summary = labelled_reference
    store = LabelStore.open(root)
    arr = store.arrays()
    n = sum(EPISODE_LENGTHS)
    assert store.num_frames == n and store.intervals == (8, 15)
    assert arr["flow_8"].shape == (n, 16, 16, 2) and arr["flow_8"].dtype == np.float32
    assert arr["mask_15"].shape == (n, 16, 16) and arr["mask_15"].dtype == np.bool_
    emb = Embodiment.load(LIBERO_YAML)
    cols = read_columns(root, emb.source_keys())
    start = 0
    for length in EPISODE_LENGTHS:
        sl = slice(start, start + length)
        q = emb.joint_positions({k: cols[k][sl] for k in emb.source_keys()}, {})
        ref = label_sequence(emb.robot, emb.camera(), q, (8, 15))
        for r in (8, 15):
            assert np.array_equal(arr[f"flow_{r}"][sl], ref[r].flow)  # the sidecar is the library's output, bitwise
            assert np.array_equal(arr[f"mask_{r}"][sl], ref[r].mask)
            assert np.array_equal(arr[f"count_{r}"][sl], ref[r].count)
            assert not arr[f"mask_{r}"][sl][:r].any()  # t - rho before the episode start
            assert arr[f"mask_{r}"][sl][r:].any()  # the arm is in view of agentview
        start += length
    m = store.manifest
    assert m["embodiment"]["name"] == "libero_panda_agentview" and len(m["dataset_fingerprint"]) == 64
    assert m["params"] == {"max_residual_m": 0.005, "min_coverage": 0.1, "patch": 14, "cull": True}
    assert summary.frames == n and summary.labelled_episodes == 3 and summary.nonfinite_frames == 0
    assert not (root / "temporal_flow" / "parts").exists()


def test_rerun_is_a_noop_and_overwrite_relabels(labelled_reference, dataset_copy):
    label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False)
    mf = dataset_copy / "temporal_flow" / "manifest.json"
    before = mf.stat().st_mtime_ns
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False)
    assert s.labelled_episodes == 0 and mf.stat().st_mtime_ns == before
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=2, overwrite=True, progress=False)
    assert s.labelled_episodes == 3
    ref = _arrays(labelled_reference[0])
    got = _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)  # 2 processes == 1 process, bitwise


def test_shards_then_merge_equal_a_single_run(labelled_reference, dataset_copy):
    for i in range(2):
        s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, num_shards=2, shard_index=i, progress=False)
        assert s.store is None
    assert not (dataset_copy / "temporal_flow" / "manifest.json").exists()
    merge_parts(dataset_copy, embodiment_yaml=LIBERO_YAML)
    ref, got = _arrays(labelled_reference[0]), _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)


def test_merge_refuses_missing_shards(dataset_copy):
    label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, num_shards=2, shard_index=0, progress=False)
    with pytest.raises(FileNotFoundError, match=r"1 episode parts missing .* \(first: episode 1\)"):
        merge_parts(dataset_copy, embodiment_yaml=LIBERO_YAML)


@pytest.mark.slow
def test_sigkill_then_rerun_resumes_bit_identical(labelled_reference, dataset_copy):
    cmd = [sys.executable, "-m", "lerobot_temporalflow.data.label_cli", str(dataset_copy), str(LIBERO_YAML),
           "--num-workers", "1", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parts = dataset_copy / "temporal_flow" / "parts"
    deadline = time.time() + 120
    while time.time() < deadline and not (parts.exists() and any(parts.glob("episode_*.npz"))):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in parts.glob("episode_*.npz"))
    assert len(done) >= 1, done  # killed after at least one episode (usually mid-run)
    assert not (dataset_copy / "temporal_flow" / "manifest.json").exists()
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False)
    assert s.labelled_episodes == 3 - len(done)
    ref, got = _arrays(labelled_reference[0]), _arrays(dataset_copy)
    assert all(np.array_equal(ref[k], got[k]) for k in ref)


def test_nonfinite_joint_state_invalidates_its_frames_and_is_counted(dataset_copy):
    def poison(c):
        c[40, 2] = np.nan  # episode 1 (frames 30..51), local frame 10
        return c

    rewrite_column(dataset_copy, "observation.joint_pos", poison)
    s = label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False)
    assert s.nonfinite_frames == 1
    a = _arrays(dataset_copy)
    assert not a["mask_8"][40].any() and not a["mask_8"][48].any()  # target 40, and source 40 of t = 48
    assert a["mask_8"][47].any() and a["mask_8"][49].any()


def _yaml_with(tmp_path, edit):
    raw = yaml.safe_load(LIBERO_YAML.read_text())
    edit(raw)
    p = tmp_path / "emb.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def test_camera_key_absent_from_dataset(dataset_copy, tmp_path):
    p = _yaml_with(tmp_path, lambda r: r["camera"].update(key="observation.images.wrist"))
    with pytest.raises(EmbodimentError, match=r"emb.yaml: field `camera.key`: 'observation.images.wrist' is not a "
                                              r"feature of .*; cameras there: \['observation.images.image'\]"):
        label_dataset(dataset_copy, p, num_workers=1, progress=False)
    assert not (dataset_copy / "temporal_flow").exists()  # nothing half-written


def test_mapping_names_a_joint_the_robot_lacks(dataset_copy, tmp_path):
    p = _yaml_with(tmp_path, lambda r: r["joints"].update(robot0_joint8={"key": "observation.joint_pos", "index": 6}))
    with pytest.raises(EmbodimentError, match=r"field `joints.robot0_joint8`: the robot .* has no joint 'robot0_joint8'"):
        label_dataset(dataset_copy, p, num_workers=1, progress=False)


def test_unmapped_robot_joint_is_a_dof_mismatch(dataset_copy, tmp_path):
    p = _yaml_with(tmp_path, lambda r: r["joints"].pop("gripper0_finger_joint2"))
    with pytest.raises(EmbodimentError, match=r"robot joints \['gripper0_finger_joint2'\] are not mapped"):
        label_dataset(dataset_copy, p, num_workers=1, progress=False)


def test_column_index_out_of_range(dataset_copy, tmp_path):
    p = _yaml_with(tmp_path, lambda r: r["joints"]["robot0_joint7"].update(index=7))
    with pytest.raises(EmbodimentError, match=r"`joints.robot0_joint7.index`: 7 is out of range for "
                                              r"observation.joint_pos of size 7"):
        label_dataset(dataset_copy, p, num_workers=1, progress=False)


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda r: r["camera"].update(fovy_deg=-3), r"field `camera.fovy_deg`: must be in \(0, 180\)"),
        (lambda r: (r["camera"].pop("fovy_deg"), r["camera"].update(K=[[-1, 0, 1], [0, 1, 1], [0, 0, 1]])),
         r"field `camera.K`: focal lengths must be positive"),
        (lambda r: r["camera"]["T_cam_from_base"][0].__setitem__(0, 2.0),
         r"field `camera.T_cam_from_base`: rotation at frame 0 is not a proper rotation"),
        (lambda r: r["camera"].update(image_ops=["spin"]), r"field `camera.image_ops`: unknown op 'spin'"),
        (lambda r: r.update(robot={"urdf": "nope.urdf"}), r"URDF .*nope.urdf does not exist"),
    ],
)
def test_bad_embodiment_fields_are_named(tmp_path, edit, match):
    p = _yaml_with(tmp_path, edit)
    with pytest.raises((EmbodimentError, FileNotFoundError), match=match):
        Embodiment.load(p).robot


def test_episode_shorter_than_rho_is_refused_unless_allowed(tmp_path):
    from data_fixtures import make_libero_like_dataset

    root = make_libero_like_dataset(tmp_path / "short", lengths=(20, 12))
    with pytest.raises(ValueError, match=r"episode 1 has 12 frames, not more than rho=15"):
        label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    assert not (root / "temporal_flow").exists()
    label_dataset(root, LIBERO_YAML, num_workers=1, progress=False, allow_short_episodes=True)
    a = _arrays(root)
    assert not a["mask_15"][20:].any() and a["mask_8"][28:].any()


def test_cli_reports_errors_in_one_line(dataset_copy, tmp_path, capsys):
    from lerobot_temporalflow.data.label_cli import main

    p = _yaml_with(tmp_path, lambda r: r["camera"].update(key="observation.images.wrist"))
    assert main([str(dataset_copy), str(p), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "field `camera.key`" in err[0]
    assert main([str(dataset_copy), str(LIBERO_YAML), "--no-progress", "--num-workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "78 frames in 3 episodes" in out and "frames/s" in out
    assert json.loads((dataset_copy / "temporal_flow" / "manifest.json").read_text())["total_frames"] == 78
