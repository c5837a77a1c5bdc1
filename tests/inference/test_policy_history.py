"""TemporalFlowPolicy.select_action with the history cache: the same history inputs as training, and the failure
modes (missing camera, batch change, threads). Both cache modes' actions agree: test_background_pass.py."""

from __future__ import annotations

import contextlib
import gc

import pytest
import torch

from lerobot_temporalflow.inference.history_cache import THREAD_PREFIX
from tests.policy.tiny import HEAD, STATE_DIM, WRIST, tiny_config, training_batch


@contextlib.contextmanager
def configured(policy, **fields):
    """Set config fields (e.g. history_cache, n_action_steps) for one test, rebuilding the cache; restore after."""
    old = {k: getattr(policy.config, k) for k in fields}
    for k, v in fields.items():
        setattr(policy.config, k, v)
    policy.reset()
    try:
        yield policy
    finally:
        for k, v in old.items():
            setattr(policy.config, k, v)
        policy.reset()


def raw_obs(step: int, batch: int) -> dict:
    """An observation as lerobot-eval hands it to the preprocessor: float images in [0, 1], B rows."""
    g = torch.Generator().manual_seed(step)
    return {
        HEAD: torch.rand(batch, 3, 60, 80, generator=g),
        WRIST: torch.rand(batch, 3, 32, 32, generator=g),
        "observation.state": torch.rand(batch, STATE_DIM, generator=g),
        "task": ["push the square"] * batch,
    }


def seeded_noise(policy):
    """Replace model.sample_noise by a function of the replan index, so both cache modes see the same noise."""
    calls = []

    def sample_noise(shape, device):
        calls.append(shape)
        return torch.randn(shape, generator=torch.Generator().manual_seed(len(calls))).to(device)

    policy.model.sample_noise = sample_noise
    return calls


def live_workers():
    import threading

    return [t for t in threading.enumerate() if t.name.startswith(THREAD_PREFIX) and t.is_alive()]


@pytest.mark.parametrize("n_action_steps", [16, 1, 5])
def test_replan_history_equals_what_the_dataset_yields(tiny_dataset, tiny_policy_bundle, n_action_steps):
    """Feed recorded episode 1 step by step; at every replan, the history features and validity flags equal the
    training path's (_encode_history of the dataset's delta-timestamp frames and <key>_is_pad) for that frame."""
    policy, pre, _ = tiny_policy_bundle
    ep = 1
    rows = [i for i, e in enumerate(tiny_dataset.hf_dataset["episode_index"]) if int(e) == ep]
    start, end = rows[0], rows[-1] + 1
    assert start > 0  # not the dataset's first episode: the clamp must be to the episode start, not to 0
    cfg = tiny_config(n_action_steps=n_action_steps)
    train = training_batch(tiny_dataset, cfg, indices=list(range(start, end)))  # HEAD: (T, 3, C, H, W)
    seen = []

    def capture(inputs, noise=None, **kw):
        seen.append(inputs.history)
        return torch.zeros(inputs.tokens.shape[0], policy.config.chunk_size, policy.config.max_action_dim)

    # naive: the features reach sample_actions at every replan (async hands full-history replans the frames'
    # background-pass K/V instead, whose equality to this path is tests/inference/test_background_pass.py)
    with configured(policy, n_action_steps=n_action_steps, history_cache="naive"):
        policy.model.sample_actions = capture  # only the history inputs matter here
        try:
            for i in range(end - start):
                item = tiny_dataset[start + i]
                obs = {k: item[k][None] for k in (HEAD, WRIST, "observation.state")} | {"task": [item["task"]]}
                policy.select_action(pre(obs))
                if i % n_action_steps == 0:
                    assert len(seen) == i // n_action_steps + 1
                    frames = train[HEAD][i : i + 1, :-1]  # (1, H, C, H', W'): V15, V8 as training reads them
                    is_pad = train[f"{HEAD}_is_pad"][i : i + 1, :-1]
                    expected = policy._encode_history(frames, is_pad.bool())
                    got = seen[-1]
                    assert torch.equal(got.is_pad, expected.is_pad), (i, got.is_pad, expected.is_pad)
                    assert got.is_pad[0].tolist() == [i - 15 < 0, i - 8 < 0]
                    assert torch.equal(got.features, expected.features), i
        finally:
            del policy.model.sample_actions
    assert len(seen) == len(range(0, end - start, n_action_steps))


def test_missing_history_camera_is_an_error(tiny_policy_bundle):
    policy, pre, _ = tiny_policy_bundle
    batch = pre(raw_obs(0, batch=1))
    batch.pop(HEAD)
    with configured(policy), pytest.raises(KeyError, match="history camera 'observation.images.head' missing"):
        policy.select_action(batch)


def test_batch_size_change_without_reset_is_an_error(tiny_policy_bundle):
    policy, pre, _ = tiny_policy_bundle
    with configured(policy):
        policy.select_action(pre(raw_obs(0, batch=2)))
        with pytest.raises(ValueError, match="batch size changed from 2 to 3"):
            policy.select_action(pre(raw_obs(1, batch=3)))
        policy.reset()
        policy.select_action(pre(raw_obs(1, batch=3)))  # after reset it is a new episode


def test_reset_clears_history_state(tiny_policy_bundle):
    policy, pre, _ = tiny_policy_bundle
    with configured(policy, n_action_steps=1):
        for s in range(3):
            policy.select_action(pre(raw_obs(s, batch=1)))
        assert policy.history_cache.step == 3 and len(live_workers()) == 1
        old = policy.history_cache
        policy.reset()
        assert live_workers() == [] and old._executor is None
        assert policy.history_cache.step == 0 and policy.history_cache.num_entries == 0
        assert len(policy._action_queue) == 0


def test_no_worker_thread_outlives_the_policy(tiny_dataset):
    from tests.policy.tiny import make_policy_and_processors

    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, n_action_steps=1)
    for s in range(3):
        policy.select_action(pre(raw_obs(s, batch=1)))
    assert len(live_workers()) == 1
    policy.close()
    assert live_workers() == []
    policy.select_action(pre(raw_obs(3, batch=1)))  # a closed cache restarts its worker lazily
    assert len(live_workers()) == 1
    del policy
    gc.collect()
    assert live_workers() == []
