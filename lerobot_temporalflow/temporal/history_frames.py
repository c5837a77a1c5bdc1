"""The history frames of the temporal pathway, each named by its offset rho (paper eq. prefix).

``V15`` and ``V8`` are the history camera at t-15 and t-8, and ``q8`` / ``q15`` are the queries supervised with the
flow over those same intervals (eq. flowloss). Everything that depends on a frame's role is read from one record,
``HistoryFrame``: its offset rho, its slot in the appended block (and so the row of its frame-identity embedding and
its RoPE positions), its patches' token group and its query's group. The prefix, the background pass and its cache,
the flow targets and the decoders all key history by rho and look the rest up here, so no two of them can number the
frames differently (``q8_only`` has V8 alone, in slot 0; ``q15_only`` keeps V8, which q15 reads, without a query).
"""

from __future__ import annotations

from dataclasses import dataclass

from .attention_layout import TokenGroup


@dataclass(frozen=True)
class HistoryFrame:
    rho: int  # the frame shows t - rho (dataset frames in training, control ticks at inference)
    slot: int  # position among the history frames in prefix order: frame-identity embedding row, RoPE slots
    patch_group: TokenGroup  # V15 / V8
    query_group: TokenGroup | None  # q15 / q8, None where the mode has no query supervised over rho


@dataclass(frozen=True)
class HistoryFrames:
    """The history frames of one configuration, in prefix order (long offset first), and its queries."""

    frames: tuple[HistoryFrame, ...]
    query_rhos: tuple[int, ...]  # the queries in prefix order (q8 before q15): rows of TemporalTokens.queries

    @classmethod
    def from_config(cls, config) -> HistoryFrames:
        """From ``history_offsets`` (long, short) and the mode's ``history_frame_offsets`` / ``query_offsets``."""
        long, short = config.history_offsets
        patch = {long: TokenGroup.HISTORY_15, short: TokenGroup.HISTORY_8}
        query = {long: TokenGroup.QUERY_15, short: TokenGroup.QUERY_8}
        queries = tuple(config.query_offsets)
        frames = tuple(
            HistoryFrame(rho, slot, patch[rho], query[rho] if rho in queries else None)
            for slot, rho in enumerate(config.history_frame_offsets)
        )
        return cls(frames, queries)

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
