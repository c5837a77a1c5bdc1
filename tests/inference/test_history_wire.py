"""A remote request's history features become the policy's one history format at the edge (history_wire.as_time_axis)."""

import pytest
import torch

from lerobot_temporalflow.inference.history_wire import as_time_axis, history_frame_key, history_pad_key
from tests.policy.tiny import make_policy_and_processors, training_batch


def as_request(batch: dict, camera: str, offsets: tuple[int, ...]) -> dict:
    """What lerobot-policy-server hands the policy for a time-axis batch: the current frame plus the wire features."""
    wire = {k: v for k, v in batch.items() if k not in (camera, f"{camera}_is_pad")}
    wire[camera] = batch[camera][:, -1]
    for slot, rho in enumerate(offsets):
        wire[history_frame_key(camera, rho)] = batch[camera][:, slot]
    wire[history_pad_key(camera)] = batch[f"{camera}_is_pad"][:, :-1]
    return wire


def test_a_request_with_history_features_gives_the_time_axis_batch_and_its_chunk(tiny_dataset):
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta)
    cam, offsets = policy.config.history_camera, policy.config.history_frame_offsets
    batch = pre(training_batch(tiny_dataset, policy.config, indices=(20, 3)))  # frame 3: t-15 and t-8 padded
    assert batch[f"{cam}_is_pad"].tolist() == [[False, False, False], [True, True, False]]
    request = as_request(batch, cam, offsets)
    converted = as_time_axis(request, cam, offsets)
    assert torch.equal(converted[cam], batch[cam])
    assert torch.equal(converted[f"{cam}_is_pad"], batch[f"{cam}_is_pad"].bool())
    assert not any(".history" in key for key in converted)
    assert as_time_axis(batch, cam, offsets) is batch  # no history features: unchanged
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim,
                        generator=torch.Generator().manual_seed(0))
    chunk = policy.predict_action_chunk(request, noise=noise.clone())
    assert torch.equal(chunk, policy.predict_action_chunk(batch, noise=noise.clone()))
    assert policy.history_cache.step == 0  # a request that brings its history leaves the cache alone
    policy.close()


def test_incomplete_or_misshapen_history_features_are_one_clear_error():
    cam, offsets = "observation.images.head", (15, 8)
    frame = torch.zeros(1, 3, 8, 8)
    request = {cam: frame, history_frame_key(cam, 15): frame, history_pad_key(cam): torch.zeros(1, 2, dtype=torch.bool)}
    with pytest.raises(KeyError, match=r"history features \['observation.images.head.history.8'\] missing"):
        as_time_axis(request, cam, offsets)
    request[history_frame_key(cam, 8)] = frame
    with pytest.raises(ValueError, match=r"one \(B, C, H, W\) current frame, got \(1, 2, 3, 8, 8\)"):
        as_time_axis({**request, cam: torch.zeros(1, 2, 3, 8, 8)}, cam, offsets)
