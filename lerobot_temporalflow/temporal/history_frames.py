"""The history frames of the temporal pathway, each named by its offset rho (paper eq. prefix).

``V_rho`` is the history camera at t-rho and ``q_rho`` the query supervised with the flow over that same interval
(eq. flowloss); the paper's offsets (15, 8) give V15, V8, q8, q15, any other set of offsets its own (``V12``, ``q12``).
Everything that depends on a frame's role is read from one record, ``HistoryFrame``: its offset rho, its slot in the
appended block (and so the row of its frame-identity embedding, its RoPE positions and its token groups
``PATCH(slot)`` / ``QUERY(slot)``). The prefix, the background pass and its cache, the flow targets and the decoders
all key history by rho and look the rest up here, so no two of them can number the frames differently (``q8_only``
has V8 alone, in slot 0; ``q15_only`` keeps V8, which q15 reads, without a query).
"""

from __future__ import annotations

from dataclasses import dataclass

from .attention_layout import LayoutRule, TokenGroup
from .history_modes import history_mode


@dataclass(frozen=True)
class HistoryFrame:
    rho: int  # the frame shows t - rho (dataset frames in training, control ticks at inference)
    slot: int  # position among the history frames in prefix order: frame-identity embedding row, RoPE slots
    patch_group: int  # TokenGroup.PATCH(slot): V_rho
    query_group: int | None  # TokenGroup.QUERY(slot): q_rho, None where the mode has no query supervised over rho


@dataclass(frozen=True)
class HistoryFrames:
    """The history frames of one configuration, in prefix order (long offset first), and its queries."""

    frames: tuple[HistoryFrame, ...]
    query_rhos: tuple[int, ...]  # the queries in prefix order (q8 before q15): rows of TemporalTokens.queries

    @classmethod
    def from_offsets(cls, frame_offsets: tuple[int, ...], query_offsets: tuple[int, ...]) -> HistoryFrames:
        """Frames at ``frame_offsets`` (prefix order: longest first) and queries at ``query_offsets`` (shortest
        first); the frame in slot s has the groups PATCH(s) and, where it has a query, QUERY(s)."""
        queries = tuple(int(q) for q in query_offsets)
        frames = tuple(
            HistoryFrame(int(rho), slot, TokenGroup.PATCH(slot), TokenGroup.QUERY(slot) if rho in queries else None)
            for slot, rho in enumerate(frame_offsets)
        )
        missing = [q for q in queries if q not in frame_offsets]
        if missing:
            raise ValueError(f"queries at offsets {missing} without a history frame (frames t-{tuple(frame_offsets)})")
        return cls(frames, queries)

    @classmethod
    def from_config(cls, config) -> HistoryFrames:
        """From ``history_offsets`` and the mode's ``history_frame_offsets`` / ``query_offsets``."""
        return cls.from_offsets(config.history_frame_offsets, config.query_offsets)

    def rule(self, mode: str) -> LayoutRule:
        """The may-attend rule of these frames under ``mode`` (attention_layout.LayoutRule)."""
        return LayoutRule.of(history_mode(mode).name, self)

    @property
    def rhos(self) -> tuple[int, ...]:
        return tuple(f.rho for f in self.frames)

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)

    def __getitem__(self, rho: int) -> HistoryFrame:
        for frame in self.frames:
            if frame.rho == rho:
                return frame
        raise KeyError(f"no history frame at offset {rho}: this configuration's history frames are t-{self.rhos}")

    def query_groups(self) -> tuple[TokenGroup, ...]:
        """The queries' groups in prefix order."""
        return tuple(self[rho].query_group for rho in self.query_rhos)

    def block_groups(self, tokens_per_frame: int) -> tuple[int, ...]:
        """Groups of the appended block in prefix order: each frame's ``tokens_per_frame`` patches, then the
        queries (eq. prefix: [V15; V8; q8; q15])."""
        patches = tuple(int(f.patch_group) for f in self.frames for _ in range(tokens_per_frame))
        return patches + tuple(int(g) for g in self.query_groups())

    def frame_slots(self, rho: int, tokens_per_frame: int) -> range:
        """Slots of frame rho's patches in the appended block."""
        slot = self[rho].slot
        return range(slot * tokens_per_frame, (slot + 1) * tokens_per_frame)
