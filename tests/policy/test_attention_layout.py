"""The directed mask (eq. querymask, jointattn): exactly the documented may-attend sets, nothing more."""

import pytest
import torch

from lerobot_temporalflow.temporal import TokenGroup, build_attention_mask, group_names
from lerobot_temporalflow.temporal.attention_layout import LayoutRule, rule_matrix
from lerobot_temporalflow.temporal.history_frames import HistoryFrames

G = TokenGroup
# the paper's pair (15, 8): V15 in slot 0, V8 in slot 1 (temporal/history_frames.py)
V15, V8, Q15, Q8 = G.PATCH(0), G.PATCH(1), G.QUERY(0), G.QUERY(1)
LAYOUT = [G.IMAGE] * 3 + [G.LANGUAGE] * 3 + [V15] * 2 + [V8] * 2 + [Q8, Q15] + [G.ACTION] * 2


def reads(allowed, groups, row_group):
    rows = [i for i, g in enumerate(groups) if g == row_group]
    cols = allowed[0, rows].any(0)
    return {int(groups[j]) for j in range(len(groups)) if cols[j]}


def test_queries_mode_reads_exactly_the_paper_sets():
    groups = torch.tensor([int(g) for g in LAYOUT])
    allowed = build_attention_mask(groups, torch.ones(1, len(LAYOUT), dtype=torch.bool), "queries")
    assert reads(allowed, groups, G.IMAGE) == {G.IMAGE, G.LANGUAGE}
    assert reads(allowed, groups, G.LANGUAGE) == {G.IMAGE, G.LANGUAGE}
    assert reads(allowed, groups, Q8) == {G.LANGUAGE, V8, G.IMAGE, Q8}
    assert reads(allowed, groups, Q15) == {G.LANGUAGE, V15, V8, G.IMAGE, Q8, Q15}
    assert reads(allowed, groups, G.ACTION) == {G.IMAGE, G.LANGUAGE, Q8, Q15, G.ACTION}
    assert reads(allowed, groups, V8) == {V8}
    assert reads(allowed, groups, V15) == {V15}


def test_q8_to_q15_is_one_way():
    rule = rule_matrix("queries")
    assert rule[Q15, Q8] and not rule[Q8, Q15]


@pytest.mark.parametrize("mode", ["queries", "q8_only", "q15_only"])
def test_actions_never_attend_to_history_patches(mode):
    rule = rule_matrix(mode)
    assert not rule[G.ACTION, V8] and not rule[G.ACTION, V15]
    for hist in (V8, V15, Q8, Q15, G.ACTION):  # P_std never reads new tokens
        assert not rule[G.IMAGE, hist] and not rule[G.LANGUAGE, hist]


def test_multi_frame_actions_read_raw_history():
    rule = rule_matrix("multi_frame")
    assert rule[G.ACTION, V8] and rule[G.ACTION, V15]


def test_none_mode_equals_pi05_block_causal_mask():
    from lerobot.policies.common.vla_utils import make_att_2d_masks

    groups = torch.tensor([int(G.IMAGE)] * 4 + [int(G.LANGUAGE)] * 5 + [int(G.ACTION)] * 3)
    pad = torch.tensor([[1, 1, 1, 1, 1, 1, 1, 0, 0, 1, 1, 1], [0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1]], dtype=torch.bool)
    att = torch.tensor([0] * 9 + [1, 0, 0])[None].expand(2, -1)
    assert torch.equal(build_attention_mask(groups, pad, "none"), make_att_2d_masks(pad, att))


def test_padding_columns_never_read_and_padding_rows_read_nothing():
    groups = torch.tensor([int(g) for g in LAYOUT])
    pad = torch.ones(2, len(LAYOUT), dtype=torch.bool)
    pad[1, 4:6] = False  # two padded language tokens in row 1
    allowed = build_attention_mask(groups, pad, "queries")
    assert not allowed[1, :, 4:6].any() and not allowed[1, 4:6, :].any()
    assert allowed[0, :, 4:6].any()


def test_unknown_mode_is_an_error():
    with pytest.raises(ValueError, match="history_mode='bogus'"):
        rule_matrix("bogus")


def test_group_names():
    ids = torch.tensor([G.IMAGE, G.LANGUAGE, V15, V8, Q8, Q15, G.ACTION])
    assert group_names(ids, "queries") == ["V0", "L", "V15", "V8", "q8", "q15", "action"]


def test_names_follow_the_offsets():
    rule = LayoutRule.of("queries", HistoryFrames.from_offsets((12, 6, 3), (3, 6, 12)))
    ids = [G.PATCH(0), G.PATCH(1), G.PATCH(2), G.QUERY(2), G.QUERY(1), G.QUERY(0)]
    assert [rule.name(g) for g in ids] == ["V12", "V6", "V3", "q3", "q6", "q12"]


def test_three_offsets_follow_the_paper_rule():
    """q_rho reads P_std and the patches and queries of offsets <= rho; actions P_std and the queries (multi_frame:
    the patches instead); a patch itself; P_std itself."""
    frames = HistoryFrames.from_offsets((12, 6, 3), (3, 6, 12))
    std = {G.IMAGE, G.LANGUAGE}
    v12, v6, v3, q12, q6, q3 = G.PATCH(0), G.PATCH(1), G.PATCH(2), G.QUERY(0), G.QUERY(1), G.QUERY(2)
    reads = LayoutRule.of("queries", frames).may_read()
    assert reads[q3] == std | {v3, q3} and reads[q6] == std | {v6, v3, q6, q3}
    assert reads[q12] == std | {v12, v6, v3, q12, q6, q3}
    assert reads[v6] == {v6} and reads[G.IMAGE] == reads[G.LANGUAGE] == std
    assert reads[G.ACTION] == std | {q12, q6, q3, G.ACTION}
    multi = LayoutRule.of("multi_frame", HistoryFrames.from_offsets((12, 6, 3), ())).may_read()
    assert multi[G.ACTION] == std | {v12, v6, v3, G.ACTION} and q3 not in multi
