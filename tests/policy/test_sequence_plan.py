"""The static sequence plan (temporal/sequence_plan.py): every pass's layout from the config, made once."""

import pytest
import torch

from lerobot_temporalflow.temporal import TokenGroup
from lerobot_temporalflow.temporal.block_attention import BlockSparseKernel, plan_blocks
from lerobot_temporalflow.temporal.history_frames import HistoryFrame, HistoryFrames
from lerobot_temporalflow.temporal.sequence_plan import SequencePlan
from tests.policy.tiny import make_policy_and_processors, training_batch

G = TokenGroup
# the paper's pair (15, 8): V15 in slot 0, V8 in slot 1 (temporal/history_frames.py)
V15, V8, Q15, Q8 = G.PATCH(0), G.PATCH(1), G.QUERY(0), G.QUERY(1)
N = 4  # tokens per frame
FRAMES = HistoryFrames((HistoryFrame(15, 0, V15, Q15), HistoryFrame(8, 1, V8, Q8)),
                       (8, 15))


def plan(mode="queries", frames=FRAMES, n_cameras=2, max_len=5, chunk=3):
    return SequencePlan(frames=frames, n_cameras=n_cameras, tokens_per_frame=N, tokenizer_max_length=max_len,
                        chunk_size=chunk, mode=mode, kernel=BlockSparseKernel())


def test_the_queries_plan_lays_out_every_pass():
    p = plan()
    std = [G.IMAGE] * 8 + [G.LANGUAGE] * 5
    assert p.std.groups == tuple(std)
    assert p.prefix.groups == tuple(std + [V15] * N + [V8] * N + [Q8, Q15])
    assert p.passes["training"].rows == p.passes["training"].cols == p.prefix + p.actions
    assert p.actions.groups == (G.ACTION,) * 3
    assert p.frame_pass(15).rows.groups == (V15,) * N and p.frame_pass(8).cols.groups == (V8,) * N
    # the replan on cached history: history columns first, rows P_std and the queries
    assert p.cached_rows.groups == tuple(std + [Q8, Q15])
    assert p.cached_cols.groups == tuple([V15] * N + [V8] * N + std + [Q8, Q15])
    # actions never read V8/V15 (eq. jointattn): the full prefix keeps P_std + queries (an index), the cached a slice
    full, cached = p.readable["prefix"], p.readable["cached"]
    assert full.layout.groups == cached.layout.groups == tuple(std + [Q8, Q15])
    assert full.kept == tuple(range(13)) + (21, 22) and not full.contiguous
    assert cached.kept == tuple(range(8, 23)) and cached.contiguous
    assert p.readable_index("prefix").tolist() == list(full.kept)
    assert p.denoise_pass(full.layout).cols == full.layout + p.actions
    assert p.std_columns(p.cached_cols).tolist() == [False] * 8 + [True] * 13 + [False] * 2
    # RoPE: slot k of the appended block at len(P_std) + k
    assert p.temporal_position_ids.tolist() == list(range(13, 23))
    assert p.temporal_positions(range(4, 8), 2).tolist() == [list(range(17, 21))] * 2


def test_a_kernel_plan_is_made_once_per_pass_and_equals_a_fresh_one():
    p = plan()
    for name, step in p.passes.items():
        kept = p.kernel_plan(name, "cpu")
        assert p.kernel_plan(name, "cpu") is kept
        fresh = plan_blocks(step.rows, step.cols, "queries")
        assert [(b.rows, b.cols if isinstance(b.cols, slice) else b.cols.tolist()) for b in kept.blocks] == \
            [(b.rows, b.cols if isinstance(b.cols, slice) else b.cols.tolist()) for b in fresh.blocks]


@pytest.mark.parametrize("mode", ["multi_frame", "none"])
def test_modes_whose_actions_read_every_prefix_column(mode):
    p = plan(mode, frames=None if mode == "none" else HistoryFrames(
        tuple(HistoryFrame(f.rho, f.slot, f.patch_group, None) for f in FRAMES.frames), ()))
    assert p.readable["prefix"].layout == p.prefix  # nothing is cut
    assert p.denoise_pass(p.prefix).cols == p.prefix + p.actions
    if mode == "none":
        assert len(p.temporal) == 0 and p.prefix == p.std and not any(n.startswith("frame") for n in p.passes)


def test_a_layout_the_plan_never_made_is_refused():
    p = plan()
    with pytest.raises(ValueError, match="a prefix of 12 tokens that this configuration never lays out"):
        p.denoise_pass(p.prefix[:12])


def test_the_model_plans_at_construction_and_its_checkpoint_holds_no_plan(tiny_dataset):
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta)
    sequence = policy.model.sequence
    assert not [k for k in policy.state_dict() if "sequence" in k]  # non-persistent: checkpoints unchanged
    assert len(sequence.prefix) == sequence.temporal_position_ids[-1] + 1 == len(sequence.std) + 2 * 256 + 2
    batch = pre(training_batch(tiny_dataset, policy.config))
    policy.train()
    policy.forward(batch)
    training_plan = sequence.kernel_plan("training", "cpu")
    policy.forward(batch)
    assert sequence.kernel_plan("training", "cpu") is training_plan
    assert {name for name, _ in sequence._kernel_plans} == {"training"}
    policy.eval()
    with torch.no_grad():
        policy.predict_action_chunk(batch)
    assert {name for name, _ in sequence._kernel_plans} == {"training", "prefix", "denoise prefix readable"}
