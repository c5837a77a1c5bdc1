"""Three history offsets, end to end on the tiny preset: offsets are data (issue 33, item 1).

A tiny LIBERO-like dataset is labelled for rho in (12, 6, 3) by the labeller itself (label_store keyed by rho), a
``history_offsets=(12, 6, 3)`` policy trains a step on it with the sidecar joined on the dataset side (three flow
decoders, three queries, the history camera at -12, -6, -3, 0), its replan on the background pass's cached K/V equals
the full prefix pass, and a remote request carrying the three history frames gives the time-axis batch's chunk."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from lerobot_temporalflow.constants import flow_key, flow_mask_key
from lerobot_temporalflow.data.label_store import LabelStore
from lerobot_temporalflow.data.labelling import label_dataset
from lerobot_temporalflow.inference.history_wire import as_time_axis, history_feature_names
from lerobot_temporalflow.data.synthetic import LIBERO_YAML, make_libero_like_dataset
from tests.inference.test_history_wire import as_request
from tests.numerics import assert_equal_up_to_summation_order
from tests.policy.tiny import tiny_config, training_dataset

OFFSETS = (12, 6, 3)
CAMERA = "observation.images.image"
LENGTHS = (20, 16)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = make_libero_like_dataset(tmp_path_factory.mktemp("three") / "libero_tiny", lengths=LENGTHS)
    label_dataset(root, LIBERO_YAML, intervals=OFFSETS, num_workers=1, progress=False)
    return LeRobotDataset("local/libero_tiny", root=root)


def config(**overrides):
    return tiny_config(history_offsets=OFFSETS, history_camera=CAMERA, **overrides)


@pytest.fixture(scope="module")
def bundle(labelled):
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = config()
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=labelled.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=labelled.meta.stats)
    yield policy, pre
    policy.close()


def batch_of(labelled, cfg, indices=(2, 7, 15, 33)):
    ds = training_dataset(labelled, cfg)
    return torch.utils.data.default_collate([ds[i] for i in indices])


def test_the_labeller_writes_one_label_per_offset(labelled):
    store = LabelStore.open(labelled.root)
    arrays = store.arrays()
    assert store.intervals == (3, 6, 12) and store.num_frames == sum(LENGTHS)
    start = 0
    for length in LENGTHS:
        for rho in OFFSETS:
            mask = np.asarray(arrays[f"mask_{rho}"][start:start + length])
            assert not mask[:rho].any() and mask[rho:].any()  # t - rho before the episode start: invalid
        start += length


def test_the_config_lays_out_a_frame_and_a_query_per_offset(bundle):
    policy, _ = bundle
    cfg, sequence = policy.config, policy.model.sequence
    assert cfg.image_observation_delta_indices == [-12, -6, -3, 0] and cfg.query_offsets == (3, 6, 12)
    assert set(policy.model.temporal.decoders) == {"flow_3", "flow_6", "flow_12"}
    names = sequence.names(sequence.temporal)
    n = policy.model.history_tokens_per_frame
    assert names == ["V12"] * n + ["V6"] * n + ["V3"] * n + ["q3", "q6", "q12"]


def test_a_training_step_reads_the_three_labels_and_trains_every_query(labelled, bundle):
    policy, pre = bundle
    raw = batch_of(labelled, policy.config)
    assert raw[CAMERA].shape[:2] == (4, 4)  # t-12, t-6, t-3, t
    for rho in OFFSETS:
        assert raw[flow_key(rho)].shape == (4, 16, 16, 2) and raw[flow_mask_key(rho)].shape == (4, 16, 16)
    batch = pre(raw)
    policy.train()
    policy.zero_grad()
    loss, log = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss)
    for rho in OFFSETS:
        assert f"flow_loss_{rho}" in log, (rho, sorted(log))
        decoder = policy.model.temporal.decoders[f"flow_{rho}"]
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in decoder.parameters()), rho
    queries = policy.model.temporal.tokens.queries
    assert queries.grad is not None and (queries.grad.abs().sum(-1) > 0).all()  # every query's row is trained
    policy.zero_grad()
    policy.eval()


def test_the_cached_replan_equals_the_full_prefix_pass(labelled, bundle):
    policy, pre = bundle
    model = policy.model
    batch = pre(batch_of(labelled, policy.config, indices=(15, 33)))  # every history frame real
    inputs = policy.model_inputs(batch)
    history = inputs.history
    assert not history.is_pad.any() and history.features.shape[1] == 3
    kv = [model.prepare_history_frame(history.features[:, slot], rho)
          for slot, rho in enumerate(policy.config.history_frame_offsets)]
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim,
                        generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        full = model.sample_actions(inputs, noise=noise.clone())
        # the cached replan reads the frames' K/V alone, as the policy's async replan (no features)
        cached = model.sample_actions(replace(inputs, history=None), noise=noise.clone(), history_kv=kv)
    assert_equal_up_to_summation_order(cached, full, what="actions, cached replan vs full pass")


def test_a_remote_request_carries_the_three_history_frames(labelled, bundle):
    policy, pre = bundle
    cam, offsets = policy.config.history_camera, policy.config.history_frame_offsets
    batch = pre(batch_of(labelled, policy.config, indices=(15, 4)))  # frame 4: t-12 and t-6 padded
    assert batch[f"{cam}_is_pad"].tolist() == [[False] * 4, [True, True, False, False]]
    request = as_request(batch, cam, offsets)
    assert set(history_feature_names(cam, offsets)) <= set(request)
    converted = as_time_axis(request, cam, offsets)
    assert torch.equal(converted[cam], batch[cam])
    assert torch.equal(converted[f"{cam}_is_pad"], batch[f"{cam}_is_pad"].bool())
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim,
                        generator=torch.Generator().manual_seed(0))
    policy.reset()
    with torch.no_grad():
        chunk = policy.predict_action_chunk(request, noise=noise.clone())
        assert torch.equal(chunk, policy.predict_action_chunk(batch, noise=noise.clone()))


def rollout(policy, pre, history_cache: str, steps: int = 40, batch: int = 2) -> tuple[torch.Tensor, int]:
    """select_action over one episode as lerobot-eval runs it, noise indexed by the replan (both caches alike)."""
    from tests.inference.test_policy_history import configured, seeded_noise

    out = []
    with configured(policy, history_cache=history_cache, n_action_steps=5):
        seeded_noise(policy)
        try:
            with torch.inference_mode():
                for step in range(steps):
                    g = torch.Generator().manual_seed(step)
                    obs = {CAMERA: torch.rand(batch, 3, 256, 256, generator=g),
                           "observation.state": torch.rand(batch, 8, generator=g), "task": ["reach"] * batch}
                    out.append(policy.select_action(pre(obs)))
            prepared = policy.history_cache.prepares_in_worker + policy.history_cache.prepares_on_critical_path
        finally:
            del policy.model.sample_noise
    return torch.stack(out), prepared


def test_the_history_cache_serves_three_offsets_as_the_full_pass(bundle):
    """history_cache=async (each frame's background pass in its role t-12 / t-6 / t-3) against naive (every replan
    encodes the three frames and runs the full prefix): the same actions over an episode with 8 replans."""
    policy, pre = bundle
    fast, prepared = rollout(policy, pre, "async")
    full, _ = rollout(policy, pre, "naive")
    assert prepared > 0  # replans past t = 12 read the background pass
    assert_equal_up_to_summation_order(fast, full, what="actions, async vs naive history cache")


def test_the_robot_side_history_and_the_served_features_have_the_three_frames():
    """The remote client's history (it sees every tick) and the server's feature specs, at t-12, t-6 and t-3."""
    from lerobot.utils.feature_spec import FeatureSpec

    from lerobot_temporalflow.inference.history_wire import history_feature_specs, history_frame_key, history_pad_key
    from lerobot_temporalflow.inference.remote_client import RobotSideHistory

    offsets = config().history_frame_offsets
    history = RobotSideHistory(CAMERA, offsets)
    for tick in range(14):
        features, t = history.observe(np.full((4, 5, 3), tick, dtype=np.uint8))
    assert t == 13 and features[history_pad_key(CAMERA)].tolist() == [False, False, False]
    assert [int(features[history_frame_key(CAMERA, rho)][0, 0, 0]) for rho in offsets] == [1, 7, 10]
    history.clear()
    features, _ = history.observe(np.zeros((4, 5, 3), dtype=np.uint8))
    assert features[history_pad_key(CAMERA)].tolist() == [True, True, True]
    specs = history_feature_specs(FeatureSpec(CAMERA, (4, 5, 3), "uint8", "rgb", (), "camera/rgb"), offsets)
    assert [s.name for s in specs] == history_feature_names(CAMERA, offsets)
    assert specs[-1].shape == (3,)
