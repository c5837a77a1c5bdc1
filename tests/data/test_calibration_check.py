"""lerobot-temporalflow-check (data/calibration_check.py), issue 15 §3, on a dataset whose frames show the robot
rendered with a known calibration over a static textured background (what a static camera records)."""

import subprocess
import sys

import numpy as np
import pytest
import yaml
from data_fixtures import REPO

CHECK_CLI = REPO / ".venv" / "bin" / "lerobot-temporalflow-check"


def _cli(*args):
    exe = [str(CHECK_CLI)] if CHECK_CLI.exists() else [sys.executable, "-m", "lerobot_temporalflow.data.calibration_check"]
    return subprocess.run([*exe, *map(str, args)], capture_output=True, text=True, timeout=600)


SO101_YAML = REPO / "configs" / "embodiments" / "so101_front.yaml"
SO101_HOME = np.array([0.0, -1.2, 1.2, 0.9, 0.0, 0.3])
NAMES = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]


@pytest.fixture(scope="module")
def rendered_dataset(tmp_path_factory):
    """2 episodes x 20 frames, 128x128: the SO-101 front calibration, the arm moving, links shaded apart."""
    import cv2
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.data.calibration_check import camera_with
    from lerobot_temporalflow.data.embodiment import Embodiment
    from lerobot_temporalflow.flow.render import Renderer

    emb = Embodiment.load(SO101_YAML)
    cam = camera_with(emb, emb.T_cam_from_base, size=128)  # the stored frame itself (128 = native)
    ren = Renderer(emb.robot, 128)
    rng = np.random.default_rng(0)
    bg = cv2.GaussianBlur(rng.uniform(0, 255, (128, 128)).astype(np.float32), (0, 0), 4)
    bg = ((bg - bg.min()) / (bg.max() - bg.min()) * 120 + 60).astype(np.uint8)
    shade = rng.uniform(150, 250, emb.robot.num_links)
    root = tmp_path_factory.mktemp("check") / "rendered"
    features = {
        "observation.images.front": {"dtype": "image", "shape": (128, 128, 3), "names": ["height", "width", "channels"]},
        "labels.joint_pos": {"dtype": "float32", "shape": (6,), "names": NAMES},
    }
    ds = LeRobotDataset.create(repo_id="local/rendered", fps=10, features=features, root=root, use_videos=False)
    masks = []  # what a simulation recorder stores: the robot's pixels of every frame
    for ep in range(2):
        q = SO101_HOME + np.cumsum(rng.normal(0, 0.08, (20, 6)), 0)
        for t in range(20):
            link = ren.render_camera(cam, emb.robot.fk(q[t][None])[0]).link
            masks.append(link >= 0)
            img = bg.copy()
            img[link >= 0] = shade[link[link >= 0]].astype(np.uint8)
            ds.add_frame({"observation.images.front": np.repeat(img[..., None], 3, -1),
                          "labels.joint_pos": q[t].astype(np.float32), "task": "move"})
        ds.save_episode()
    ds.finalize()
    from lerobot_temporalflow.data.sim_masks import write_robot_masks

    write_robot_masks(root, "observation.images.front", np.arange(len(masks)), np.stack(masks))
    return root


def _perturbed_yaml(tmp_path, x):
    from lerobot_temporalflow.data.calibration_check import perturb

    raw = yaml.safe_load(SO101_YAML.read_text())
    raw["camera"]["T_cam_from_base"] = perturb(np.asarray(raw["camera"]["T_cam_from_base"], float), np.asarray(x)).tolist()
    p = tmp_path / "perturbed.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def test_check_scores_the_true_calibration_and_writes_the_picture(rendered_dataset, tmp_path):
    import cv2

    res = _cli(rendered_dataset, SO101_YAML, "--frames", "3", "--out", tmp_path / "out")
    assert res.returncode == 0, res.stderr
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("alignment score"))
    score = float(line.split()[2])
    assert score > 0.6 and "WARNING: alignment" not in res.stderr, res.stdout + res.stderr
    png = cv2.imread(str(tmp_path / "out" / "check_so101_front.png"))
    assert png.shape == (2 * (256 + 18), 4 * 256, 3)  # 6 tiles of the 256 check plane, 4 per row


