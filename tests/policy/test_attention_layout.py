"""The directed mask (eq. querymask, jointattn): exactly the documented may-attend sets, nothing more."""

import pytest
import torch

from lerobot_temporalflow.temporal import TokenGroup, build_attention_mask, group_names
from lerobot_temporalflow.temporal.attention_layout import rule_matrix

G = TokenGroup
LAYOUT = [G.IMAGE] * 3 + [G.LANGUAGE] * 3 + [G.HISTORY_15] * 2 + [G.HISTORY_8] * 2 + [G.QUERY_8, G.QUERY_15] + [G.ACTION] * 2


def reads(allowed, groups, row_group):
    rows = [i for i, g in enumerate(groups) if g == row_group]
    cols = allowed[0, rows].any(0)
    return {G(int(groups[j])) for j in range(len(groups)) if cols[j]}


def test_queries_mode_reads_exactly_the_paper_sets():
    groups = torch.tensor([int(g) for g in LAYOUT])
    allowed = build_attention_mask(groups, torch.ones(1, len(LAYOUT), dtype=torch.bool), "queries")
    assert reads(allowed, groups, G.IMAGE) == {G.IMAGE, G.LANGUAGE}
    assert reads(allowed, groups, G.LANGUAGE) == {G.IMAGE, G.LANGUAGE}
    assert reads(allowed, groups, G.QUERY_8) == {G.LANGUAGE, G.HISTORY_8, G.IMAGE, G.QUERY_8}
    assert reads(allowed, groups, G.QUERY_15) == {G.LANGUAGE, G.HISTORY_15, G.HISTORY_8, G.IMAGE, G.QUERY_8, G.QUERY_15}
    assert reads(allowed, groups, G.ACTION) == {G.IMAGE, G.LANGUAGE, G.QUERY_8, G.QUERY_15, G.ACTION}
    assert reads(allowed, groups, G.HISTORY_8) == {G.HISTORY_8}
    assert reads(allowed, groups, G.HISTORY_15) == {G.HISTORY_15}


def test_q8_to_q15_is_one_way():
    rule = rule_matrix("queries")
    assert rule[G.QUERY_15, G.QUERY_8] and not rule[G.QUERY_8, G.QUERY_15]


@pytest.mark.parametrize("mode", ["queries", "q8_only", "q15_only"])
def test_actions_never_attend_to_history_patches(mode):
    rule = rule_matrix(mode)
    assert not rule[G.ACTION, G.HISTORY_8] and not rule[G.ACTION, G.HISTORY_15]
    for hist in (G.HISTORY_8, G.HISTORY_15, G.QUERY_8, G.QUERY_15, G.ACTION):  # P_std never reads new tokens
        assert not rule[G.IMAGE, hist] and not rule[G.LANGUAGE, hist]


def test_multi_frame_actions_read_raw_history():
    rule = rule_matrix("multi_frame")
    assert rule[G.ACTION, G.HISTORY_8] and rule[G.ACTION, G.HISTORY_15]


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
    assert group_names(torch.tensor([0, 1, 2, 3, 4, 5, 6])) == ["V0", "L", "V15", "V8", "q8", "q15", "action"]
