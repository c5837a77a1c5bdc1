"""What the full-size run (benchmarks/full_size_smoke.py) exercised that tiny CI had not, pinned at tiny size."""

import pytest
import torch

from tests.numerics import assert_equal_up_to_summation_order, magnitude
from tests.policy.tiny import make_policy_and_processors, training_batch


def _grads(tiny_dataset, **overrides):
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, **overrides)
    batch = pre(training_batch(tiny_dataset, policy.config, indices=(3, 20)))
    policy.train()
    torch.manual_seed(0)  # same flow-matching noise and time in both runs
    loss, _ = policy.forward(batch)
    loss.backward()
    return loss.detach(), {k: p.grad for k, p in policy.named_parameters() if p.grad is not None}


def test_gradient_checkpointing_with_the_block_sparse_kernel_gives_the_same_gradients(tiny_dataset):
    # pi05 recomputes each joint layer in backward, outside the forward's block_sparse_attention context: the plan
    # used to be read from that context, so the recompute fell back to the dense kernel and torch.utils.checkpoint
    # refused ("A different number of tensors was saved during the original forward and recomputation").
    loss, ref = _grads(tiny_dataset, attention_kernel="block_sparse")
    loss_gc, got = _grads(tiny_dataset, attention_kernel="block_sparse", gradient_checkpointing=True)
    assert torch.equal(loss, loss_gc)  # the forward is the same computation
    assert sorted(ref) == sorted(got)
    scale = magnitude(*ref.values())
    for k in ref:  # recomputation reorders nothing in the maths; float summation order may differ
        assert_equal_up_to_summation_order(got[k], ref[k], scale=scale, what=f"gradient {k}")


@pytest.mark.parametrize("mode", ["queries", "multi_frame"])
def test_bfloat16_trains_and_acts_with_the_temporal_modules(tiny_dataset, mode):
    policy, pre, post = make_policy_and_processors(tiny_dataset.meta, dtype=torch.bfloat16, history_mode=mode,
                                                   gradient_checkpointing=True)
    assert policy.model.paligemma_with_expert.paligemma.model.language_model.layers[0].mlp.up_proj.weight.dtype \
        == torch.bfloat16  # pi05's bf16 layout: the language model in bf16 (vision tower and norms in fp32)
    batch = pre(training_batch(tiny_dataset, policy.config, indices=(3, 20)))
    policy.train()
    loss, info = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is None or torch.isfinite(p.grad).all() for p in policy.parameters())
    policy.eval()
    single = {**batch, "observation.images.head": batch["observation.images.head"][:, -1]}
    with torch.inference_mode():
        action = policy.select_action(single)
    assert action.shape == (2, 6) and action.dtype == torch.float32 and torch.isfinite(action).all()
