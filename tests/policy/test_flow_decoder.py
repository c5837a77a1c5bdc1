"""Flow decoders D8/D15 (eq. filmdecoder) and the masked Huber loss (eq. temploss)."""

import torch
import torch.nn.functional as F

from lerobot_temporalflow.temporal import FlowDecoder, masked_flow_loss


def test_decoder_is_pointwise_film_then_mlp():
    torch.manual_seed(0)
    dec = FlowDecoder(width=8, hidden=16)
    torch.nn.init.normal_(dec.film_gamma.weight), torch.nn.init.normal_(dec.film_beta.weight)
    v, z = torch.randn(2, 256, 8), torch.randn(2, 8)
    out = dec(v, z)
    assert out.shape == (2, 256, 2)
    h = F.layer_norm(v, (8,), dec.norm.weight, dec.norm.bias) * (1 + dec.film_gamma(z)[:, None]) + dec.film_beta(z)[:, None]
    torch.testing.assert_close(out, dec.out(F.gelu(dec.hidden(h))), rtol=0, atol=0)
    # pointwise: permuting patches permutes the output (no convolution, no mixing across patches)
    perm = torch.randperm(256)
    torch.testing.assert_close(dec(v[:, perm], z), out[:, perm], rtol=0, atol=0)


def test_film_starts_as_identity_modulation():
    dec = FlowDecoder(width=8, hidden=4)
    v = torch.randn(1, 5, 8)
    torch.testing.assert_close(dec(v, torch.randn(1, 8)), dec(v, torch.randn(1, 8)))


def test_masked_huber_matches_hand_computation_and_ignores_masked_patches():
    pred = torch.tensor([[[0.0, 0.0], [1.0, 1.0], [5.0, -5.0]]])
    target = torch.tensor([[[0.1, -0.1], [1.0, 1.0], [0.0, 0.0]]])
    mask = torch.tensor([[1.0, 1.0, 0.0]])
    loss, valid = masked_flow_loss(pred, target, mask, delta=0.05, eps=0.0)
    # patch 0: |err| = 0.1 > delta -> delta * (|e| - delta / 2) = 0.05 * 0.075 per coord; patch 1: 0; patch 2 masked.
    assert valid.item() == 2
    torch.testing.assert_close(loss, torch.tensor([0.05 * 0.075 / 2]))


def test_all_masked_sample_gives_zero_not_nan():
    loss, valid = masked_flow_loss(torch.randn(2, 4, 2), torch.randn(2, 4, 2), torch.zeros(2, 4), delta=0.02)
    assert torch.equal(loss, torch.zeros(2)) and torch.equal(valid, torch.zeros(2))
