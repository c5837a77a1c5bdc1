"""The block-sparse joint attention equals pi05's dense masked eager attention, and is what the policy runs (flex
too: its own tests are tests/policy/test_attention_kernels.py)."""

import pytest
import torch
from transformers.models.gemma import modeling_gemma

from lerobot_temporalflow.temporal import TokenGroup, build_attention_mask
from lerobot_temporalflow.temporal.attention_layout import TokenLayout
from lerobot_temporalflow.temporal import block_attention
from lerobot_temporalflow.temporal.attention_kernels import dispatch_attention, joint_attention
from lerobot_temporalflow.temporal.block_attention import blockwise_attention, key_padding_mask, plan_blocks
from lerobot.policies.common.vla_utils import prepare_attention_masks_4d
from tests.numerics import assert_equal_up_to_summation_order, magnitude
from tests.policy.tiny import make_policy_and_processors, training_batch

G = TokenGroup
# the paper's pair (15, 8): V15 in slot 0, V8 in slot 1 (temporal/history_frames.py)
V15, V8, Q15, Q8 = G.PATCH(0), G.PATCH(1), G.QUERY(0), G.QUERY(1)


def layout(mode, n_img=6, n_lang=4, n_hist=5, chunk=3):
    groups = [G.IMAGE] * n_img + [G.LANGUAGE] * n_lang
    if mode != "none":
        groups += [V15] * n_hist + [V8] * n_hist
    if mode in ("queries", "q8_only"):
        groups += [Q8]
    if mode in ("queries", "q15_only"):
        groups += [Q15]
    return TokenLayout.of(groups + [G.ACTION] * chunk)


class _Attn:  # what eager_attention_forward reads from the attention module
    num_key_value_groups = 4
    training = False


def test_plan_of_the_queries_layout():
    groups = layout("queries")
    plan = plan_blocks(groups, groups, "queries")
    rows = [(b.rows.start, b.rows.stop) for b in plan.blocks]
    assert rows == [(0, 10), (10, 15), (15, 20), (20, 21), (21, 22), (22, 25)]  # P_std, V15, V8, q8, q15, actions
    assert plan.blocks[0].cols == slice(0, 10)  # P_std reads exactly pi05's keys
    assert plan.blocks[1].cols == slice(10, 15) and plan.blocks[2].cols == slice(15, 20)  # each frame itself
    assert plan.blocks[3].cols.tolist() == list(range(10)) + list(range(15, 21))  # q8: L, V0, V8, q8
    assert plan.blocks[5].cols.tolist() == list(range(10)) + [20, 21, 22, 23, 24]  # actions: never V8/V15
    assert plan.density == pytest.approx((10 * 10 + 2 * 25 + 16 + 22 + 3 * 15) / 25**2)


@pytest.mark.parametrize("mode", ["queries", "q8_only", "q15_only", "multi_frame", "none"])
def test_blockwise_equals_dense_masked_eager_attention(mode):
    groups = layout(mode)
    t = len(groups)
    pad = torch.ones(2, t, dtype=torch.bool)
    pad[1, 8:10] = False  # padded language tokens in the second row
    allowed = build_attention_mask(groups, pad, mode)
    mask = prepare_attention_masks_4d(allowed)  # (B, 1, T, T), as the policy passes it
    g = torch.Generator().manual_seed(0)
    q, k, v = torch.randn(2, 8, t, 16, generator=g), torch.randn(2, 2, t, 16, generator=g), torch.randn(2, 2, t, 16, generator=g)
    dense, _ = modeling_gemma.eager_attention_forward(_Attn(), q, k, v, mask, 0.25)
    sparse, weights = blockwise_attention(_Attn(), q, k, v, mask, 0.25, plan_blocks(groups, groups, mode))
    assert weights is None and sparse.shape == dense.shape == (2, t, 8, 16)
    reads = allowed.any(-1)  # (B, T): rows that read something; padding rows are never read by anyone
    assert_equal_up_to_summation_order(sparse[reads], dense[reads], what="attention")
    # Suffix-only queries over cached prefix + suffix keys (the denoising step).
    suffix = slice(t - 3, t)
    dense_s, _ = modeling_gemma.eager_attention_forward(_Attn(), q[:, :, suffix], k, v, mask[:, :, suffix], 0.25)
    sparse_s, _ = blockwise_attention(_Attn(), q[:, :, suffix], k, v, mask[:, :, suffix], 0.25,
                                      plan_blocks(groups[suffix], groups, mode))
    assert_equal_up_to_summation_order(sparse_s, dense_s, what="suffix attention")


