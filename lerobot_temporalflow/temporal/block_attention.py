"""Block-sparse evaluation of the directed attention layout: the same attention, without the masked-out products.

Under the temporal layout most of the ``(T, T)`` may-attend matrix is false: P_std never reads the 514 appended
tokens, each history frame reads only itself, and actions skip V8/V15. pi05's joint pass
(``modeling_pi05.compute_layer_complete`` -> transformers' ``modeling_gemma.eager_attention_forward``)
still multiplies every query with every key and then adds -2.4e38 to the masked logits; at CPU widths that quadratic
term is most of a training step. Given the token group of every position, the rows of one group only need the key
columns their rule allows, so each block of rows is evaluated over those columns alone:

    out[rows] = softmax(q[rows] k[cols]^T * scale + mask[rows, cols]) v[cols]

This is the dense result re-ordered: a masked logit contributes exp(-2.4e38 - max) = 0 exactly to the dense softmax,
so every row that reads at least one key gets the same value up to float summation order (and P_std's rows are
computed from exactly pi05's keys). Rows that read nothing (padding) come out as the mean of their block's values
instead of all values: nobody reads them (the padding columns are masked for every row).

Inside a block every row reads the same columns by group, so what the additive mask still has to say there is which
columns are padding: with a plan the policy passes ``key_padding_mask`` (B, 1, 1, Tk) instead of the (B, 1, Tq, Tk)
layout mask, and the (Tq, Tk) matrix is never built (benchmarks/train_step.py times both masks in one run; the figures
are in docs/results.md, "Training step"). The only rows this changes are padded ones, which then read their
block's real keys: still read by nobody.

This is the ``block_sparse`` kernel of temporal/kernel_protocol.py: ``BlockPlan`` is its LayoutPlan. How a plan reaches
the attention (pi05's ``attention_fn`` for the joint training layer, the ``block_plan`` keyword of the language
model's forward for the prefix-only and suffix-only passes) is temporal/attention_kernels.py, the same for every kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .attention_layout import LayoutRule, TokenLayout, rule_matrix
from .kernel_protocol import AttentionKernel, LayoutPlan, key_padding_mask

__all__ = ["AttentionBlock", "BlockPlan", "BlockSparseKernel", "blockwise_attention", "key_padding_mask", "plan_blocks"]


@dataclass(frozen=True)
class AttentionBlock:
    rows: slice  # contiguous query rows sharing one set of readable key columns
    cols: slice | Tensor  # readable key columns: a slice when contiguous, else a (K,) long index


@dataclass(frozen=True)
class BlockPlan(LayoutPlan):
    q_len: int
    k_len: int
    blocks: tuple[AttentionBlock, ...]

    def attend(self, module, query, key, value, attention_mask, scaling, dropout=0.0):
        return blockwise_attention(module, query, key, value, attention_mask, scaling, self, dropout=dropout)

    @property
    def density(self) -> float:
        """Fraction of the dense (q_len x k_len) logits the plan evaluates."""
        n = sum((b.rows.stop - b.rows.start) * _num_cols(b.cols, self.k_len) for b in self.blocks)
        return n / (self.q_len * self.k_len)


def _num_cols(cols: slice | Tensor, k_len: int) -> int:
    return len(range(*cols.indices(k_len))) if isinstance(cols, slice) else int(cols.numel())


def plan_blocks(row_layout: TokenLayout, col_layout: TokenLayout, rule: LayoutRule | str, device="cpu") -> BlockPlan:
    """Plan for query positions laid out as ``row_layout`` over keys laid out as ``col_layout``.

    The rows of a group read the columns whose group its rule allows (attention_layout.LayoutRule; a mode name:
    its rule over the paper's two frames); consecutive rows
    with the same readable set form one block. Padding stays in the additive mask, which is sliced per block.
    Planned on the host from the layouts (no device read-back); ``device`` only holds a non-contiguous column index.
    The model plans each of its passes once (temporal/sequence_plan.SequencePlan.kernel_plan).
    """
    # A column index made under torch.inference_mode (lerobot-eval, select_action) could not be used by a later
    # training forward ("Inference tensors cannot be saved for backward"): build it as an ordinary tensor.
    with torch.inference_mode(False):
        return _build_plan(row_layout.groups, col_layout.groups, rule, torch.device(device))


def _build_plan(row_groups: tuple[int, ...], col_groups: tuple[int, ...], rule: LayoutRule | str,
                device) -> BlockPlan:
    rule = rule_matrix(rule)
    readable = rule[torch.tensor(row_groups)][:, torch.tensor(col_groups)]  # (Tq, Tk) bool, by group only
    blocks, start = [], 0
    for i in range(1, len(row_groups) + 1):
        if i < len(row_groups) and row_groups[i] == row_groups[i - 1]:
            continue  # same group, same readable columns
        if i < len(row_groups) and torch.equal(readable[i], readable[start]):
            continue  # e.g. V0 and L: both read P_std
        idx = readable[start].nonzero().squeeze(-1)
        if idx.numel() == 0:  # a group that reads nothing (no valid mode has one): evaluate it densely
            idx = torch.arange(len(col_groups))
        contiguous = int(idx[-1] - idx[0]) + 1 == idx.numel()
        cols = slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else idx.to(device)
        blocks.append(AttentionBlock(slice(start, i), cols))
        start = i
    return BlockPlan(len(row_groups), len(col_groups), tuple(blocks))


def _repeat_kv(x: Tensor, n_rep: int) -> Tensor:
    # (B, H_kv, T, D) -> (B, H_kv * n_rep, T, D), as transformers' repeat_kv
    if n_rep == 1:
        return x
    b, h, t, d = x.shape
    return x[:, :, None].expand(b, h, n_rep, t, d).reshape(b, h * n_rep, t, d)


def blockwise_attention(module, query, key, value, attention_mask, scaling, plan: BlockPlan, dropout: float = 0.0):
    """transformers' ``modeling_gemma.eager_attention_forward`` restricted to ``plan``'s blocks.

    query (B, H, Tq, D), key/value (B, H_kv, Tk, D), attention_mask (B, 1, Tq, Tk) additive or None.
    Returns (attn_output (B, Tq, H, D), None): the caller (compute_layer_complete) ignores the weights.
    """
    key = _repeat_kv(key, module.num_key_value_groups)
    value = _repeat_kv(value, module.num_key_value_groups)
    outputs = []
    for block in plan.blocks:
        q = query[:, :, block.rows]
        if isinstance(block.cols, slice):
            k, v = key[:, :, block.cols], value[:, :, block.cols]
        else:
            k, v = key.index_select(2, block.cols), value.index_select(2, block.cols)
        weights = torch.matmul(q, k.transpose(2, 3)) * scaling  # (B, H, rows, cols)
        if attention_mask is not None:
            # (B, 1, 1, Tk) key padding broadcasts over the rows; a (B, 1, Tq, Tk) layout mask is sliced to them
            mask = attention_mask if attention_mask.shape[2] == 1 else attention_mask[:, :, block.rows]
            mask = mask[..., block.cols] if isinstance(block.cols, slice) else mask.index_select(3, block.cols)
            weights = weights + mask
        weights = torch.nn.functional.softmax(weights, dim=-1, dtype=torch.float32).to(q.dtype)
        weights = torch.nn.functional.dropout(weights, p=dropout, training=module.training)
        outputs.append(torch.matmul(weights, v))  # (B, H, rows, D)
    return torch.cat(outputs, dim=2).transpose(1, 2).contiguous(), None


class BlockSparseKernel(AttentionKernel):
    """``attention_kernel=block_sparse``: the rows of each group over the columns their rule allows (plan_blocks)."""

    name = "block_sparse"

    def plan(self, rows: TokenLayout, cols: TokenLayout, rule: LayoutRule | str, device) -> BlockPlan:
        return plan_blocks(rows, cols, rule, device)
