"""The directed attention layout of TemporalFlow-VLA (paper eq. querymask, Fig. mask).

One rule gives the boolean may-attend matrix for the whole sequence
``[P_std (V0 of all cameras, L incl. pi05's state tokens); V_rho1; ...; V_rhoH; q_rhoH; ...; q_rho1; actions]``
(history frames longest offset first, queries shortest first: ``[V15; V8; q8; q15]`` for the paper's (15, 8)). The
training forward, the prefix/KV-cache pass and every denoising step slice this same matrix, so the three can never
disagree.

Token groups are generated from the history frames: ``IMAGE``, ``LANGUAGE``, ``ACTION`` and, for the history frame in
slot s, ``PATCH(s)`` and ``QUERY(s)``. Their names follow the frame's offset rho (``V12`` / ``q12`` for t-12).

The rule (row = query token, column = key token), written once in ``LayoutRule.may_read``:
- P_std (images ``V0`` and language ``L``) reads P_std only, exactly pi05's bidirectional prefix, so its hidden
  states are bit-identical whatever the history holds.
- ``V_rho`` (a history frame) reads its own frame only. Its final states then locate the robot at ``t-rho`` and carry
  no information about ``t``: the motion the flow decoder needs must come through ``z_rho`` (the query), which is
  what makes the flow loss supervise the query rather than the patch states (our choice; the paper leaves it open).
- ``q_rho`` reads P_std and the patches and queries of every offset <= rho: ``q8`` reads ``{L, V8, V0, q8}``,
  ``q15`` reads ``{L, V15, V8, V0, q8, q15}`` (the one-way Q8 -> Q15 path).
- Actions read P_std, the queries and the action block, never the history patches (eq. jointattn). In modes whose
  actions read the patches (``multi_frame``, Table III "Multi-frame", no queries) they read the raw history instead.
- Padding: a column that is padding is never read; a padding row reads nothing (pi05's ``pad_2d`` rule,
  lerobot/policies/common/vla_utils.py ``make_att_2d_masks``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import IntEnum

import torch
from torch import Tensor

from ..constants import FLOW_INTERVALS
from .history_modes import HISTORY_MODES, history_mode

__all__ = ["HISTORY_MODES", "LayoutRule", "TokenGroup", "TokenLayout", "as_rule", "build_attention_mask",
           "build_cross_mask", "group_names", "is_std_group", "paper_rule", "rule_matrix"]


class TokenGroup(IntEnum):
    """The fixed groups; a history frame's are generated from its slot: ``PATCH(slot)``, ``QUERY(slot)``."""

    IMAGE = 0  # V0 of every camera (current frame)
    LANGUAGE = 1  # L: task prompt incl. pi05's discretized state
    ACTION = 2  # the action-expert suffix

    @staticmethod
    def PATCH(slot: int) -> int:  # noqa: N802 (a generated member)
        """The patches of the history frame in ``slot`` (prefix order, longest offset first)."""
        return 3 + 2 * int(slot)

    @staticmethod
    def QUERY(slot: int) -> int:  # noqa: N802
        """The query supervised over the interval of the history frame in ``slot``."""
        return 4 + 2 * int(slot)


_P_STD = frozenset({int(TokenGroup.IMAGE), int(TokenGroup.LANGUAGE)})
_FIXED_NAMES = {int(TokenGroup.IMAGE): "V0", int(TokenGroup.LANGUAGE): "L", int(TokenGroup.ACTION): "action"}


