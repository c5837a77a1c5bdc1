"""The kernel protocol (temporal/kernel_protocol.py) and the flex kernel (temporal/flex_kernel.py) on synthetic
layouts: flex equals block_sparse, gradients included, on every row (padded ones and rows that read nothing
included); the whole policy's equalities are tests/policy/test_equalities.py."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.common.vla_utils import prepare_attention_masks_4d

from lerobot_temporalflow.configuration_temporalflow import ATTENTION_KERNELS
from lerobot_temporalflow.temporal import TokenGroup, build_attention_mask, build_cross_mask
from lerobot_temporalflow.temporal.attention_kernels import KERNELS, attend, dispatch_attention, joint_attention
from lerobot_temporalflow.temporal.attention_layout import TokenLayout
from lerobot_temporalflow.temporal.block_attention import BlockPlan, plan_blocks
from lerobot_temporalflow.temporal.flex_kernel import FlexPlan, flex_attention_forward, plan_flex
from lerobot_temporalflow.temporal.kernel_protocol import LayoutPlan, key_padding_mask
from tests.numerics import assert_equal_up_to_summation_order, magnitude
from tests.policy.test_block_attention import _Attn, layout

G = TokenGroup
# the paper's pair (15, 8): V15 in slot 0, V8 in slot 1 (temporal/history_frames.py)
V15, V8, Q15, Q8 = G.PATCH(0), G.PATCH(1), G.QUERY(0), G.QUERY(1)
MODES = ["queries", "q8_only", "q15_only", "multi_frame", "none"]


def qkv(t_q, t_k, seed, grad=True):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(2, h, t, 16, generator=g, requires_grad=grad) for h, t in ((8, t_q), (2, t_k), (2, t_k))]


def evaluate(plan, q, k, v, mask, read=None):
    """Output and the gradients w.r.t. q, k, v of a fixed non-trivial function of it; ``read`` (B, Tq) bool: the rows
    that function reads (default all). In the model nobody reads a row whose readable keys are all padding."""
    out, _ = attend(_Attn(), q, k, v, mask, 0.25, plan)
    weights = torch.linspace(-1, 1, out.numel()).reshape(out.shape)
    if read is not None:
        weights = weights * read[:, :, None, None]
    return out, torch.autograd.grad((out * weights).sum(), (q, k, v))


def assert_same(got, want, what):
    (o1, g1), (o0, g0) = got, want
    assert o1.shape == o0.shape
    assert_equal_up_to_summation_order(o1, o0, what=what)
    scale = magnitude(*g0)
    for name, a, b in zip("qkv", g1, g0, strict=True):
        assert_equal_up_to_summation_order(a, b, scale=scale, what=f"{what} d{name}")


def test_every_configurable_kernel_is_registered_and_follows_the_protocol():
    assert tuple(KERNELS) == ATTENTION_KERNELS
    groups = layout("queries")
    plans = {name: kernel.plan(groups, groups, "queries", "cpu") for name, kernel in KERNELS.items()}
    assert plans["dense"] is None
    assert isinstance(plans["block_sparse"], BlockPlan) and isinstance(plans["flex"], FlexPlan)
    for plan in (plans["block_sparse"], plans["flex"]):
        assert isinstance(plan, LayoutPlan) and (plan.q_len, plan.k_len) == (len(groups), len(groups))


@pytest.mark.parametrize("mode", MODES)
def test_flex_equals_block_sparse_on_every_row(mode):
    """Key padding as the policy passes it under a plan; padded rows read their group's real keys in both."""
    groups = layout(mode)
    t = len(groups)
    pad = torch.ones(2, t, dtype=torch.bool)
    pad[1, 7:10] = False  # padded language tokens in the second row
    q, k, v = qkv(t, t, seed=0)
    keys = key_padding_mask(pad)
    want = evaluate(plan_blocks(groups, groups, mode), q, k, v, keys)
    assert_same(evaluate(plan_flex(groups, groups, mode), q, k, v, keys), want, "attention")
    # and the dense result on the rows that read something (tests/policy/test_block_attention.py's equality)
    allowed = build_attention_mask(groups, pad, mode)
    dense, _ = attend(_Attn(), q, k, v, prepare_attention_masks_4d(allowed), 0.25, None)
    reads = allowed.any(-1)
    assert_equal_up_to_summation_order(want[0][reads], dense[reads], what="block_sparse vs dense")


