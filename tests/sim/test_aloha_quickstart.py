"""`make aloha-quickstart` through its real entry point (examples/aloha_quickstart.py: the recorder, the labeller,
`lerobot-train` and `lerobot-eval --env.type=aloha` as subprocesses) at CI size: 2 scripted demos of 100 steps, 4
training steps, one 4-step evaluation episode. The dataset it writes is then checked against the layout of LeRobot's
public ALOHA sim datasets and against gym-aloha's own observation of the same seed."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory):
    pytest.importorskip("gym_aloha")
    out = tmp_path_factory.mktemp("aloha") / "qs"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    cmd = [sys.executable, str(REPO / "examples" / "aloha_quickstart.py"), f"--out={out}", "--episodes=2",
           "--duration=100", "--steps=4", "--batch-size=2", "--eval-episodes=1", "--eval-length=4"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, cwd=out.parent)
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]
    return out


@pytest.mark.slow
def test_aloha_quickstart_trains_evaluates_and_reports(quickstart):
    report = (quickstart / "report.md").read_text()
    assert "lerobot-eval --env.type=aloha (AlohaTransferCube-v0, 4 steps): success 0/1" in report or \
        "success 1/1" in report, report
    assert "scripted success 2/2" in report and "| total |" in report, report
    assert (quickstart / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").exists()
    info = json.loads((quickstart / "eval" / "eval_info.json").read_text())
    assert [len(t["metrics"]["successes"]) for t in info["per_task"]] == [1]
    assert (quickstart / "flow_field.png").stat().st_size > 0
    cfg = json.loads((quickstart / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert cfg["history_camera"] == "observation.images.top"
    assert {k: v["shape"] for k, v in cfg["input_features"].items()} == {
        "observation.images.top": [3, 480, 640], "observation.state": [14]}


@pytest.mark.slow
def test_aloha_dataset_has_the_public_aloha_sim_layout_and_both_arms_labelled(quickstart):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.data.label_store import LabelStore
    from lerobot_temporalflow.sim.aloha import MOTORS
    from lerobot_temporalflow.video_backend import choose_video_backend

    root = quickstart / "dataset"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert (info["fps"], info["robot_type"], info["total_episodes"], info["total_frames"]) == (50, "aloha", 2, 200)
    feats = info["features"]
    assert feats["observation.images.top"]["dtype"] == "video"
    assert feats["observation.images.top"]["shape"] == [480, 640, 3]
    for k in ("observation.state", "action"):
        assert (feats[k]["dtype"], feats[k]["shape"], feats[k]["names"]) == ("float32", [14], {"motors": MOTORS})
    assert MOTORS[:7] == ["left_waist", "left_shoulder", "left_elbow", "left_forearm_roll", "left_wrist_angle",
                          "left_wrist_rotate", "left_gripper"]
    rec = json.loads((root / "meta" / "aloha_recording.json").read_text())
    assert rec["episode_seeds"] == [0, 1] and rec["instruction"] == (
        "Pick up the cube with the right arm and transfer it to the left arm.")

    # frame 0 of episode 0 is gym-aloha's reset(seed=0) as lerobot-eval sees it: start pose, same image
    import gymnasium as gym
    import gym_aloha  # noqa: F401  registers the envs
    from gym_aloha.constants import START_ARM_POSE, normalize_puppet_gripper_position

    ds = LeRobotDataset("local/dataset", root=root, video_backend=choose_video_backend())
    item = ds[0]
    state0 = np.r_[START_ARM_POSE[:6], normalize_puppet_gripper_position(START_ARM_POSE[6]), START_ARM_POSE[8:14],
                   normalize_puppet_gripper_position(START_ARM_POSE[14])]
    np.testing.assert_allclose(item["observation.state"].numpy(), state0, atol=1e-6)
    env = gym.make("gym_aloha/AlohaTransferCube-v0", obs_type="pixels_agent_pos")
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs["agent_pos"], state0, atol=1e-6)
    img = (item["observation.images.top"].permute(1, 2, 0).numpy() * 255).astype(np.float64)  # (480, 640, 3)
    diff = np.abs(img - obs["pixels"]["top"]).mean()
    assert diff < 4.0, diff  # AV1 at crf 30 + the recorder's fast render; a wrong camera or flip is > 20
    env.close()
    # the scripted episode moves both arms: the state spans > 0.3 rad in each arm's waist or shoulder
    st = np.asarray(ds.hf_dataset["observation.state"])
    assert np.ptp(st[:100, :6], axis=0).max() > 0.3 and np.ptp(st[:100, 7:13], axis=0).max() > 0.3

    store = LabelStore.open(root)
    assert store.manifest["embodiment"]["camera_key"] == "observation.images.top"
    mask = np.asarray(store.arrays()["mask_8"])  # (200, 16, 16)
    assert mask.shape == (200, 16, 16) and not mask[:8].any() and not mask[100:108].any()  # t - 8 before the episode
    # both arms in one grid: patches on the left third and on the right third of the plane carry labels
    assert mask[:, :, :5].any(axis=(1, 2)).mean() > 0.5 and mask[:, :, 11:].any(axis=(1, 2)).mean() > 0.5
