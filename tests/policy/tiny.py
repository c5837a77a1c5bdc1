"""Shared builders for policy tests: tiny LeRobotDatasets (LeRobotDataset.create) and tiny temporalflow / pi05
policies."""

from __future__ import annotations

import contextlib

import numpy as np
import torch

from lerobot_temporalflow.constants import flow_key, flow_label_features, flow_mask_key

HEAD = "observation.images.head"
WRIST = "observation.images.wrist"
STATE_DIM = ACTION_DIM = 6


def synthetic_flow(ep: int, frame: int, rho: int) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic, learnable label: a smooth field that depends on time, masked on a moving blob."""
    yy, xx = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
    flow = np.stack([np.sin(0.3 * xx + 0.2 * frame) * 0.02, np.cos(0.25 * yy + 0.1 * frame) * 0.02], -1) * rho / 8
    mask = ((xx - (frame % 16)) ** 2 + (yy - 8) ** 2) < 20
    if frame - rho < 0:  # the labeller's rule: source before the episode start -> all invalid
        mask[:] = False
    return flow.astype(np.float32), mask.astype(np.float32)


def make_dataset(root, episodes=2, length=24, with_labels=True, image_hw=(60, 80), fps=10, seed=0, wrist=True):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        HEAD: {"dtype": "image", "shape": (*image_hw, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": [f"j{i}" for i in range(STATE_DIM)]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": [f"j{i}" for i in range(ACTION_DIM)]},
    }
    if wrist:
        features[WRIST] = {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channels"]}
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
                "observation.state": np.full(STATE_DIM, t / length, dtype=np.float32) + ep * 0.1,
                "action": np.sin(np.arange(ACTION_DIM) + t / 3.0).astype(np.float32),
                "task": "push the square",
            }
            if wrist:
                frame[WRIST] = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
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


def tiny_config(**overrides):
    from lerobot_temporalflow import TemporalFlowConfig

    kw = dict(model_size="tiny", device="cpu", push_to_hub=False, chunk_size=16, n_action_steps=16,
              history_camera=HEAD, num_inference_steps=3, tokenizer_max_length=64)
    kw.update(overrides)
    return TemporalFlowConfig(**kw)


def make_policy_and_processors(ds_meta, seed=0, **overrides):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = tiny_config(**overrides)
    torch.manual_seed(seed)
    policy = make_policy(cfg, ds_meta=ds_meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds_meta.stats)
    return policy, pre, post


def training_dataset(dataset, cfg, rename_map=None):
    """The dataset lerobot-train trains ``cfg`` on, as the plugin's make_dataset hook makes it: delta timestamps
    resolved from the config, and with a flow term the labels joined (data.training_labels.join_training_labels)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.data.training_labels import join_training_labels

    delta = resolve_delta_timestamps(cfg, dataset.meta, rename_map)
    ds = LeRobotDataset(dataset.repo_id, root=dataset.root, delta_timestamps=delta)
    return join_training_labels(ds, cfg, rename_map) if cfg.trains_flow else ds


def training_batch(dataset, cfg, indices=(3, 12, 20, 30)):
    """A collated batch as lerobot-train builds it (training_dataset's items)."""
    ds = training_dataset(dataset, cfg)
    return torch.utils.data.default_collate([ds[i] for i in indices])


def make_tiny_pi05_policy(ds_meta, seed=0):
    """A genuine LeRobot PI05Policy (pi05's own forward / sample_actions code) with the tiny backbone.

    PI05Pytorch.__init__ always builds the 3B model, so the tiny module tree is built by TemporalFlowPytorch with
    history_mode=none (which adds no parameter) and then re-classed to PI05Pytorch: every method that runs is pi05's.
    """
    from lerobot.configs.types import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch
    from lerobot.policies.pretrained import PreTrainedPolicy

    from lerobot_temporalflow.temporal_model import TemporalFlowPytorch

    feats = {k: v for k, v in dataset_to_policy_features(ds_meta.features).items() if "temporal_flow" not in k}
    cfg = PI05Config(device="cpu", push_to_hub=False, chunk_size=16, n_action_steps=16, num_inference_steps=3,
                     tokenizer_max_length=64,
                     input_features={k: v for k, v in feats.items() if v.type is not FeatureType.ACTION},
                     output_features={k: v for k, v in feats.items() if v.type is FeatureType.ACTION})
    policy = PI05Policy.__new__(PI05Policy)
    PreTrainedPolicy.__init__(policy, cfg)
    cfg.validate_features()
    policy.config = cfg
    policy.init_rtc_processor()
    torch.manual_seed(seed)
    model = TemporalFlowPytorch(tiny_config(history_mode="none", input_features=cfg.input_features,
                                            output_features=cfg.output_features))
    assert model.temporal is None and not any("temporal" in n for n, _ in model.named_parameters())
    model.__class__ = PI05Pytorch
    model.config = cfg
    policy.model = model
    policy.reset()
    return policy


@contextlib.contextmanager
def drawn(model, noise, time):
    """policy.forward draws exactly this noise and time (instance attributes shadow PI05Pytorch's samplers)."""
    model.sample_noise = lambda shape, device: noise.to(device)
    model.sample_time = lambda bsize, device: time.to(device)
    try:
        yield
    finally:
        del model.sample_noise, model.sample_time
