"""The joint attention's kernels (``TemporalFlowConfig.attention_kernel``) and the one place a plan meets the attention.

Every kernel has the shape of temporal/kernel_protocol.py: ``plan(rows, cols, rule, device)`` on the host, once per
layout pair, then ``LayoutPlan.attend`` per call.

    block_sparse  each row group over the columns its rule allows (temporal/block_attention.py); the default
    dense         pi05's eager kernel over the full (B, 1, Tq, Tk) layout mask; no plan
    flex          torch's FlexAttention with the layout as a BlockMask (temporal/flex_kernel.py)

The plan reaches the attention two ways, and both go through ``attend``:
- the joint training layer (``modeling_pi05.compute_layer_complete``) takes pi05's ``attention_fn`` hook:
  ``joint_attention``, bound to the plan by the caller (functools.partial), so that a gradient-checkpointing
  recompute in backward evaluates the same plan;
- the prefix-only and suffix-only passes run transformers' GemmaAttention, which dispatches on
  ``config._attn_implementation`` through transformers' AttentionInterface: ``dispatch_attention`` is registered
  there as ``KERNEL_NAME`` (``install``) and receives the plan as the ``block_plan`` keyword of the language model's
  forward.
Without a plan the kernel is transformers' eager one; a plan whose lengths do not match the attention is an error.
"""

from __future__ import annotations

from torch import Tensor

from .attention_layout import LayoutRule, TokenLayout
from .block_attention import BlockSparseKernel
from .flex_kernel import FlexKernel
from .kernel_protocol import AttentionKernel, LayoutPlan, check_eager_mask, check_plan


class DenseKernel(AttentionKernel):
    """``attention_kernel=dense``: no plan; the full layout mask and transformers' eager kernel (pi05's)."""

    name = "dense"

    def plan(self, rows: TokenLayout, cols: TokenLayout, rule: LayoutRule | str, device) -> None:
        return None


KERNELS: dict[str, AttentionKernel] = {k.name: k for k in (BlockSparseKernel(), DenseKernel(), FlexKernel())}
KERNEL_NAME = "temporalflow_planned"  # transformers AttentionInterface name (GemmaAttention paths)


def attend(module, query: Tensor, key: Tensor, value: Tensor, attention_mask: Tensor | None, scaling: float,
           plan: LayoutPlan | None, dropout: float = 0.0, **kwargs) -> tuple[Tensor, Tensor | None]:
    """The plan's kernel, or transformers' ``modeling_gemma.eager_attention_forward`` (pi05's) without one.

    Returns (attn_output (B, Tq, H, D), attn_weights or None), eager_attention_forward's pair."""
    if plan is None:
        from transformers.models.gemma import modeling_gemma

        check_eager_mask(query, attention_mask)
        return modeling_gemma.eager_attention_forward(
            module, query, key, value, attention_mask, scaling, dropout=dropout, **kwargs
        )
    check_plan(plan, query, key)
    return plan.attend(module, query, key, value, attention_mask, scaling, dropout=dropout)


def dispatch_attention(module, query, key, value, attention_mask, scaling=None, dropout=0.0, block_plan=None,
                       **kwargs):
    """eager_attention_forward's signature plus ``block_plan`` (any kernel's LayoutPlan, or None: eager).

    ``block_plan`` reaches here as a keyword of the language model's forward, which transformers' GemmaAttention
    (via LeRobot's PiGemma decoder layers) hands on to its attention interface."""
    if scaling is None:
        scaling = module.scaling
    return attend(module, query, key, value, attention_mask, scaling, block_plan, dropout=dropout, **kwargs)


def joint_attention(self_attn, query, key, value, attention_mask, scaling, part: str,
                    plan: LayoutPlan | None = None) -> Tensor:
    """pi05's ``attention_fn`` hook of the joint layer (``modeling_pi05.compute_layer_complete``'s ``attend``).

    ``part`` is "vlm"/"action" only under knowledge insulation, whose split rows no plan describes: eager there,
    over the full layout mask that TemporalFlowPytorch.attention_mask_4d then passes."""
    return attend(self_attn, query, key, value, attention_mask, scaling, plan if part == "all" else None)[0]


_INSTALLED = False


def install() -> None:
    """Register the plan-aware kernel with transformers' public AttentionInterface (idempotent).

    The caller sets ``KERNEL_NAME`` where pi05 sets "eager" (modeling_pi05.py sample_actions / denoise_step)."""
    global _INSTALLED
    if _INSTALLED:  # entered on every forward and denoising step: nothing to redo
        return
    from transformers import AttentionInterface

    AttentionInterface.register(KERNEL_NAME, dispatch_attention)
    _INSTALLED = True