@pytest.mark.parametrize("mode", ["queries", "multi_frame", "none"])
def test_flex_equals_block_sparse_for_suffix_rows_over_reordered_columns(mode):
    """The denoising step on a cached replan: action rows over [V15; V8; P_std; queries; actions] columns."""
    groups = layout(mode)
    n_std = groups.std_len
    hist = [i for i, g in enumerate(groups.groups) if g in (V15, V8)]
    rest = [i for i in range(len(groups)) if i not in hist]
    cols = TokenLayout.of([groups.groups[i] for i in hist + rest])  # history first, as encode_prefix_cached
    rows = cols[-3:]
    pad = torch.ones(2, len(cols), dtype=torch.bool)
    pad[0, len(hist) + n_std - 2 : len(hist) + n_std] = False
    q, k, v = qkv(len(rows), len(cols), seed=1)
    keys = key_padding_mask(pad)
    assert_same(evaluate(plan_flex(rows, cols, mode), q, k, v, keys),
                evaluate(plan_blocks(rows, cols, mode), q, k, v, keys), "suffix attention")


def test_rows_whose_readable_keys_are_all_padding_behave_as_block_sparse():
    """A row none of whose readable keys is real (second batch row: every P_std token padded, so P_std's rows read
    nothing) gets block_sparse's value, the mean of its readable columns' values: the padding is pi05's additive
    -2.4e38 in both kernels (flex_kernel's score_mod), which absorbs every score into one value. Nobody reads such a
    row, so the gradients are compared where the rows that are read send them; flex sends none from the others."""
    groups = layout("queries")
    t = len(groups)
    n_std = groups.std_len
    pad = torch.ones(2, t, dtype=torch.bool)
    pad[1, :n_std] = False
    read = torch.ones(2, t, dtype=torch.bool)
    read[1, :n_std] = False
    q, k, v = qkv(t, t, seed=2)
    keys = key_padding_mask(pad)
    flex = evaluate(plan_flex(groups, groups, "queries"), q, k, v, keys, read)
    block = evaluate(plan_blocks(groups, groups, "queries"), q, k, v, keys, read)
    assert_same(flex, block, "attention, P_std all padding")
    mean_of_p_std = torch.repeat_interleave(v[1, :, :n_std].mean(1), 4, dim=0)  # (H, D): GQA's 4 heads per kv head
    for out in (flex[0], block[0]):
        assert_equal_up_to_summation_order(out[1, :n_std], mean_of_p_std[None].expand(n_std, -1, -1),
                                           what="uniform weights")
    unread = ~read
    _, (dq, dk, dv) = evaluate(plan_flex(groups, groups, "queries"), q, k, v, keys, unread)
    assert not dq.any() and not dk.any() and not dv.any()  # flex's backward takes these rows for fully masked


def test_a_row_group_that_reads_no_column_present_reads_every_column_as_block_sparse():
    """q8's rule reads {L, V8, V0, q8}; over V15's columns alone it reads nothing. plan_blocks evaluates such a group
    densely; flex lets it read every column too (no valid mode has such a group: both only make it finite)."""
    rows = TokenLayout.of([Q8] * 2 + [V15] * 3)
    cols = TokenLayout.of([V15] * 5)
    q, k, v = qkv(len(rows), len(cols), seed=3)
    keys = key_padding_mask(torch.ones(2, len(cols), dtype=torch.bool))
    assert_same(evaluate(plan_flex(rows, cols, "queries"), q, k, v, keys),
                evaluate(plan_blocks(rows, cols, "queries"), q, k, v, keys), "empty rule row")