@pytest.mark.parametrize("mode", ["queries", "q8_only", "q15_only", "multi_frame", "none"])
def test_key_padding_mask_under_a_plan_equals_the_layout_mask(mode):
    """What the policy passes with a plan: (B, 1, 1, T) key padding instead of the (B, 1, T, T) layout mask."""
    groups = layout(mode)
    t = len(groups)
    pad = torch.ones(2, t, dtype=torch.bool)
    pad[1, 7:10] = False
    allowed = build_attention_mask(groups, pad, mode)
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(2, h, t, 16, generator=g) for h in (8, 2, 2))
    keys = key_padding_mask(pad)
    assert keys.shape == (2, 1, 1, t)
    dense, _ = modeling_gemma.eager_attention_forward(_Attn(), q, k, v, prepare_attention_masks_4d(allowed), 0.25)
    plan = plan_blocks(groups, groups, mode)
    sparse, _ = blockwise_attention(_Attn(), q, k, v, keys, 0.25, plan)
    reads = allowed.any(-1)
    assert not reads.all()  # the padded rows: read by nobody, they now read their block's real keys instead
    assert_equal_up_to_summation_order(sparse[reads], dense[reads], what="attention, key padding")
    # the same through the two entry points the policy uses: the plan as the language model's keyword / bound
    via_dispatch, _ = dispatch_attention(_Attn(), q, k, v, keys, 0.25, block_plan=plan)
    torch.testing.assert_close(via_dispatch, sparse, rtol=0, atol=0)
    torch.testing.assert_close(joint_attention(_Attn(), q, k, v, keys, 0.25, "all", plan=plan), sparse, rtol=0, atol=0)


def test_a_key_padding_mask_never_reaches_the_eager_kernel():
    groups = layout("queries")
    t = len(groups)
    q, k, v = torch.randn(1, 8, t, 16), torch.randn(1, 2, t, 16), torch.randn(1, 2, t, 16)
    keys = key_padding_mask(torch.ones(1, t, dtype=torch.bool))
    with pytest.raises(RuntimeError, match="key_padding_mask is only valid where its plan"):
        dispatch_attention(_Attn(), q, k, v, keys, 0.25)  # no plan
    with pytest.raises(RuntimeError, match="key_padding_mask is only valid where its plan"):
        joint_attention(_Attn(), q, k, v, keys, 0.25, "vlm", plan=plan_blocks(groups, groups, "queries"))  # KI rows


def test_a_plan_for_another_layout_is_an_error_not_a_fallback():
    groups = layout("queries")
    t = len(groups)
    q, k, v = torch.randn(1, 8, t, 16), torch.randn(1, 2, t, 16), torch.randn(1, 2, t, 16)
    keys = key_padding_mask(torch.ones(1, t, dtype=torch.bool))
    other = plan_blocks(groups[:-1], groups[:-1], "queries")  # one position short
    with pytest.raises(RuntimeError, match=f"block plan for {t - 1} query rows x {t - 1} keys given to an attention "
                                           f"over {t} x {t}"):
        dispatch_attention(_Attn(), q, k, v, keys, 0.25, block_plan=other)
    with pytest.raises(RuntimeError, match="made for another layout"):
        joint_attention(_Attn(), q, k, v, keys, 0.25, "all", plan=other)


