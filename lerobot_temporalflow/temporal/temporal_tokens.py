"""History-frame identity embeddings, the invalid-history embedding and the learnable queries q8/q15
(paper eq. prefix)."""

from __future__ import annotations

import torch
from torch import nn


class TemporalTokens(nn.Module):
    """Learned parameters that turn cached SigLIP features into the temporal part of the prefix.

    frame_embed[i]: frame-identity embedding added to every patch of history frame i (only V15, V8 get one; P_std
    stays exactly pi05's). invalid_embed[i]: added on top when that frame is missing at an episode start (LeRobot
    clamps to the first frame and marks it ``_is_pad``), so the model is told the frame is a repeat.
    queries[j]: q8 / q15.
    """

    def __init__(self, width: int, num_history: int, num_queries: int, init_std: float = 0.02):
        super().__init__()
        self.frame_embed = nn.Parameter(torch.randn(num_history, width) * init_std)
        self.invalid_embed = nn.Parameter(torch.randn(num_history, width) * init_std)
        self.queries = (nn.Parameter(torch.randn(num_queries, width) * init_std) if num_queries else None)

    def history_tokens(self, features: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
        """features (B, H, N, D) embedded history frames in prefix order; is_pad (B, H) bool -> (B, H, N, D).

        Frame by frame through ``frame_tokens``: the full pass and the background pass (one frame at a time) run the
        very same computation, in the features' own dtype, so their tokens are equal bit for bit in any precision."""
        return torch.stack([self.frame_tokens(features[:, i], i, is_pad[:, i]) for i in range(features.shape[1])], 1)

    def frame_tokens(self, features: torch.Tensor, index: int, is_pad: torch.Tensor) -> torch.Tensor:
        """One history frame in its role: features (B, N, D) of frame ``index`` (prefix order), is_pad (B,) bool
        -> (B, N, D), in the features' dtype."""
        embed = self.frame_embed[index] + is_pad[:, None].to(self.frame_embed.dtype) * self.invalid_embed[index]  # (B, D)
        return features + embed[:, None, :].to(features.dtype)

    def query_tokens(self, batch_size: int, dtype: torch.dtype) -> torch.Tensor:
        """(B, Q, D)."""
        return self.queries.to(dtype)[None].expand(batch_size, -1, -1)
