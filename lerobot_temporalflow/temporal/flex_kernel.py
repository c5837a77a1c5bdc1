"""The joint attention as torch's FlexAttention (``torch.nn.attention.flex_attention``, arXiv:2412.05496):
``attention_kernel=flex``.

The layout's rules become a BlockMask, the key padding a score_mod:

    mask_mod(b, h, q, kv)     = rule[g_q[q], g_k[kv]]       (attention_layout.rule_matrix by row / column group)
    score_mod(s, b, h, q, kv) = s + key_padding[b, kv]      (kernel_protocol.key_padding_mask: 0 / -2.4e38)

The padding is a score_mod rather than a second term of the mask_mod (``rule & key_pad[b, kv]``) for two reasons:
- The BlockMask then depends on the layouts alone, like block_sparse's plan: it is built once per layout pair
  (``create_block_mask`` evaluates the mask_mod over the whole (Tq, Tk) grid) and kept, instead of once per batch
  and step. A padding term could not be added to a kept mask afterwards: FlexAttention does not call the mask_mod on
  the blocks a BlockMask marks full.
- It adds exactly what the other kernels add, pi05's masked value (``prepare_attention_masks_4d``): a padded key's
  weight is exp(-2.4e38 - max) = 0, as with -inf.
Rows whose readable keys are all padding (padded tokens; read by nobody, since padding columns are masked for every
row, so nothing they hold reaches a loss or a gradient) stay finite. The eager operator gives them block_sparse's
value, uniform weights over their readable columns (-2.4e38 absorbs every score), and no gradient: flex keeps its
logsumexp in log2 units, -2.4e38 / ln 2 overflows fp32 to -inf, and its backward takes a -inf row for a fully
masked one. The fused CUDA kernel scales the scores to log2 units the same way and gives such rows zeros (its
masked-row rule), as a mask_mod padding term would (``torch._safe_softmax``).
A row group whose rule reads none of the columns present is let read every column, as ``plan_blocks`` evaluates
such a group densely (no valid mode has one).

Devices:
- CUDA: ``torch.compile(flex_attention)``, the fused kernel that skips the blocks the BlockMask marks empty (the
  usage torch documents; uncompiled, flex_attention materialises the full score matrix).
- CPU: torch's public ``flex_attention`` refuses inputs that require grad ("FlexAttention does not support backward
  on CPU", ``flex_attention._validate_device``), compiled or not; compiled on CPU it serves inference only. So the
  CPU path calls the operator the public function calls, ``torch._higher_order_ops.flex_attention.flex_attention``,
  directly, without that check: its eager implementation (``math_attention`` forward, ``sdpa_dense_backward``)
  evaluates the mask_mod and score_mod on the full (B, H, Tq, Tk) score matrix in fp32 and has an autograd backward,
  so a training step runs. It is the flex semantics, not a fast kernel: every masked product is computed.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .attention_layout import LayoutRule, TokenLayout, rule_matrix
from .kernel_protocol import AttentionKernel, LayoutPlan

# The kernel options torch's flex_attention passes its operator (flex_attention._apply_kernel_options' defaults);
# the eager implementation reads none of them but the lse request, which its backward needs.
_EAGER_KERNEL_OPTIONS = dict(BACKEND="AUTO", PRESCALE_QK=False, ROWS_GUARANTEED_SAFE=False,
                             BLOCKS_ARE_CONTIGUOUS=False, WRITE_DQ=True, OUTPUT_LOGSUMEXP=True, OUTPUT_MAX=False)


@dataclass(frozen=True)
class FlexPlan(LayoutPlan):
    q_len: int
    k_len: int
    block_mask: Any  # torch.nn.attention.flex_attention.BlockMask of the layout's rules, shape (1, 1, Tq, Tk)

    def attend(self, module, query, key, value, attention_mask, scaling, dropout=0.0):
        return flex_attention_forward(module, query, key, value, attention_mask, scaling, self, dropout=dropout)


def plan_flex(row_layout: TokenLayout, col_layout: TokenLayout, rule: LayoutRule | str, device="cpu") -> FlexPlan:
    """The BlockMask of ``row_layout`` over ``col_layout``, planned on the host from the layouts (the model plans each
    of its passes once: temporal/sequence_plan.SequencePlan.kernel_plan)."""
    # made as ordinary tensors even under torch.inference_mode, so that a later training backward can save them
    with torch.inference_mode(False):
        return _build_plan(row_layout.groups, col_layout.groups, torch.device(device), rule_matrix(rule))


def _build_plan(row_groups, col_groups, device, rule: Tensor) -> FlexPlan:
    from torch.nn.attention.flex_attention import create_block_mask

    rule = rule.clone()
    present = sorted(set(col_groups))
    for g in set(row_groups):
        if not bool(rule[g, present].any()):  # reads no column here: every column, as plan_blocks does
            rule[g] = True
    rule = rule.to(device)
    g_q = torch.tensor(row_groups, dtype=torch.long, device=device)
    g_k = torch.tensor(col_groups, dtype=torch.long, device=device)

    def mask_mod(b, h, q_idx, kv_idx):
        return rule[g_q[q_idx], g_k[kv_idx]]

    block_mask = create_block_mask(mask_mod, None, None, len(row_groups), len(col_groups), device=device)
    return FlexPlan(len(row_groups), len(col_groups), block_mask)


def _add_key_padding(score, b, h, q_idx, kv_idx, padding):  # padding (B, Tk): 0 / masked value
    return score + padding[b, kv_idx]


def _add_layout_mask(score, b, h, q_idx, kv_idx, mask):  # mask (B, Tq, Tk): knowledge insulation's full mask
    return score + mask[b, q_idx, kv_idx]


@functools.cache
def _compiled_flex_attention():
    from torch.nn.attention.flex_attention import flex_attention

    return torch.compile(flex_attention)


def flex_attention_forward(module, query, key, value, attention_mask, scaling, plan: FlexPlan, dropout: float = 0.0):
    """eager_attention_forward's contract (kernel_protocol.LayoutPlan.attend) evaluated by FlexAttention.

    query (B, H, Tq, D), key/value (B, H_kv, Tk, D); attention_mask (B, 1, 1, Tk) key padding or (B, 1, Tq, Tk) layout
    mask, additive, or None. Returns ((B, Tq, H, D), None).
    """
    if dropout and module.training:
        raise NotImplementedError("attention_kernel=flex has no attention dropout (FlexAttention has none)")
    if attention_mask is None:
        score_mod, buffers = None, ()
    elif attention_mask.shape[2] == 1:
        score_mod, buffers = _add_key_padding, (attention_mask[:, 0, 0],)
    else:
        score_mod, buffers = _add_layout_mask, (attention_mask[:, 0],)
    if query.device.type == "cpu":
        out = _eager_flex_attention(query, key, value, score_mod, buffers, plan.block_mask, scaling)
    else:
        mod = None if score_mod is None else functools.partial(_bind_buffer, score_mod, buffers[0])
        out = _compiled_flex_attention()(query, key, value, score_mod=mod, block_mask=plan.block_mask,
                                         scale=scaling, enable_gqa=query.shape[1] != key.shape[1])
    return out.transpose(1, 2).contiguous(), None


def _bind_buffer(score_mod, buffer, score, b, h, q_idx, kv_idx):
    # the public flex_attention takes a score_mod of five arguments; torch.compile lifts the captured buffer
    return score_mod(score, b, h, q_idx, kv_idx, buffer)


def _eager_flex_attention(query, key, value, score_mod, buffers, block_mask, scaling) -> Tensor:
    """The operator torch's flex_attention runs, called without its CPU backward refusal (module docstring)."""
    from torch._higher_order_ops.flex_attention import flex_attention as flex_attention_op
    from torch.nn.attention.flex_attention import _identity

    out, _lse, _max = flex_attention_op(query, key, value, score_mod or _identity, block_mask.as_tuple(), scaling,
                                        dict(_EAGER_KERNEL_OPTIONS), tuple(buffers), ())
    return out


class FlexKernel(AttentionKernel):
    """``attention_kernel=flex``: FlexAttention with the layout's BlockMask (plan_flex)."""

    name = "flex"

    def plan(self, rows: TokenLayout, cols: TokenLayout, rule: LayoutRule | str, device) -> FlexPlan:
        return plan_flex(rows, cols, rule, device)
