"""Shared builders for policy tests: the toy robot's dataset (data/synthetic.make_toy_dataset, here `make_dataset`)
and tiny policy (inference/loopback.tiny_config, make_policy_and_processors), the batches lerobot-train builds, a
tiny pi05 policy."""

from __future__ import annotations

import contextlib

import torch

from lerobot_temporalflow.data.synthetic import HEAD, STATE_DIM, WRIST  # noqa: F401
from lerobot_temporalflow.data.synthetic import make_toy_dataset as make_dataset  # noqa: F401
from lerobot_temporalflow.inference.loopback import make_policy_and_processors, tiny_config  # noqa: F401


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
