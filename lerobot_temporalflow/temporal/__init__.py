"""The paper's model pieces in plain torch: attention layout (and its block-sparse evaluation), temporal tokens,
flow decoders. LeRobot is imported only where attention_kernels.install() routes pi05's attention kernel."""

from .attention_layout import (
    HISTORY_MODES,
    LayoutRule,
    TokenGroup,
    build_attention_mask,
    build_cross_mask,
    group_names,
)
from .flow_decoder import FlowDecoder, masked_flow_loss
from .temporal_tokens import TemporalTokens

__all__ = [
    "HISTORY_MODES",
    "LayoutRule",
    "TokenGroup",
    "build_attention_mask",
    "build_cross_mask",
    "group_names",
    "FlowDecoder",
    "masked_flow_loss",
    "TemporalTokens",
]
