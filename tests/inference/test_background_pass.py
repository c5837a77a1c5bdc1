"""The background history pass (history_cache=async): a replan over P_std + queries on top of the history frames'
precomputed K/V equals the full prefix pass, in every history mode; positions of the temporal block do not depend
on the prompt; actions keep pi0.5's positions."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from lerobot_temporalflow.temporal_model import History, ModelInputs
from tests.inference.test_policy_history import configured, raw_obs, seeded_noise
from tests.numerics import assert_equal_up_to_summation_order
from tests.policy.tiny import make_policy_and_processors

MODES = ("queries", "q8_only", "q15_only", "multi_frame")
TOL = 1e-5


@pytest.fixture(scope="module")
def bundles(tiny_dataset):
    built = {mode: make_policy_and_processors(tiny_dataset.meta, history_mode=mode) for mode in MODES}
    yield built
    for policy, _, _ in built.values():
        policy.close()


def model_inputs(policy, pre, history: History | None = None, batch=3, step=5, task="push the square") -> ModelInputs:
    """A single-frame observation's inputs (as at a replan), with ``history`` in place of the cache's."""
    obs = raw_obs(step, batch) | {"task": [task] * batch}
    return replace(policy.model_inputs(pre(obs)), history=history)


def history_features(policy, batch=3, seed=1):
    n_hist = len(policy.config.history_frame_offsets)
    frames = torch.rand(batch, n_hist, 3, 60, 80, generator=torch.Generator().manual_seed(seed))
    return policy._encode_history(frames, torch.zeros(batch, n_hist, dtype=torch.bool))


def prepare_every_frame(model, config, history):
    """The background pass of each history frame in its role, keyed by its offset."""
    return [model.prepare_history_frame(history.features[:, slot], rho)
            for slot, rho in enumerate(config.history_frame_offsets)]


def run_rollout(policy, pre, mode, n_action_steps, steps=100, reset_at=50, batch=3):
    """select_action over two episodes (a reset at ``reset_at``: a second episode start) with replan-indexed noise."""
    batches = [pre(raw_obs(s, batch=batch)) for s in range(steps)]
    with configured(policy, history_cache=mode, n_action_steps=n_action_steps):
        seeded_noise(policy)
        try:
            out = []
            with torch.inference_mode():  # as lerobot-eval's rollout()
                for s, b in enumerate(batches):
                    if s == reset_at:
                        policy.reset()
                        seeded_noise(policy)
                    out.append(policy.select_action(b))
            cache = policy.history_cache  # the second episode's
            counts = (cache.prepares_in_worker, cache.prepares_on_critical_path, cache.encodes_on_critical_path,
                      cache.replans)
        finally:
            del policy.model.sample_noise
    return torch.stack(out), counts  # (steps, B, A)


# (history mode, n_action_steps, steps, reset_at): 100 steps at the paper's 16-step chunks; a replan every tick and
# a chunk length that divides neither offset on shorter runs (every replan there costs a full pass in naive mode).
# Each run has two episode starts. The per-mode prefix equality is test_queries_final_states_... below.
ROLLOUTS = [("queries", 16, 100, 50), ("queries", 1, 24, 4), ("queries", 7, 60, 30), ("multi_frame", 16, 60, 30)]


@pytest.mark.parametrize(("mode", "n_action_steps", "steps", "reset_at"), ROLLOUTS)
def test_background_pass_replans_equal_the_full_prefix_pass(bundles, mode, n_action_steps, steps, reset_at):
    policy, pre, _ = bundles[mode]
    fast, (prepared, on_critical_path, encodes_async, replans) = run_rollout(
        policy, pre, "async", n_action_steps, steps, reset_at
    )
    full, (_, _, encodes_naive, replans_naive) = run_rollout(policy, pre, "naive", n_action_steps, steps, reset_at)
    diff = (fast - full).abs().max().item()
    print(f"{mode} n_action_steps={n_action_steps}: max |async - naive| = {diff:.2e}")
    assert diff <= TOL, diff
    assert fast.shape == full.shape == (steps, 3, policy.config.output_features["action"].shape[0])
    # the second episode's replans: the padded ones at its start take the full pass, the rest the prepared K/V
    assert prepared > 0 and on_critical_path == 0
    assert encodes_async <= 1  # only the episode start encodes history on the critical path
    assert replans == replans_naive and encodes_naive == 2 * replans  # naive: both frames at every replan
    assert not torch.equal(fast[reset_at:], fast[reset_at:].roll(1, 0))  # actions move: the comparison is not vacuous


# bf16: the background pass embeds a frame exactly as the full pass (TemporalTokens.frame_tokens in SigLIP's output
# dtype), so each history frame's K/V equal the full pass's bit for bit; what remains between the two rollouts is
# bf16 attention summed over the columns in another order (max 3e-4 on actions of magnitude ~1 here; 1.1e-3 when the
# background pass rounded the frame embedding to bf16 first).
TOL_BF16 = 1e-3


@pytest.fixture(scope="module")
def bf16_bundle(tiny_dataset):
    policy, pre, post = make_policy_and_processors(tiny_dataset.meta, history_mode="queries", dtype=torch.bfloat16)
    yield policy, pre, post
    policy.close()


def test_bf16_history_kv_equal_the_full_pass_bit_for_bit(bf16_bundle):
    policy, pre, _ = bf16_bundle
    model = policy.model
    assert model._backbone_dtype() == torch.bfloat16
    history = history_features(policy)
    with torch.no_grad():
        _, full_kv, _, groups = model.encode_prefix(model_inputs(policy, pre, history))
        prepared = prepare_every_frame(model, policy.config, history)
    n_std = groups.std_len
    n = model.history_tokens_per_frame
    for h, frame in enumerate(prepared):
        cols = slice(n_std + h * n, n_std + (h + 1) * n)
        for (k_full, v_full, _), (k, v, _) in zip(full_kv, frame.layers, strict=True):
            assert k.dtype == torch.bfloat16
            assert torch.equal(k, k_full[:, :, cols]) and torch.equal(v, v_full[:, :, cols])


def test_bf16_background_pass_rollout_equals_the_full_pass_to_bf16_summation_order(bf16_bundle):
    policy, pre, _ = bf16_bundle
    fast, (prepared, on_critical_path, _, replans) = run_rollout(policy, pre, "async", 16, 60, 30)
    full, (_, _, _, replans_naive) = run_rollout(policy, pre, "naive", 16, 60, 30)
    assert prepared > 0 and on_critical_path == 0 and replans == replans_naive
    diff = (fast.float() - full.float()).abs().max().item()
    assert diff <= TOL_BF16, diff
    assert not torch.equal(fast[30:], fast[30:].roll(1, 0))


@pytest.mark.parametrize("mode", MODES)
def test_queries_final_states_and_history_kv_equal_the_full_pass(bundles, mode):
    policy, pre, _ = bundles[mode]
    model = policy.model
    history = history_features(policy)
    with torch.no_grad():
        full_out, full_kv, _, full_groups = model.encode_prefix(model_inputs(policy, pre, history))
        prepared = prepare_every_frame(model, policy.config, history)
        cached_out, cached_kv, cached_pads, cached_groups = model.encode_prefix_cached(
            model_inputs(policy, pre), prepared
        )
    n_std = full_groups.std_len
    n_hist = history.features.shape[1] * model.history_tokens_per_frame
    # rows of the cached pass: [P_std; queries]; of the full pass: [P_std; history; queries]
    assert cached_groups[:n_hist] == full_groups[n_std : n_std + n_hist]
    assert (cached_out[:, :n_std] - full_out[:, :n_std]).abs().max() <= TOL
    if mode != "multi_frame":
        queries = (cached_out[:, n_std:] - full_out[:, n_std + n_hist :]).abs().max().item()
        assert queries <= TOL, queries
        assert cached_out.shape[1] == n_std + len(policy.config.query_offsets)
    # every layer's cache: the history columns of the cached pass are the full pass's
    for (k_full, v_full, _), (k_cached, v_cached, _) in zip(full_kv, cached_kv, strict=True):
        hist = slice(n_std, n_std + n_hist)
        assert (k_cached[:, :, :n_hist] - k_full[:, :, hist]).abs().max() <= TOL
        assert (v_cached[:, :, :n_hist] - v_full[:, :, hist]).abs().max() <= TOL
        assert (k_cached[:, :, n_hist : n_hist + n_std] - k_full[:, :, :n_std]).abs().max() <= TOL
    assert cached_pads.shape == (3, n_hist + cached_out.shape[1])


def test_history_positions_and_kv_do_not_depend_on_the_prompt(bundles):
    """The temporal block sits at std_prefix_len + slot: a longer prompt (more real language tokens) moves neither
    the history frames' K/V nor the queries' positions; the actions follow P_std's real tokens, as pi0.5's."""
    policy, pre, _ = bundles["queries"]
    model = policy.model
    history = history_features(policy)
    kvs, positions = [], []
    for task in ("push", "push the square"):  # both fit the budget with any 6-dim state (64 tokens)
        inputs = model_inputs(policy, pre, history, task=task)
        with torch.no_grad():
            _, kv, pads, groups = model.encode_prefix(inputs)
        n_std = groups.std_len
        n_temporal = len(groups) - n_std
        pos = model.position_ids(pads[:, :n_std], range(n_temporal), suffix_len=4)
        real = int(pads[0, :n_std].sum())
        assert pos[0, n_std + n_temporal :].tolist() == list(range(real, real + 4))  # pi05's action positions
        assert pos[0, :n_std][pads[0, :n_std]].tolist() == list(range(real))  # pi05's P_std positions
        positions.append(pos[:, n_std : n_std + n_temporal])
        hist = slice(n_std, n_std + n_temporal - 2)  # the two frames' tokens (the last two are the queries)
        kvs.append([(k[:, :, hist], v[:, :, hist]) for k, v, _ in kv])
        assert positions[-1][0, 0] == model.std_prefix_len == n_std
    assert int(inputs.token_masks[0].sum()) > 10  # the second prompt really is longer
    assert torch.equal(positions[0], positions[1])
    for (k0, v0), (k1, v1) in zip(*kvs, strict=True):
        assert (k0 - k1).abs().max() <= TOL and (v0 - v1).abs().max() <= TOL


def test_prefix_not_padded_to_tokenizer_max_length_is_a_clear_error(bundles):
    policy, pre, _ = bundles["queries"]
    inputs = model_inputs(policy, pre, history_features(policy))
    short = replace(inputs, tokens=inputs.tokens[:, :40], token_masks=inputs.token_masks[:, :40])  # (B, 64) -> (B, 40)
    with pytest.raises(ValueError, match=r"tokenizer_max_length=64.*padding='max_length'"):
        policy.model.encode_prefix(short)


def test_cached_history_must_cover_every_frame(bundles):
    policy, pre, _ = bundles["queries"]
    model = policy.model
    history = history_features(policy)
    one = [model.prepare_history_frame(history.features[:, 0], 15)]
    with pytest.raises(ValueError, match=r"cached history for offsets \[15\], expected one per history frame \(15, 8\)"):
        model.encode_prefix_cached(model_inputs(policy, pre), one)
    with pytest.raises(ValueError, match=r"no history frame at offset 3: .* t-\(15, 8\)"):
        model.prepare_history_frame(history.features[:, 0], 3)
    assert isinstance(history, History)


@pytest.mark.parametrize("mode", ["queries", "multi_frame"])
def test_denoising_over_the_action_readable_columns_equals_the_whole_cache(bundles, mode, monkeypatch):
    """sample_actions drops the prefix columns actions never read (V8/V15 with queries) before the denoising steps:
    the same actions as denoising over the whole cache; multi_frame keeps every column."""
    policy, pre, _ = bundles[mode]
    model = policy.model
    history = history_features(policy)
    inputs = model_inputs(policy, pre, history)
    shape = (3, policy.config.chunk_size, policy.config.max_action_dim)
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(3))
    _, kv, pads, groups = model.encode_prefix(inputs)
    pruned_kv, pruned_pads, pruned_groups = model.action_readable_cache(kv, pads, groups)
    n_hist = history.features.shape[1] * model.history_tokens_per_frame
    expected_len = len(groups) - (n_hist if mode == "queries" else 0)
    assert len(pruned_groups) == expected_len == pruned_kv.get_seq_length() == pruned_pads.shape[1]
    with torch.no_grad():
        pruned = model.sample_actions(inputs, noise=noise.clone())
        monkeypatch.setattr(type(model), "action_readable_cache", lambda self, kv, pads, groups: (kv, pads, groups))
        whole = model.sample_actions(inputs, noise=noise.clone())
    assert_equal_up_to_summation_order(pruned, whole, what="pruned vs whole cache")
