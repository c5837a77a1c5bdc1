"""Synthetic LeRobotDatasets (LeRobot v3, built with ``LeRobotDataset.create``) for CI, the tests and benchmarks/:
nothing to download, seconds to write.

* ``make_toy_dataset``: the toy robot of ``--env.type=temporalflow_toy`` (sim/fake_env.py) recorded: the same head
  camera (60x80, a square moving left to right, so history matters), 32x32 wrist camera, 6-D state and action and
  task string, plus synthetic flow labels as features (``synthetic_flow``) with their provenance record. A policy
  trained on it is evaluated by ``lerobot-eval --env.type=temporalflow_toy`` and served to ``--robot.type=sim`` on
  that env (inference/loopback.py).
* ``make_libero_like_dataset``: the columns the shipped LIBERO embodiment (``libero_panda_agentview.yaml``) reads,
  with random-walk Panda joints and blank images (labels never read pixels): what the labeller, its executors and
  the sidecar training path run on without LIBERO installed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_temporalflow.constants import flow_key, flow_label_features, flow_mask_key
from lerobot_temporalflow.shipped_configs import shipped_config

# The toy robot (sim/fake_env.py reads the same names)
HEAD = "observation.images.head"
WRIST = "observation.images.wrist"
HEAD_HW, WRIST_HW = (60, 80), (32, 32)
STATE_DIM = ACTION_DIM = 6
TOY_TASK = "push the square"

# The LIBERO-shaped dataset
LIBERO_YAML = shipped_config("libero_panda_agentview.yaml")
PANDA_HOME = np.array([0, -0.161, 0.0, -2.445, 0.0, 2.227, np.pi / 4])
EPISODE_LENGTHS = (30, 22, 26)


def synthetic_flow(ep: int, frame: int, rho: int) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic, learnable label: a smooth field that depends on time, masked on a moving blob."""
    yy, xx = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
    flow = np.stack([np.sin(0.3 * xx + 0.2 * frame) * 0.02, np.cos(0.25 * yy + 0.1 * frame) * 0.02], -1) * rho / 8
    mask = ((xx - (frame % 16)) ** 2 + (yy - 8) ** 2) < 20
    if frame - rho < 0:  # the labeller's rule: source before the episode start -> all invalid
        mask[:] = False
    return flow.astype(np.float32), mask.astype(np.float32)


def make_toy_dataset(root, episodes=2, length=24, with_labels=True, image_hw=HEAD_HW, fps=10, seed=0, wrist=True,
                     state_dim=STATE_DIM):
    """The toy robot's dataset at `root` (repo id ``local/tiny``); `with_labels`: synthetic flow labels for the
    offsets t-8 and t-15 as columns, and the provenance record materialize_flow_labels writes (camera HEAD)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        HEAD: {"dtype": "image", "shape": (*image_hw, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": [f"j{i}" for i in range(state_dim)]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": [f"j{i}" for i in range(ACTION_DIM)]},
    }
    if wrist:
        features[WRIST] = {"dtype": "image", "shape": (*WRIST_HW, 3), "names": ["height", "width", "channels"]}
    if with_labels:
        features.update({k: {**v, "shape": tuple(v["shape"])} for k, v in flow_label_features().items()})
    ds = LeRobotDataset.create(repo_id="local/tiny", fps=fps, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for ep in range(episodes):
        for t in range(length):
            h, w = image_hw
            img = np.zeros((h, w, 3), dtype=np.uint8)
            x = int((t / length) * (w - 10))
            img[h // 3 : h // 3 + 10, x : x + 10] = 255  # a moving square: history matters
            img[..., 2] = 40 * ep
            frame = {
                HEAD: img,
                "observation.state": np.full(state_dim, t / length, dtype=np.float32) + ep * 0.1,
                "action": np.sin(np.arange(ACTION_DIM) + t / 3.0).astype(np.float32),
                "task": TOY_TASK,
            }
            if wrist:
                frame[WRIST] = rng.integers(0, 255, (*WRIST_HW, 3), dtype=np.uint8)
            if with_labels:
                for rho in (8, 15):
                    f, m = synthetic_flow(ep, t, rho)
                    frame[flow_key(rho)], frame[flow_mask_key(rho)] = f, m
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    if with_labels:  # what materialize_flow_labels records next to copied labels: the camera they were made for
        from lerobot_temporalflow.data.attach import write_label_provenance

        write_label_provenance(root, HEAD, "synthetic", (8, 15))
    return ds


def make_libero_like_dataset(root: Path, lengths=EPISODE_LENGTHS, seed=0, cameras_before=()):
    """A tiny LeRobot v3 dataset with the columns the LIBERO embodiment reads (random-walk arm joints, gripper
    qpos in observation.state[6:8]) and a 256x256 image camera (blank: labels never read pixels). `cameras_before`:
    more (32x32 blank) cameras, ahead of it in the features."""
    import yaml
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    extra = {k: {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channels"]} for k in cameras_before}
    features = {
        **extra,
        "observation.images.image": {"dtype": "image", "shape": (256, 256, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "observation.joint_pos": {"dtype": "float32", "shape": (7,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        # per-frame base->camera (row-major 4x4): here the static agentview pose, to exercise extrinsics_key
        "labels.T_agentview_from_base": {"dtype": "float32", "shape": (16,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/libero_tiny", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    img = np.zeros((256, 256, 3), np.uint8)
    pose = np.asarray(yaml.safe_load(LIBERO_YAML.read_text())["camera"]["T_cam_from_base"], np.float32).reshape(16)
    for n in lengths:
        q = PANDA_HOME + np.cumsum(rng.normal(0, 0.04, (n, 7)), 0)
        g = np.clip(0.02 + np.cumsum(rng.normal(0, 0.003, n)), 0.0, 0.04)
        for t in range(n):
            state = np.r_[np.zeros(6), g[t], -g[t]].astype(np.float32)
            ds.add_frame({"observation.images.image": img, "observation.state": state,
                          "observation.joint_pos": q[t].astype(np.float32),
                          "action": np.zeros(7, np.float32), "labels.T_agentview_from_base": pose, "task": "reach",
                          **{k: np.zeros((32, 32, 3), np.uint8) for k in cameras_before}})
        ds.save_episode()
    ds.finalize()
    return root
