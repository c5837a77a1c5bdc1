"""Query-conditioned flow decoders D_rho and the masked Huber loss (paper eq. filmdecoder, temploss)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class FlowDecoder(nn.Module):
    """D_rho(V_rho, z_rho): FiLM of LN(V_rho) by z_rho, then a pointwise Linear-GELU-Linear -> 2 (eq. filmdecoder).

    No convolution or upsampling: every patch is decoded independently, so the spatial layout comes only from the
    patch states themselves. D8 and D15 are separate instances (no shared parameters).
    """

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.film_gamma = nn.Linear(width, width)  # gamma_rho(z)
        self.film_beta = nn.Linear(width, width)  # beta_rho(z)
        self.hidden = nn.Linear(width, hidden)  # W^h, b^h
        self.out = nn.Linear(hidden, 2)  # W^o, b^o
        # Start as a plain (unmodulated) decoder: gamma = beta = 0 so H = LN(V) at init.
        for lin in (self.film_gamma, self.film_beta):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, patch_states: torch.Tensor, query_state: torch.Tensor) -> torch.Tensor:
        """patch_states (B, N, D), query_state (B, D) -> flow (B, N, 2)."""
        z = query_state[:, None, :]  # (B, D) -> (B, 1, D), broadcast over patches
        h = self.norm(patch_states) * (1 + self.film_gamma(z)) + self.film_beta(z)
        return self.out(F.gelu(self.hidden(h)))


def masked_flow_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, delta: float, eps: float = 1e-6
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample L_flow^rho (eq. temploss).

    pred, target (B, N, 2); mask (B, N) in {0, 1}. l_Huber is the mean over the two flow coordinates.
    Returns (loss (B,), number of valid patches (B,)). A sample with no valid patch contributes exactly 0
    (numerator 0, denominator eps), never NaN.
    """
    per_patch = F.huber_loss(pred.float(), target.float(), delta=delta, reduction="none").mean(-1)  # (B, N)
    mask = mask.float()
    valid = mask.sum(-1)
    return (per_patch * mask).sum(-1) / (valid + eps), valid
