"""A checkpoint made by earlier code (tests/fixtures/reference_checkpoint, made by make_reference_checkpoint.py at
the commit its reference.json names) loads and computes what it computed then: the training losses and decoded flow at
fixed draws, and the sampled action chunk from fixed noise. Bitwise where this CPU sums in the order of the one that
made it (same vector capability and thread count), else up to summation order (tests/numerics.py)."""

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from tests.numerics import assert_equal_up_to_summation_order
from tests.policy.make_reference_checkpoint import TASK_KEY, fixed_draws, machine

REFERENCE = Path(__file__).parents[1] / "fixtures" / "reference_checkpoint"


def load_reference():
    """The kept checkpoint, its batch through its own preprocessor and the fixed draws."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_temporalflow import TemporalFlowPolicy

    policy = TemporalFlowPolicy.from_pretrained(REFERENCE)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(REFERENCE))
    kept = json.loads((REFERENCE / "reference.json").read_text())
    batch = pre({**load_file(str(REFERENCE / "batch.safetensors")), **kept["strings"]})
    noise, time = fixed_draws(len(kept["strings"][TASK_KEY]), policy.config.chunk_size, policy.config.max_action_dim)
    return policy, batch, noise, time, kept


@pytest.fixture(scope="module")
def computed():
    policy, batch, noise, time, kept = load_reference()
    policy.train()
    losses = policy.losses(batch, noise=noise, time=time)
    policy.eval()
    with torch.no_grad():
        chunk = policy.predict_action_chunk(batch, noise=noise)
    got = {"action_per_sample": losses.action_per_sample.detach(), "chunk": chunk}
    got.update({f"flow_{rho}": term.loss.detach() for rho, term in losses.flow.items()})
    got.update({f"predicted_flow_{rho}": flow.detach() for rho, flow in losses.predicted_flow.items()})
    return got, load_file(str(REFERENCE / "reference.safetensors")), kept


def test_the_reference_checkpoint_computes_what_it_computed_when_saved(computed):
    got, want, kept = computed
    assert got.keys() == want.keys() and {"flow_8", "flow_15", "predicted_flow_8", "chunk"} <= set(want)
    same_machine = kept["cpu"] == machine()
    for key in want:
        assert got[key].shape == want[key].shape, key
        if same_machine:
            assert torch.equal(got[key], want[key]), f"{key}: not bitwise equal on the CPU that made the reference"
        else:
            assert_equal_up_to_summation_order(got[key], want[key], what=key)
    print(f"compared {sorted(want)} {'bitwise' if same_machine else 'up to summation order'} against "
          f"{kept['made_by_commit']}'s reference")


def test_the_comparison_refuses_a_changed_checkpoint(computed):
    """The comparison can fail: one parameter of the decoders moved by 1e-3 changes the decoded flow."""
    _, want, _ = computed
    policy, batch, noise, time, _ = load_reference()
    with torch.no_grad():
        next(policy.model.temporal.decoders["flow_8"].parameters()).add_(1e-3)
    policy.train()
    moved = policy.losses(batch, noise=noise, time=time).predicted_flow[8].detach()
    with pytest.raises(AssertionError):
        assert_equal_up_to_summation_order(moved, want["predicted_flow_8"], what="predicted flow, moved decoder")