@dataclass(frozen=True)
class LayoutRule:
    """The may-attend rule of one configuration: its history frames (offset by slot), which of them have a query, and
    whether the actions read the patches. Hashable: kernels plan from it, once per layout pair."""

    mode: str  # the history mode's name (messages)
    rhos: tuple[int, ...] = ()  # offset of the history frame in each slot (prefix order)
    query_rhos: tuple[int, ...] = ()  # the offsets with a query (a subset of rhos)
    actions_read_patches: bool = False

    @classmethod
    def of(cls, mode: str, frames=None) -> LayoutRule:
        """From a mode name and its HistoryFrames (None: no history frames)."""
        spec = history_mode(mode)
        if frames is None:
            return cls(spec.name, actions_read_patches=spec.actions_read_patches)
        return cls(spec.name, tuple(f.rho for f in frames), tuple(f.rho for f in frames if f.query_group is not None),
                   spec.actions_read_patches)

    @property
    def n_groups(self) -> int:
        return 3 + 2 * len(self.rhos)

    def may_read(self) -> dict[int, frozenset[int]]:
        """row group -> the groups it may attend to (eq. querymask, eq. jointattn; module docstring)."""
        patch = {rho: TokenGroup.PATCH(s) for s, rho in enumerate(self.rhos)}
        query = {rho: TokenGroup.QUERY(s) for s, rho in enumerate(self.rhos) if rho in self.query_rhos}
        rule = {g: _P_STD for g in _P_STD}  # P_std reads P_std
        rule.update({g: frozenset({g}) for g in patch.values()})  # a patch reads its own frame
        for rho, q in query.items():  # q_rho: P_std, the patches and queries of offsets <= rho
            rule[q] = _P_STD | {patch[r] for r in patch if r <= rho} | {query[r] for r in query if r <= rho}
        actions = _P_STD | set(query.values()) | {int(TokenGroup.ACTION)}
        if self.actions_read_patches:
            actions |= set(patch.values())
        rule[int(TokenGroup.ACTION)] = frozenset(actions)
        return rule

    @functools.cached_property
    def matrix(self) -> Tensor:
        """(G, G) bool: rule[row_group, col_group] (host; callers never write to it)."""
        rule = torch.zeros(self.n_groups, self.n_groups, dtype=torch.bool, device="cpu")  # host, also under meta
        for row, cols in self.may_read().items():
            rule[row, sorted(cols)] = True
        return rule

    def name(self, group: int) -> str:
        group = int(group)
        if group in _FIXED_NAMES:
            return _FIXED_NAMES[group]
        slot, is_query = divmod(group - 3, 2)
        if group < 3 or slot >= len(self.rhos):
            raise ValueError(f"token group {group} is not a group of this layout (history frames t-{self.rhos})")
        return f"{'q' if is_query else 'V'}{self.rhos[slot]}"


PAPER_OFFSETS = FLOW_INTERVALS  # the paper's (long, short), TemporalFlowConfig.history_offsets' default


def paper_rule(mode: str) -> LayoutRule:
    """The rule of ``mode`` over both of the paper's frames (V15 in slot 0, V8 in slot 1) with the mode's queries:
    what a bare mode name stands for where no configuration gives the frames (tests, benchmarks)."""
    spec = history_mode(mode)
    rhos = PAPER_OFFSETS if spec.history_frames else ()
    return LayoutRule(spec.name, rhos, spec.query_offsets(rhos), spec.actions_read_patches)


def as_rule(rule: LayoutRule | str) -> LayoutRule:
    return paper_rule(rule) if isinstance(rule, str) else rule


@functools.lru_cache(maxsize=None)  # read by every mask build and denoising step; callers never write to it
def rule_matrix(rule: LayoutRule | str) -> torch.Tensor:
    """(G, G) bool: rule[row_group, col_group]; a mode name means its paper_rule."""
    return as_rule(rule).matrix


