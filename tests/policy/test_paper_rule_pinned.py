"""The paper's two-offset layouts, pinned bit for bit as the literal per-mode table (attention_layout._RULES, before
the offsets became data) computed them: the may-attend matrix of every pass of every mode, and the block plan that
fixes block_sparse's summation order (so a checkpoint computes bitwise what it computed before).

The data below was printed by the code of main 22e13db (the literal _RULES table); the rule that replaced it must
reproduce every bit of it."""

import hashlib

import pytest
import torch

from lerobot_temporalflow.temporal.attention_layout import build_cross_mask
from lerobot_temporalflow.temporal.block_attention import BlockSparseKernel
from lerobot_temporalflow.temporal.history_frames import HistoryFrames
from lerobot_temporalflow.temporal.sequence_plan import SequencePlan
from tests.policy.tiny import tiny_config

# row group -> the groups it reads, by name, as the literal table said (for the groups a mode lays out)
PAPER_RULES = {
    "queries": {"V0": "V0 L", "L": "V0 L", "V15": "V15", "V8": "V8", "q8": "V0 L V8 q8",
                "q15": "V0 L V15 V8 q8 q15", "action": "V0 L q8 q15 action"},
    "q8_only": {"V0": "V0 L", "L": "V0 L", "V8": "V8", "q8": "V0 L V8 q8", "action": "V0 L q8 action"},
    "q15_only": {"V0": "V0 L", "L": "V0 L", "V15": "V15", "V8": "V8", "q15": "V0 L V15 V8 q15",
                 "action": "V0 L q15 action"},
    "multi_frame": {"V0": "V0 L", "L": "V0 L", "V15": "V15", "V8": "V8", "action": "V0 L V15 V8 action"},
    "none": {"V0": "V0 L", "L": "V0 L", "action": "V0 L action"},
}
PAPER_RULES["mem"] = PAPER_RULES["none"]

# mode -> pass -> sha256 (first 16 hex) of (its rows' and columns' names, its may-attend bits, its block plan)
PINNED = {
    'queries': {'training': 'cf4aaae267c9d411',
                 'prefix': '0a0cfd4c21bf7c4d',
                 'cached': '99e1656edd490c1b',
                 'frame 15': '7f08ef93f0ae9f13',
                 'frame 8': '2e2d3622e75c39cc',
                 'denoise prefix': '0acf30207617c5e1',
                 'denoise prefix readable': '370134992d1d9d3f',
                 'denoise cached': '1a141fa037af57c0'},
    'q8_only': {'training': 'ad1785f5fdc82c6f',
                 'prefix': '010a7eb77397abc7',
                 'cached': '1b2895dbf9fc9d72',
                 'frame 8': '2e2d3622e75c39cc',
                 'denoise prefix': '823424b8505dc3d1',
                 'denoise prefix readable': '5a9c9cc14c9dfca8',
                 'denoise cached': '20400e3f1198b1b2'},
    'q15_only': {'training': '988cebd51da37124',
                  'prefix': 'bf81f72fb00a6ce9',
                  'cached': 'b7aca94679bf84c7',
                  'frame 15': '7f08ef93f0ae9f13',
                  'frame 8': '2e2d3622e75c39cc',
                  'denoise prefix': '44407f9452436816',
                  'denoise prefix readable': 'e79f6889b456ddb9',
                  'denoise cached': '03e9620c2c0c616e'},
    'multi_frame': {'training': '639a050cffd381b3',
                     'prefix': '6852b6e31d1dc71a',
                     'cached': 'debb4b229eb43e35',
                     'frame 15': '7f08ef93f0ae9f13',
                     'frame 8': '2e2d3622e75c39cc',
                     'denoise prefix': '8d74829f414c5276',
                     'denoise cached': '39cddb04f164df85'},
    'none': {'training': '35d2f858ceef8e4b',
              'prefix': '949aeb48550a2334',
              'cached': '949aeb48550a2334',
              'denoise prefix': '7f24039e837fa7df'},
    'mem': {'training': '35d2f858ceef8e4b',
             'prefix': '949aeb48550a2334',
             'cached': '949aeb48550a2334',
             'denoise prefix': '7f24039e837fa7df'},
}


def plan_of(mode: str) -> SequencePlan:
    cfg = tiny_config(history_mode=mode, **(dict(use_visual_memory=True, memory_frames=3, memory_stride=8,
                                                 memory_temporal_attention_every=1) if mode == "mem" else {}))
    frames = HistoryFrames.from_config(cfg) if cfg.uses_history else None
    return SequencePlan(frames=frames, n_cameras=2, tokens_per_frame=3, tokenizer_max_length=4, chunk_size=3,
                        mode=mode, kernel=BlockSparseKernel())


def names(plan: SequencePlan, layout) -> list[str]:
    return plan.names(layout) if hasattr(plan, "names") else layout.names()


def allowed(plan: SequencePlan, rows, cols) -> torch.Tensor:
    rule = getattr(plan, "rule", plan.mode)
    ones = lambda layout: torch.ones(1, len(layout), dtype=torch.bool)  # noqa: E731
    return build_cross_mask(rows, ones(rows), cols, ones(cols), rule)[0]


def fingerprint(plan: SequencePlan, name: str) -> str:
    p = plan.passes[name]
    blocks = plan.kernel_plan(name, "cpu").blocks
    text = repr((names(plan, p.rows), names(plan, p.cols), allowed(plan, p.rows, p.cols).flatten().tolist(),
                 [(b.rows, b.cols if isinstance(b.cols, slice) else b.cols.tolist()) for b in blocks]))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@pytest.mark.parametrize("mode", list(PAPER_RULES))
def test_every_pass_reads_what_the_literal_table_said(mode):
    plan = plan_of(mode)
    for p in plan.passes.values():
        rows, cols = names(plan, p.rows), names(plan, p.cols)
        bits = allowed(plan, p.rows, p.cols)
        for i, row in enumerate(rows):
            expected = PAPER_RULES[mode][row].split()
            assert [c in expected for c in cols] == bits[i].tolist(), (mode, p.name, row)


@pytest.mark.parametrize("mode", list(PAPER_RULES))
def test_every_pass_and_its_block_plan_are_bitwise_the_pinned_ones(mode):
    plan = plan_of(mode)
    assert {name: fingerprint(plan, name) for name in plan.passes} == PINNED[mode]
