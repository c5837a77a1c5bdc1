"""One comparison for "equal up to floating-point summation order".

Two kernels that sum the same terms in another order (block-sparse vs eager attention, a split vs an unsplit call,
a pruned vs a whole KV cache) agree to a few ulps of the magnitude they compute, not to an absolute 1e-6: at a loss of
7.9 one fp32 ulp is 4.8e-7, so three ulps already fail an absolute 1e-6 (issue 30 §1), and which order a CPU picks
(AVX2, AVX-512, NEON widths, OpenMP split) is not ours to fix. The bound is therefore ``ulps`` units of the dtype's
epsilon times the largest magnitude compared. Relative to the tensor's largest value, not per element: an element
that is a difference of larger terms carries the rounding of those terms, not of its own small value.

A real difference (a wrong mask, another weight, a dropped term) moves values by orders of magnitude more than this
budget; tests/test_numerics.py shows the comparison catches one.
"""

from __future__ import annotations

import torch

# Ulps of the largest magnitude (eps * scale). Measured on a 2-core AMD EPYC (AVX2), the largest summation-order
# differences the suite compares: 9.4 (knowledge insulation's flow predictions, block_sparse), 2.0 (velocities,
# attention outputs), 0.8 (gradients, at the model's gradient scale). 64 leaves ~7x room for other vector widths and
# reduction splits and is 7.6e-6 relative: a real change of 2e-5 is refused (tests/policy/test_equalities.py).
SUMMATION_ORDER_ULPS = 64


def magnitude(*tensors) -> float:
    """The largest |value| over tensors (e.g. every parameter's gradient: see assert_equal_up_to_summation_order)."""
    return max((t.detach().abs().max().item() for t in tensors if t.numel()), default=0.0)


def summation_order_bound(got: torch.Tensor, want: torch.Tensor, ulps: int = SUMMATION_ORDER_ULPS,
                          scale: float | None = None) -> float:
    """The largest |got - want| that summation order alone explains: ulps * eps(dtype) * scale, the scale being
    max(|got|, |want|) unless given."""
    dtype = torch.promote_types(got.dtype, want.dtype)
    return ulps * torch.finfo(dtype).eps * (magnitude(got, want) if scale is None else scale)


def assert_equal_up_to_summation_order(got, want, *, ulps: int = SUMMATION_ORDER_ULPS, scale: float | None = None,
                                       what: str = "") -> float:
    """got == want but for fp summation order (module docstring); returns max |got - want| in ulps of the scale.

    ``scale``: the magnitude the rounding is relative to, when it is not the compared values' own. A quantity that is
    zero in exact arithmetic (the gradient of an attention key bias: softmax ignores a per-row constant) is rounding
    residue of the terms that cancelled in it; compare a model's gradients at the scale of all of them
    (``magnitude(*grads)``). Scalars (a loss's .item()) are compared as fp32, the dtype they were computed in."""
    got = torch.as_tensor(got, dtype=torch.float32) if not torch.is_tensor(got) else got
    want = torch.as_tensor(want, dtype=torch.float32) if not torch.is_tensor(want) else want
    assert got.shape == want.shape, f"{what}: shape {tuple(got.shape)} != {tuple(want.shape)}"
    assert bool(torch.isfinite(got).all()) and bool(torch.isfinite(want).all()), f"{what}: non-finite values"
    diff = (got.detach().double() - want.detach().double()).abs().max().item() if got.numel() else 0.0
    bound = summation_order_bound(got, want, ulps, scale)
    unit = bound / ulps if bound else 0.0
    assert diff <= bound, (
        f"{what}: max |difference| {diff:.3g} exceeds {ulps} ulps of the scale ({bound:.3g}); "
        f"{diff / unit if unit else float('inf'):.1f} ulps is more than summation order explains")
    return diff / unit if unit else 0.0