@dataclass(frozen=True)
class TokenLayout:
    """The token group of every position of a sequence, held on the host.

    A layout depends on the cameras, the prompt budget and the mode only, never on values, so everything derived from
    it (the block plan, P_std's length, a frame's positions, the action-readable columns) is computed on the host:
    nothing is read back from the device in a training or denoising step. The layouts of a configuration, and what is
    derived from them, are made once by temporal/sequence_plan.SequencePlan.
    """

    groups: tuple[int, ...]

    @classmethod
    def of(cls, groups) -> TokenLayout:
        """From TokenGroups or ints (host values; never a device tensor, which would have to be read back)."""
        if isinstance(groups, Tensor):
            raise TypeError("TokenLayout.of takes host group ids; a tensor would be read back from the device")
        return cls(tuple(int(g) for g in groups))

    def __len__(self) -> int:
        return len(self.groups)

    def __add__(self, other: TokenLayout) -> TokenLayout:
        return TokenLayout(self.groups + other.groups)

    def __getitem__(self, index: slice) -> TokenLayout:
        return TokenLayout(self.groups[index])

    def ids(self, device) -> Tensor:
        """(T,) long group ids on ``device`` (an upload, never a read-back)."""
        return torch.tensor(self.groups, dtype=torch.long, device=device)

    @functools.cached_property
    def std_len(self) -> int:
        """Number of P_std positions, wherever they sit (the cached replan has the history columns first)."""
        return sum(g in _STD_IDS for g in self.groups)

    def positions(self, group: TokenGroup) -> tuple[int, ...]:
        """Indices of ``group``'s positions, in order."""
        return tuple(i for i, g in enumerate(self.groups) if g == int(group))

    def names(self, rule: LayoutRule | str) -> list[str]:
        """Every position's group name (``V0``, ``L``, ``V15``, ``q8``, ``action``) under ``rule``'s frames."""
        rule = as_rule(rule)
        return [rule.name(g) for g in self.groups]


_STD_IDS = frozenset(int(g) for g in _P_STD)


def is_std_group(group: int) -> bool:
    """Whether ``group`` belongs to P_std (V0 of every camera and L: pi05's own prefix)."""
    return int(group) in _STD_IDS


def _group_ids(groups: TokenLayout | Tensor, device) -> Tensor:
    return groups.ids(device) if isinstance(groups, TokenLayout) else groups


def build_attention_mask(groups: TokenLayout | Tensor, pad_masks: Tensor, rule: LayoutRule | str) -> Tensor:
    """The may-attend matrix of one sequence over itself.

    groups: the layout, or (T,) / (B, T) long TokenGroup ids of every position (prefix then suffix).
    pad_masks: (B, T) bool, True = real token.
    Returns (B, T, T) bool, allowed[b, i, j] = token i may attend to token j.
    """
    return build_cross_mask(groups, pad_masks, groups, pad_masks, rule)


def build_cross_mask(
    row_groups: TokenLayout | Tensor, row_pads: Tensor, col_groups: TokenLayout | Tensor, col_pads: Tensor,
    rule: LayoutRule | str,
) -> Tensor:
    """The may-attend matrix of query rows over key columns in any order (the same rules, by group).

    A replan whose history keys/values come from the background pass has the history columns first in its KV
    cache, then P_std and the queries: the rules depend on groups only, so the column order does not matter.
    row_groups: layout or (Tq,) / (B, Tq) ids, row_pads (B, Tq); col_groups: layout or (Tk,) / (B, Tk), col_pads
    (B, Tk). Returns (B, Tq, Tk) bool.
    """
    row_groups, col_groups = _group_ids(row_groups, row_pads.device), _group_ids(col_groups, col_pads.device)
    rule = rule_matrix(rule).to(row_groups.device)
    if row_groups.dim() == 1 and col_groups.dim() == 1:  # one layout for the batch: index (Tq, Tk) once
        allowed = rule[row_groups[:, None], col_groups[None, :]][None]  # (1, Tq, Tk)
    else:
        bsize = row_pads.shape[0]
        row_groups = row_groups.expand(bsize, -1) if row_groups.dim() == 1 else row_groups
        col_groups = col_groups.expand(bsize, -1) if col_groups.dim() == 1 else col_groups
        allowed = rule[row_groups[:, :, None], col_groups[:, None, :]]  # (B, Tq, Tk)
    return allowed & col_pads[:, None, :] & row_pads[:, :, None]


def group_names(groups: TokenLayout | Tensor, rule: LayoutRule | str) -> list[str]:
    """Group names of a layout or of (T,) group ids under ``rule``'s frames (a mode name: the paper's)."""
    if isinstance(groups, TokenLayout):
        return groups.names(rule)
    return [as_rule(rule).name(g) for g in groups.tolist()]
