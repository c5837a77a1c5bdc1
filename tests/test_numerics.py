"""tests/numerics.py: the summation-order comparison admits reordered sums at any magnitude and still catches a real
difference (issue 30 §1)."""

import pytest
import torch

from tests.numerics import SUMMATION_ORDER_ULPS, assert_equal_up_to_summation_order, magnitude


def test_three_ulps_at_a_loss_of_eight_is_summation_order():
    """The case that failed an absolute 1e-6 on a 2-core AVX2 machine: 2 of 2048 elements 3 fp32 ulps apart at ~7.9."""
    want = torch.rand(2, 16, 64, generator=torch.Generator().manual_seed(0)) * 7.9
    got = want.clone().flatten()
    for i in (5, 1000):
        got[i] = want.flatten()[i] * (1 + 3 * torch.finfo(torch.float32).eps)
    got = got.view_as(want)
    assert (got - want).abs().max().item() > 1e-6  # what the old absolute tolerance refused
    assert assert_equal_up_to_summation_order(got, want) <= 4


def test_the_same_sum_in_other_orders_passes():
    x = torch.randn(4096, generator=torch.Generator().manual_seed(1)) * 100
    forward = x.sum()
    for other in (x.flip(0).sum(), x.view(64, 64).sum(0).sum(), x.view(64, 64).t().sum(0).sum(), x[x.argsort()].sum()):
        assert_equal_up_to_summation_order(other, forward)


@pytest.mark.parametrize("relative", [1e-3, 2e-5])
def test_an_injected_difference_is_caught(relative):
    want = torch.randn(2048, generator=torch.Generator().manual_seed(2))
    got = want.clone()
    got[17] += relative * magnitude(want)  # one element, a real (if small) change
    with pytest.raises(AssertionError, match="more than summation order explains"):
        assert_equal_up_to_summation_order(got, want, what="injected")
    assert relative * magnitude(want) > SUMMATION_ORDER_ULPS * torch.finfo(torch.float32).eps * magnitude(want)


def test_a_zero_gradient_is_compared_at_the_given_scale():
    """A gradient that is 0 in exact arithmetic holds only rounding residue: its own magnitude is no scale."""
    residue_a, residue_b = torch.tensor([2e-11, -1e-16]), torch.tensor([-1e-11, 3e-16])
    with pytest.raises(AssertionError):
        assert_equal_up_to_summation_order(residue_a, residue_b)
    assert_equal_up_to_summation_order(residue_a, residue_b, scale=0.5)  # the model's gradients are ~0.5
    with pytest.raises(AssertionError):
        assert_equal_up_to_summation_order(torch.tensor([1e-4, 0.0]), residue_b, scale=0.5)


def test_non_finite_values_never_compare_equal():
    with pytest.raises(AssertionError, match="non-finite"):
        assert_equal_up_to_summation_order(torch.tensor([float("nan")]), torch.tensor([float("nan")]))