def test_a_perturbed_calibration_scores_lower_and_warns_when_far_off(rendered_dataset, tmp_path, capsys):
    from lerobot_temporalflow.data.calibration_check import Scorer, camera_with, load_samples, perturb
    from lerobot_temporalflow.data.embodiment import Embodiment

    emb = Embodiment.load(SO101_YAML)
    scorer = Scorer(emb, load_samples(rendered_dataset, emb, frames=3))
    true = scorer.score(camera_with(emb, emb.T_cam_from_base))
    for x in ([0.03, 0, 0, 0, 0, 0], [0, 0, 0, 0.02, 0, 0], [0, 0.02, 0, 0, 0.01, 0.01]):
        assert scorer.score(camera_with(emb, perturb(emb.T_cam_from_base, np.array(x)))) < true - 0.02
    from lerobot_temporalflow.data.calibration_check import main

    assert main([str(rendered_dataset), str(_perturbed_yaml(tmp_path, [0.3, 0, 0, 0.1, 0, 0])), "--frames", "2",
                 "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "WARNING: alignment score" in err and "image_ops" in err


def test_refine_raises_the_score_and_writes_the_yaml_under_out_not_beside_the_original(rendered_dataset, tmp_path):
    """--refine with --out writes its fit there and nothing beside the input (a shipped file's folder stays as it
    is), with the input's relative robot path made absolute; the fit scores higher than the guess. (How close it
    gets to the true camera is measured in benchmarks/calibration_check_sim.py: not to 5 mm on 128-px frames.)"""
    import os

    from lerobot_temporalflow.data.embodiment import Embodiment

    shipped = tmp_path / "configs"  # stands in for configs/embodiments/
    shipped.mkdir()
    bad = _perturbed_yaml(tmp_path, [0.02, -0.03, 0.01, 0.015, -0.02, 0.01]).rename(shipped / "perturbed.yaml")
    raw = yaml.safe_load(bad.read_text())  # ~2.1 deg, ~2.7 cm off; its URDF relative to its own folder
    raw["robot"]["urdf"] = os.path.relpath(Embodiment.load(SO101_YAML).resolve_path(raw["robot"]["urdf"]), shipped)
    bad.write_text(yaml.safe_dump(raw))
    before = bad.read_text()
    res = _cli(rendered_dataset, bad, "--frames", "2", "--refine", "--out", tmp_path / "out")
    assert res.returncode == 0, res.stderr  # through the console script
    assert sorted(p.name for p in shipped.iterdir()) == ["perturbed.yaml"] and bad.read_text() == before
    score = float(next(ln for ln in res.stdout.splitlines() if ln.startswith("alignment score")).split()[2])
    after = float(next(ln for ln in res.stdout.splitlines() if ln.startswith("refined:")).split()[3].rstrip(";,"))
    assert after > score + 0.05, (score, after)
    written = tmp_path / "out" / "perturbed_refined.yaml"
    assert f"wrote {written}" in res.stdout, res.stdout
    fixed = Embodiment.load(written)
    assert fixed.name.endswith("_refined")
    assert not np.allclose(fixed.T_cam_from_base, Embodiment.load(bad).T_cam_from_base)
    assert fixed.robot.num_links == Embodiment.load(bad).robot.num_links  # its URDF still resolves from out/


def test_refining_a_shipped_embodiment_never_writes_into_the_package(tmp_path, monkeypatch):
    """Without --out, a shipped file's refinement used to land in the install's configs/embodiments/ (site-packages
    for a wheel), where it then listed as a shipped embodiment: it goes to the working directory, and an --out
    inside the shipped configs is refused."""
    from lerobot_temporalflow.data.calibration_check import write_refined_yaml
    from lerobot_temporalflow.data.embodiment import Embodiment
    from lerobot_temporalflow.shipped_configs import is_shipped, shipped_config

    emb = Embodiment.load(shipped_config("so101_front.yaml"))
    assert is_shipped(emb.path)
    shipped = sorted(p.name for p in emb.path.parent.iterdir())
    monkeypatch.chdir(tmp_path)
    T = emb.T_cam_from_base.copy()
    T[0, 3] += 0.01
    try:
        written = write_refined_yaml(emb, T, None, 0.5, 0.6)
    finally:  # before the fix the file landed in the package: leave the checkout as it was
        (emb.path.parent / "so101_front_refined.yaml").unlink(missing_ok=True)
    assert written == tmp_path / "so101_front_refined.yaml"
    assert sorted(p.name for p in emb.path.parent.iterdir()) == shipped
    refined = Embodiment.load(written)  # its robot still resolves from the working directory
    assert refined.robot.num_links == emb.robot.num_links and np.allclose(refined.T_cam_from_base, T, atol=1e-11)
    text = written.read_text()  # the generated files' one format (data.embodiment.dump_embodiment)
    assert text.startswith("# Written by lerobot-temporalflow-check --refine from so101_front.yaml: the camera")
    assert "\n  T_cam_from_base:\n    - [" in text and "(alignment score 0.500 -> 0.600)" in text
    # a checkout's configs/ is a symlink to lerobot_temporalflow/configs/: either spelling is the shipped folder
    for out_dir in {emb.path.parent, emb.path.resolve().parent, REPO / "configs" / "embodiments",
                    REPO / "lerobot_temporalflow" / "configs" / "embodiments"}:
        with pytest.raises(ValueError, match=r"--out .* is inside the install's shipped configs"):
            write_refined_yaml(emb, T, None, 0.5, 0.6, out_dir=out_dir)
    assert sorted(p.name for p in emb.path.parent.iterdir()) == shipped


def test_check_refuses_zero_frames_in_one_line(rendered_dataset, tmp_path):
    """--frames 0 sampled no frame at all and was reported as 'no episode among [...] is longer than the gap'."""
    res = _cli(rendered_dataset, SO101_YAML, "--frames", "0", "--out", tmp_path / "out")
    assert res.returncode == 2, res.stdout + res.stderr
    assert res.stderr.strip() == "lerobot-temporalflow-check: error: --frames 0: must be >= 1", res.stderr
    assert not (tmp_path / "out").exists()


def _sim_iou(stdout):
    return float(next(ln for ln in stdout.splitlines() if ln.startswith("simulator segmentation IoU")).split()[3])


def test_check_reports_the_iou_with_the_simulators_masks_and_warns_when_low(rendered_dataset, tmp_path):
    res = _cli(rendered_dataset, SO101_YAML, "--frames", "3", "--out", tmp_path / "out")
    assert res.returncode == 0, res.stderr
    true_iou = _sim_iou(res.stdout)
    assert true_iou >= 0.93 and "WARNING: simulator segmentation" not in res.stderr, res.stdout + res.stderr
    off = _cli(rendered_dataset, _perturbed_yaml(tmp_path, [0, 0, 0, 0.01, 0, 0]), "--frames", "3", "--out",
               tmp_path / "out")  # 1 cm sideways
    assert off.returncode == 0, off.stderr
    assert _sim_iou(off.stdout) < min(0.9, true_iou - 0.05)
    assert "WARNING: simulator segmentation IoU" in off.stderr and "perturbed.yaml" in off.stderr


def test_robot_masks_round_trip_and_a_missing_frame_is_named(rendered_dataset, tmp_path):
    from lerobot_temporalflow.data.calibration_check import load_samples, plane_size, simulator_masks
    from lerobot_temporalflow.data.embodiment import Embodiment
    from lerobot_temporalflow.data.sim_masks import read_robot_masks, write_robot_masks

    rng = np.random.default_rng(0)
    masks = rng.random((3, 5, 13)) > 0.5  # a width that is not a multiple of 8
    write_robot_masks(tmp_path, "cam", np.array([4, 9, 2]), masks)
    back = read_robot_masks(tmp_path, "cam")
    assert sorted(back) == [2, 4, 9] and all(np.array_equal(back[i], m) for i, m in zip([4, 9, 2], masks))
    assert read_robot_masks(tmp_path, "other") is None
    emb = Embodiment.load(SO101_YAML)
    samples = load_samples(rendered_dataset, emb, frames=2)
    stored = read_robot_masks(rendered_dataset, emb.camera_key)
    write_robot_masks(tmp_path, emb.camera_key, np.array([0]), stored[0][None])
    with pytest.raises(ValueError, match=f"lack frame {samples[0].index}"):
        simulator_masks(tmp_path, emb, samples, plane_size(emb))


def test_check_refuses_an_unknown_episode_in_one_line(rendered_dataset, capsys):
    from lerobot_temporalflow.data.calibration_check import main

    assert main([str(rendered_dataset), str(SO101_YAML), "--episodes", "7"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("lerobot-temporalflow-check: error: ") and "no episode 7 (episodes 0..1)" in err[-1]
