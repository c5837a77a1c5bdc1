"""The paper's model pieces in plain torch (no LeRobot imports): attention layout, temporal tokens, flow decoders."""

from .attention_layout import GROUP_NAMES, HISTORY_MODES, TokenGroup, build_attention_mask, group_names
from .flow_decoder import FlowDecoder, masked_flow_loss
from .temporal_tokens import TemporalTokens

__all__ = [
    "GROUP_NAMES",
    "HISTORY_MODES",
    "TokenGroup",
    "build_attention_mask",
    "group_names",
    "FlowDecoder",
    "masked_flow_loss",
    "TemporalTokens",
]