@pytest.mark.parametrize("mode", ["queries", "multi_frame"])
def test_flex_with_the_full_layout_mask_equals_block_sparse(mode):
    """Knowledge insulation hands the prefix / suffix passes the full (B, 1, Tq, Tk) mask together with the plan."""
    groups = layout(mode)
    t = len(groups)
    pad = torch.ones(2, t, dtype=torch.bool)
    pad[1, 8:10] = False
    allowed = build_cross_mask(groups, pad, groups, pad, mode)
    mask = prepare_attention_masks_4d(allowed)
    read = allowed.any(-1)  # the padded rows read nothing under the full mask (and nobody reads them)
    q, k, v = qkv(t, t, seed=4)
    assert_same(evaluate(plan_flex(groups, groups, mode), q, k, v, mask, read),
                evaluate(plan_blocks(groups, groups, mode), q, k, v, mask, read), "attention, layout mask")


def test_both_entry_points_reach_the_plans_kernel(monkeypatch):
    """pi05's attention_fn hook and transformers' AttentionInterface (block_plan keyword) go through one branch:
    a plan's own kernel, or transformers' eager kernel without a plan (knowledge insulation's split rows)."""
    from lerobot_temporalflow.temporal import block_attention, flex_kernel

    groups = layout("queries")
    t = len(groups)
    q, k, v = qkv(t, t, seed=5, grad=False)
    keys = key_padding_mask(torch.ones(2, t, dtype=torch.bool))
    calls = []
    for module, name in ((block_attention, "blockwise_attention"), (flex_kernel, "flex_attention_forward")):
        real = getattr(module, name)
        monkeypatch.setattr(module, name,
                            lambda *a, _real=real, _name=name, **kw: calls.append(_name) or _real(*a, **kw))
    for kernel, name in (("block_sparse", "blockwise_attention"), ("flex", "flex_attention_forward")):
        plan = KERNELS[kernel].plan(groups, groups, "queries", "cpu")
        calls.clear()
        via_interface, weights = dispatch_attention(_Attn(), q, k, v, keys, 0.25, block_plan=plan)
        via_hook = joint_attention(_Attn(), q, k, v, keys, 0.25, "all", plan=plan)
        assert calls == [name, name] and weights is None
        assert torch.equal(via_interface, via_hook)
        full = prepare_attention_masks_4d(build_attention_mask(groups, torch.ones(2, t, dtype=torch.bool), "queries"))
        calls.clear()
        joint_attention(_Attn(), q, k, v, full, 0.25, "vlm", plan=plan)  # KI's split rows: eager, no plan
        assert calls == []


def test_flex_refuses_attention_dropout():
    class Training(_Attn):
        training = True

    groups = layout("none")
    q, k, v = qkv(len(groups), len(groups), seed=6, grad=False)
    plan = plan_flex(groups, groups, "none")
    keys = key_padding_mask(torch.ones(2, len(groups), dtype=torch.bool))
    with pytest.raises(NotImplementedError, match="no attention dropout"):
        flex_attention_forward(Training(), q, k, v, keys, 0.25, plan, dropout=0.1)
    out, _ = flex_attention_forward(Training(), q, k, v, keys, 0.25, plan)  # pi05's 0.0 is fine
    assert torch.isfinite(out).all()


def test_a_flex_mask_first_made_in_inference_mode_serves_a_training_backward():
    groups = layout("queries") + TokenLayout.of([G.ACTION] * 2)  # a layout no other test plans
    with torch.inference_mode():
        plan = plan_flex(groups, groups, "queries")  # made here and kept, as the model's SequencePlan would
    t = len(groups)
    q, k, v = qkv(t, t, seed=7)
    out, grads = evaluate(plan, q, k, v, key_padding_mask(torch.ones(2, t, dtype=torch.bool)))
    assert all(torch.isfinite(g).all() for g in grads)


def test_the_cli_flag_selects_flex():
    import draccus
    from dataclasses import field

    from lerobot_temporalflow import TemporalFlowConfig  # noqa: F401  registers the policy type

    @dataclass
    class Pipeline:  # what lerobot-train's TrainPipelineConfig holds the policy as
        policy: PreTrainedConfig | None = field(default=None)

    cfg = draccus.parse(Pipeline, args=["--policy.type=temporalflow", "--policy.model_size=tiny",
                                        "--policy.attention_kernel=flex"])
    assert cfg.policy.attention_kernel == "flex"
