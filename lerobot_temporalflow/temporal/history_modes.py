"""The history modes (paper Table III's rows), one record each: what a mode lays out and what its actions read.

Every other module asks the mode's record instead of comparing ``history_mode`` strings: whether the mode has history
frames of the history camera (the temporal pathway), which of the configured offsets get a query, whether the actions
read the history patches (``multi_frame``) and whether it is LeRobot's MEM visual memory (pi05's own code path).

``q8_only`` and ``q15_only`` are the ``queries`` mode with a subset of its queries: the query of the shortest offset
(q8 for the paper's (15, 8)) or of the longest (q15). A query reads the history frames of offsets <= its own
(attention_layout.LayoutRule), so a mode lays out exactly the frames some query reads (``q8_only``: t-8 alone) or,
without queries, every configured frame (``multi_frame``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


def _every_offset(offsets: tuple[int, ...]) -> tuple[int, ...]:
    return offsets


def _shortest_offset(offsets: tuple[int, ...]) -> tuple[int, ...]:
    return (min(offsets),)


def _longest_offset(offsets: tuple[int, ...]) -> tuple[int, ...]:
    return (max(offsets),)


@dataclass(frozen=True)
class HistoryMode:
    name: str
    history_frames: bool  # the temporal pathway: frames of the history camera at the configured offsets
    queries: Callable[[tuple[int, ...]], tuple[int, ...]] | None = None  # offsets -> the offsets that get a query
    actions_read_patches: bool = False  # multi_frame: the actions read the raw history patches
    memory: bool = False  # LeRobot's MEM visual memory (lerobot/policies/pi05/memory.py), no temporal pathway

    def query_offsets(self, offsets: tuple[int, ...]) -> tuple[int, ...]:
        """The supervised queries' offsets in prefix order (shortest first: q8 before q15, eq. prefix)."""
        if not self.history_frames or self.queries is None:
            return ()
        return tuple(sorted(self.queries(tuple(offsets))))

    def frame_offsets(self, offsets: tuple[int, ...]) -> tuple[int, ...]:
        """The history frames' offsets in prefix order (longest first, eq. prefix): with queries the frames some
        query reads (offsets <= the longest query's), else every configured offset."""
        if not self.history_frames:
            return ()
        queries = self.query_offsets(offsets)
        kept = [o for o in offsets if not queries or o <= max(queries)]
        return tuple(sorted(kept, reverse=True))


_MODES = (
    HistoryMode("queries", history_frames=True, queries=_every_offset),  # ours: Q8 + Q15
    HistoryMode("q8_only", history_frames=True, queries=_shortest_offset),
    HistoryMode("q15_only", history_frames=True, queries=_longest_offset),
    HistoryMode("multi_frame", history_frames=True, actions_read_patches=True),  # raw history, no queries
    HistoryMode("none", history_frames=False),  # pi05
    HistoryMode("mem", history_frames=False, memory=True),  # pi05 + MEM: the past fused into V0 inside SigLIP
)
MODES: dict[str, HistoryMode] = {m.name: m for m in _MODES}
HISTORY_MODES = tuple(MODES)


def history_mode(name: str) -> HistoryMode:
    """The record of mode ``name``; a ValueError naming the modes otherwise."""
    try:
        return MODES[name]
    except (KeyError, TypeError):
        raise ValueError(f"history_mode={name!r} is not one of {HISTORY_MODES}") from None