def test_a_layout_is_planned_on_the_host_never_from_a_device_tensor():
    with pytest.raises(TypeError, match="host group ids"):
        TokenLayout.of(torch.tensor([0, 1]))
    groups = layout("queries")
    assert groups.std_len == 10 and groups.positions(Q8) == (20,) and groups.positions(V8)[0] == 15
    assert torch.equal(groups.ids("cpu"), torch.tensor(groups.groups))


@pytest.mark.parametrize("mode", ["queries", "multi_frame"])
def test_policy_block_sparse_and_flex_match_dense_and_are_used(tiny_dataset, mode, monkeypatch):
    from lerobot_temporalflow.temporal import flex_kernel

    runs = {}
    for kernel in ("dense", "block_sparse", "flex"):
        policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, seed=3, history_mode=mode,
                                                    attention_kernel=kernel)
        batch = pre(training_batch(tiny_dataset, policy.config))
        calls = []
        for module, name in ((block_attention, "blockwise_attention"), (flex_kernel, "flex_attention_forward")):
            real = getattr(module, name)
            monkeypatch.setattr(module, name,
                                lambda *a, _real=real, _name=name, **kw: calls.append(_name) or _real(*a, **kw))
        policy.train()
        torch.manual_seed(7)  # same noise and time draws
        loss, info = policy.forward(batch)
        loss.backward()
        grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
        policy.eval()
        noise = torch.randn(4, policy.config.chunk_size, policy.config.max_action_dim, generator=torch.Generator().manual_seed(1))
        actions = policy.predict_action_chunk(batch, noise=noise)
        monkeypatch.undo()
        runs[kernel] = (loss.detach(), info, grads, actions, calls)
    steps = policy.config.num_inference_steps  # denoising steps
    # every layer (2) of the training pass, the prefix pass and each denoising step went through the kernel's plan
    planned = 2 * (1 + 1 + steps)
    assert runs["dense"][4] == []
    assert runs["block_sparse"][4] == ["blockwise_attention"] * planned
    assert runs["flex"][4] == ["flex_attention_forward"] * planned
    l_d, i_d, g_d, a_d, _ = runs["dense"]
    scale = magnitude(*g_d.values())
    for kernel in ("block_sparse", "flex"):
        l_s, i_s, g_s, a_s, _ = runs[kernel]
        # the same values in another fp32 summation order (tests/numerics.py)
        assert_equal_up_to_summation_order(l_s, l_d, what=f"{kernel} loss")
        for key in ("action_loss", "flow_loss") if mode == "queries" else ("action_loss",):
            assert_equal_up_to_summation_order(i_s[key], i_d[key], what=f"{kernel} {key}")
        assert g_s.keys() == g_d.keys()
        for n in g_d:
            assert_equal_up_to_summation_order(g_s[n], g_d[n], scale=scale, what=f"{kernel} gradient {n}")
        assert_equal_up_to_summation_order(a_s, a_d, what=f"{kernel} actions")


def test_a_plan_first_made_in_inference_mode_serves_a_training_backward():
    groups = layout("queries")
    groups = groups + TokenLayout.of([G.ACTION])  # a layout no other test plans
    with torch.inference_mode():
        plan = plan_blocks(groups, groups, "queries")  # made here and kept, as the model's SequencePlan would
    t = len(groups)
    q, k, v = (torch.randn(1, h, t, 16, requires_grad=True) for h in (8, 2, 2))
    mask = prepare_attention_masks_4d(build_attention_mask(groups, torch.ones(1, t, dtype=torch.bool), "queries"))
    out, _ = blockwise_attention(_Attn(), q, k, v, mask, 0.25, plan)
    out.sum().backward()
    assert all(x.grad is not None and torch.isfinite(x.grad).all() for x in (q, k, v))
