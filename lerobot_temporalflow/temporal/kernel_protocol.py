"""The one shape every joint-attention kernel has (the kernels: temporal/attention_kernels.py ``KERNELS``).

Each kernel computes pi05's masked attention, transformers' ``modeling_gemma.eager_attention_forward``:

    out[b, h, i] = softmax_j(q[b, h, i] . k[b, h', j] * scale + mask[b, i, j]) v[b, h', j]

with ``mask`` the directed layout of eq. querymask (attention_layout.py: by the group of row i and of column j) plus
the key padding. It does so in two steps:

``AttentionKernel.plan(rows, cols, rule, device)``
    On the host, from the two TokenLayouts alone (the group id of every query row and key column, and the
    configuration's ``attention_layout.LayoutRule``): whatever the kernel precomputes for that layout pair (the model
    asks once per pass and device: temporal/sequence_plan.SequencePlan.kernel_plan). Returns a ``LayoutPlan``, or
    None for a kernel that needs none (dense: the rules then travel in the full (B, 1, Tq, Tk) mask and
    transformers' eager kernel evaluates them).

``LayoutPlan.attend(module, query, key, value, attention_mask, scaling, dropout)``
    Per call: query (B, H, Tq, D), key / value (B, H_kv, Tk, D) as GemmaAttention hands them (before GQA's
    ``repeat_kv``), ``attention_mask`` additive in pi05's convention (0 / -2.4e38,
    ``vla_utils.prepare_attention_masks_4d``): the key padding (B, 1, 1, Tk) from ``key_padding_mask``, the plan
    carrying the rules; or, where knowledge insulation splits the rows (TemporalFlowPytorch.attention_mask_4d),
    the full layout mask (B, 1, Tq, Tk). ``module`` gives ``num_key_value_groups`` and ``training``. Returns
    (attn_output (B, Tq, H, D), attn_weights or None): what eager_attention_forward returns, so the result goes
    wherever transformers' AttentionInterface or pi05's ``attention_fn`` hook expects one.

What every kernel guarantees: a row that reads at least one real key has the dense value up to float summation
order. A row whose readable keys are all padding (a padded token: read by nobody, since padding columns are masked
for every row, so its value reaches no loss and no gradient) is finite: block_sparse and flex on CPU give it the
mean of its readable columns' values, dense the mean of all values (its full mask row is all masked), flex's fused
CUDA kernel zeros (temporal/flex_kernel.py).
"""

from __future__ import annotations

import abc

from torch import Tensor

from .attention_layout import LayoutRule, TokenLayout


class LayoutPlan(abc.ABC):
    """What a kernel made from one (rows, cols) layout pair; evaluates the attention of that pair."""

    q_len: int
    k_len: int

    @abc.abstractmethod
    def attend(self, module, query: Tensor, key: Tensor, value: Tensor, attention_mask: Tensor | None,
               scaling: float, dropout: float = 0.0) -> tuple[Tensor, Tensor | None]:
        """(B, H, Tq, D) queries over (B, H_kv, Tk, D) keys/values -> ((B, Tq, H, D), weights or None)."""


class AttentionKernel(abc.ABC):
    """A way of evaluating the joint attention, selected by ``TemporalFlowConfig.attention_kernel``."""

    name: str

    @abc.abstractmethod
    def plan(self, rows: TokenLayout, cols: TokenLayout, rule: LayoutRule | str, device) -> LayoutPlan | None:
        """Host-side, from the layouts alone; None: the full layout mask, eager."""


def key_padding_mask(col_pads: Tensor) -> Tensor:
    """(B, Tk) bool, True = real token -> (B, 1, 1, Tk) additive mask (0 / pi05's masked value), broadcast over rows.

    Only for attention evaluated by a plan: the plan carries the layout's group rules, this mask the padding.
    """
    from lerobot.policies.common.vla_utils import prepare_attention_masks_4d

    return prepare_attention_masks_4d(col_pads[:, None, :])  # (B, 1, Tk) -> (B, 1, 1, Tk)


def check_plan(plan: LayoutPlan, query: Tensor, key: Tensor) -> None:
    if (query.shape[2], key.shape[2]) != (plan.q_len, plan.k_len):
        raise RuntimeError(
            f"block plan for {plan.q_len} query rows x {plan.k_len} keys given to an attention over "
            f"{query.shape[2]} x {key.shape[2]}: the plan was made for another layout"
        )


def check_eager_mask(query: Tensor, attention_mask: Tensor | None) -> None:
    # A key-padding mask has lost the group rules: the eager kernel would let every row read every real key.
    if attention_mask is not None and attention_mask.shape[-2] != query.shape[2]:
        raise RuntimeError(
            f"attention over {query.shape[2]} query rows got a mask with {attention_mask.shape[-2]} row(s) and no "
            "matching block plan: a key_padding_mask is only valid where its plan evaluates the attention"
        )
