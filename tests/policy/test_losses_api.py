"""TemporalFlowPolicy.losses (issue 33, item 4): the objective's terms as tensors, read back nowhere; forward reduces
them as before and reads its whole report back in one transfer, no more read-backs per training step than LeRobot's
PI05Policy.forward makes."""

from __future__ import annotations

import pytest
import torch

from lerobot_temporalflow.modeling_temporalflow import TrainingLosses
from tests.policy.readback import counted_read_backs, no_read_back
from tests.policy.tiny import drawn, make_policy_and_processors, make_tiny_pi05_policy, training_batch


@pytest.fixture(scope="module")
def queries(tiny_dataset):
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, history_mode="queries")
    yield policy, pre(training_batch(tiny_dataset, policy.config))
    policy.close()


@pytest.fixture(scope="module")
def single_frame(tiny_dataset):
    """temporalflow without history and a genuine PI05Policy (pi05's own forward), on the same single-frame batch."""
    ours, pre, _ = make_policy_and_processors(tiny_dataset.meta, history_mode="none")
    yield ours, make_tiny_pi05_policy(tiny_dataset.meta), pre(training_batch(tiny_dataset, ours.config))
    ours.close()


def matched_draw(policy, batch, seed=5):
    actions = policy.prepare_action(batch)
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(actions.shape, generator=generator), torch.rand(actions.shape[0], generator=generator)


def training_step_read_backs(policy, batch):
    """The read-backs of one lerobot-train step's policy work: forward in train mode and the backward."""
    policy.train()
    loss, _ = policy.forward(batch)  # any first-call planning happens outside the count
    loss.backward()
    policy.zero_grad()
    with counted_read_backs() as calls:
        loss, _ = policy.forward(batch)
        loss.backward()
    policy.zero_grad()
    return calls


def assert_one_read_back(calls):
    assert dict(calls) == {"tolist": 1}, f"forward's report should reach the host in one transfer, saw {dict(calls)}"


# (a) --------------------------------------------------------------------------------------------------------------
def test_a_training_step_reads_back_no_more_than_pi05(queries, single_frame):
    ours_none, pi05, single_batch = single_frame
    pi05_calls = training_step_read_backs(pi05, single_batch)
    assert sum(pi05_calls.values()) >= 1  # the probe sees pi05's own report (loss_per_dim, loss)
    for policy, batch in (queries, (ours_none, single_batch)):
        calls = training_step_read_backs(policy, batch)
        assert sum(calls.values()) <= sum(pi05_calls.values()), (policy.config.history_mode, dict(calls),
                                                                  dict(pi05_calls))
        assert_one_read_back(calls)


# (b) --------------------------------------------------------------------------------------------------------------
def test_losses_reads_nothing_back_and_forward_reduces_them_exactly(queries):
    policy, batch = queries
    cfg = policy.config
    noise, time = matched_draw(policy, batch)
    policy.train()
    with no_read_back():
        terms = policy.losses(batch, noise, time)
    assert isinstance(terms, TrainingLosses)
    assert list(terms.flow) == list(cfg.query_offsets) == [8, 15]
    assert terms.action_per_sample.shape == (4,) and terms.action_per_dim.shape == (6,)
    assert all(t.loss.shape == t.valid_patches.shape == (4,) and t.patches == 4 * 256 for t in terms.flow.values())

    with drawn(policy.model, noise, time):
        per_sample, _ = policy.forward(batch, reduction="none")
        loss, info = policy.forward(batch)
    temp = terms.temporal_per_sample
    assert torch.equal(temp, (terms.flow[8].loss + terms.flow[15].loss) / 2)
    assert torch.equal(per_sample, terms.action_per_sample + cfg.flow_loss_weight * temp)
    assert torch.equal(loss, terms.action + cfg.flow_loss_weight * temp.mean())
    # the logged values are the terms' reductions, exactly (the same fp32 ops as forward)
    assert info["loss_per_dim"] == terms.action_per_dim.tolist()
    assert info["action_loss"] == terms.action.item()
    for rho, term in terms.flow.items():
        assert info[f"flow_loss_{rho}"] == term.loss.mean().item()
    assert info["flow_loss"] == temp.mean().item()
    valid = sum(t.valid_patches.sum().item() for t in terms.flow.values())
    assert info["flow_valid_fraction"] == valid / sum(t.patches for t in terms.flow.values())
    assert info["loss"] == loss.item()


def test_losses_per_sample_action_loss_is_forwards_and_pi05s(single_frame):
    """Without a flow term forward(reduction="none") is the per-sample action loss itself; pi0.5's own forward
    (same weights, same draw) gives it too, up to the attention kernel's fp32 summation order."""
    from tests.numerics import assert_equal_up_to_summation_order

    ours, pi05, batch = single_frame
    pi05.load_state_dict(ours.state_dict(), strict=True)
    noise, time = matched_draw(ours, batch)
    ours.train()
    pi05.train()
    terms = ours.losses(batch, noise, time)
    assert terms.flow == {} and terms.temporal_per_sample is None and terms.predicted_flow == {}
    with drawn(ours.model, noise, time):
        per_sample, info = ours.forward(batch, reduction="none")
    assert torch.equal(per_sample, terms.action_per_sample)
    assert info["loss"] == terms.action_per_sample.mean().item()
    with drawn(pi05.model, noise, time):
        pi05_per_sample, _ = pi05.forward(batch, reduction="none")
    assert_equal_up_to_summation_order(terms.action_per_sample, pi05_per_sample, what="per-sample action loss")


def test_losses_evaluation_switches(queries):
    """sample_rtc_prefix=False scores every step; flow_loss=False with decode_flow=True decodes without labels
    (what the diagnostics use); scoring without decoding is refused."""
    policy, batch = queries
    noise, time = matched_draw(policy, batch)
    unlabelled = {k: v for k, v in batch.items() if "temporal_flow" not in k}
    terms = policy.losses(unlabelled, noise, time, sample_rtc_prefix=False, flow_loss=False, decode_flow=True)
    assert terms.flow == {} and sorted(terms.predicted_flow) == [8, 15]
    assert terms.history is not None and terms.history.features.shape[:2] == (4, 2)
    with pytest.raises(ValueError, match="needs decode_flow"):
        policy.losses(batch, noise, time, flow_loss=True, decode_flow=False)


# (c) --------------------------------------------------------------------------------------------------------------
def test_the_count_catches_one_extra_read_back(queries, monkeypatch):
    policy, batch = queries
    real_losses = policy.losses

    def losses_with_an_extra_item(*args, **kwargs):
        terms = real_losses(*args, **kwargs)
        terms.action.item()  # the deliberate extra read-back
        return terms

    monkeypatch.setattr(policy, "losses", losses_with_an_extra_item)
    calls = training_step_read_backs(policy, batch)
    assert dict(calls) == {"tolist": 1, "item": 1}
    with pytest.raises(AssertionError, match="one transfer"):
        assert_one_read_back(calls)
    with counted_read_backs() as calls:  # and the probe itself counts one
        torch.ones(()).item()
    assert dict(calls) == {"item": 1}
