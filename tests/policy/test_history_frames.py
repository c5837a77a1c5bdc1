"""One record per history frame, keyed by its offset rho, in every history mode (temporal/history_frames.py)."""

import pytest

from lerobot_temporalflow.configuration_temporalflow import TemporalFlowConfig
from lerobot_temporalflow.temporal import TokenGroup as G
from lerobot_temporalflow.temporal.history_frames import HistoryFrame, HistoryFrames

# the paper's pair (15, 8): V15 in slot 0, V8 in slot 1 (temporal/history_frames.py)
V15, V8, Q15, Q8 = G.PATCH(0), G.PATCH(1), G.QUERY(0), G.QUERY(1)



def frames(mode: str, offsets=(15, 8)) -> HistoryFrames:
    return HistoryFrames.from_config(TemporalFlowConfig(history_mode=mode, history_offsets=offsets))


def test_queries_mode_names_both_frames_and_both_queries():
    f = frames("queries")
    assert f.frames == (HistoryFrame(15, 0, V15, Q15), HistoryFrame(8, 1, V8, Q8))
    assert f.rhos == (15, 8) and f.query_rhos == (8, 15)  # frames long first, queries q8 first (eq. prefix)
    assert f.block_groups(2) == (V15,) * 2 + (V8,) * 2 + (Q8, Q15)
    assert list(f.frame_slots(8, 3)) == [3, 4, 5]


def test_q8_only_has_v8_alone_in_slot_0():
    # the index schemes used to diverge here: V8 is frame 0 of the prefix but offset index 1 of history_offsets
    f = frames("q8_only")
    assert f.frames == (HistoryFrame(8, 0, G.PATCH(0), G.QUERY(0)),)
    assert f.block_groups(1) == (G.PATCH(0), G.QUERY(0)) and list(f.frame_slots(8, 4)) == [0, 1, 2, 3]


def test_q15_only_keeps_v8_without_a_query_and_multi_frame_has_none():
    f = frames("q15_only")
    assert f[8].query_group is None and f[15].query_group is Q15 and f.query_rhos == (15,)
    assert frames("multi_frame").query_rhos == () and frames("multi_frame").rhos == (15, 8)
    assert frames("none").frames == ()


def test_other_offsets_keep_their_roles():
    f = frames("queries", offsets=(20, 6))
    assert (f[20].patch_group, f[6].query_group) == (V15, Q8)  # slots 0 and 1, whatever the offsets


def test_three_offsets_each_have_a_frame_and_a_query():
    f = frames("queries", offsets=(12, 6, 3))
    assert f.rhos == (12, 6, 3) and f.query_rhos == (3, 6, 12)
    assert [(x.slot, x.patch_group, x.query_group) for x in f] == [(s, G.PATCH(s), G.QUERY(s)) for s in range(3)]
    assert f.block_groups(1) == (G.PATCH(0), G.PATCH(1), G.PATCH(2), G.QUERY(2), G.QUERY(1), G.QUERY(0))
    assert f.rule("queries").n_groups == 9
    assert frames("q8_only", offsets=(12, 6, 3)).rhos == (3,)  # the shortest query reads t-3 alone
    q15 = frames("q15_only", offsets=(12, 6, 3))
    assert q15.rhos == (12, 6, 3) and q15.query_rhos == (12,)


def test_an_unknown_offset_names_the_configured_ones():
    with pytest.raises(KeyError, match=r"no history frame at offset 7: .* t-\(15, 8\)"):
        frames("queries")[7]
