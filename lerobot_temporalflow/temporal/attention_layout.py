"""The directed attention layout of TemporalFlow-VLA (paper eq. querymask, Fig. mask).

One builder produces the boolean may-attend matrix for the whole sequence
``[P_std (V0 of all cameras, L incl. pi05's state tokens); V15; V8; q8; q15; actions]``. The training forward,
the prefix/KV-cache pass and every denoising step slice this same matrix, so the three can never disagree.

Rules (row = query token, column = key token):
- P_std (images ``V0`` and language ``L``) reads P_std only, exactly pi05's bidirectional prefix, so its hidden
  states are bit-identical whatever the history holds.
- ``V_rho`` (a history frame) reads its own frame only. Its final states then locate the robot at ``t-rho`` and carry
  no information about ``t``: the motion the flow decoder needs must come through ``z_rho`` (the query), which is
  what makes the flow loss supervise the query rather than the patch states (our choice; the paper leaves it open).
- ``q8`` reads ``{L, V8, V0, q8}``; ``q15`` reads ``{L, V15, V8, V0, q8, q15}``: the one-way Q8 -> Q15 path.
- Actions read P_std, q8, q15 and the action block, never ``V8``/``V15`` (eq. jointattn). In ``multi_frame`` mode
  (Table III "Multi-frame", no queries) actions read the raw history patches instead.
- Padding: a column that is padding is never read; a padding row reads nothing (pi05's ``pad_2d`` rule,
  lerobot/policies/common/vla_utils.py ``make_att_2d_masks``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import IntEnum

import torch
from torch import Tensor


class TokenGroup(IntEnum):
    IMAGE = 0  # V0 of every camera (current frame)
    LANGUAGE = 1  # L: task prompt incl. pi05's discretized state
    HISTORY_15 = 2  # V15
    HISTORY_8 = 3  # V8
    QUERY_8 = 4  # q8
    QUERY_15 = 5  # q15
    ACTION = 6  # the action-expert suffix


GROUP_NAMES = {
    TokenGroup.IMAGE: "V0",
    TokenGroup.LANGUAGE: "L",
    TokenGroup.HISTORY_15: "V15",
    TokenGroup.HISTORY_8: "V8",
    TokenGroup.QUERY_8: "q8",
    TokenGroup.QUERY_15: "q15",
    TokenGroup.ACTION: "action",
}

_G = TokenGroup
_P_STD = {_G.IMAGE, _G.LANGUAGE}
# may_read[row] = the set of groups that row group may attend to (eq. querymask).
_RULES: dict[str, dict[TokenGroup, set[TokenGroup]]] = {
    "queries": {
        _G.IMAGE: _P_STD,
        _G.LANGUAGE: _P_STD,
        _G.HISTORY_15: {_G.HISTORY_15},
        _G.HISTORY_8: {_G.HISTORY_8},
        _G.QUERY_8: {_G.LANGUAGE, _G.HISTORY_8, _G.IMAGE, _G.QUERY_8},
        _G.QUERY_15: {_G.LANGUAGE, _G.HISTORY_15, _G.HISTORY_8, _G.IMAGE, _G.QUERY_8, _G.QUERY_15},
        _G.ACTION: _P_STD | {_G.QUERY_8, _G.QUERY_15, _G.ACTION},
    },
    "multi_frame": {
        _G.IMAGE: _P_STD,
        _G.LANGUAGE: _P_STD,
        _G.HISTORY_15: {_G.HISTORY_15},
        _G.HISTORY_8: {_G.HISTORY_8},
        _G.ACTION: _P_STD | {_G.HISTORY_15, _G.HISTORY_8, _G.ACTION},
    },
}
_RULES["none"] = {_G.IMAGE: _P_STD, _G.LANGUAGE: _P_STD, _G.ACTION: _P_STD | {_G.ACTION}}
# pi05 + LeRobot's MEM visual memory (lerobot/policies/pi05/memory.py): the past frames are fused into each camera's
# V0 tokens inside SigLIP and dropped before the language model, so the prefix and its mask are pi05's.
_RULES["mem"] = _RULES["none"]
# Single-query ablations (Table III) keep the same rules; the absent query simply has no tokens.
_RULES["q8_only"] = _RULES["queries"]
_RULES["q15_only"] = _RULES["queries"]

HISTORY_MODES = ("queries", "q8_only", "q15_only", "multi_frame", "none", "mem")


@functools.lru_cache(maxsize=None)  # read by every mask build and denoising step; callers never write to it
def rule_matrix(mode: str) -> torch.Tensor:
    """(G, G) bool: rule[row_group, col_group]."""
    if mode not in _RULES:
        raise ValueError(f"history_mode={mode!r} is not one of {HISTORY_MODES}")
    n = len(TokenGroup)
    rule = torch.zeros(n, n, dtype=torch.bool)
    for row, cols in _RULES[mode].items():
        for col in cols:
            rule[row, col] = True
    return rule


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

    def names(self) -> list[str]:
        return [GROUP_NAMES[TokenGroup(g)] for g in self.groups]


_STD_IDS = frozenset(int(g) for g in _P_STD)


def is_std_group(group: int) -> bool:
    """Whether ``group`` belongs to P_std (V0 of every camera and L: pi05's own prefix)."""
    return int(group) in _STD_IDS


def _group_ids(groups: TokenLayout | Tensor, device) -> Tensor:
    return groups.ids(device) if isinstance(groups, TokenLayout) else groups


def build_attention_mask(groups: TokenLayout | Tensor, pad_masks: Tensor, mode: str) -> Tensor:
    """The may-attend matrix of one sequence over itself.

    groups: the layout, or (T,) / (B, T) long TokenGroup ids of every position (prefix then suffix).
    pad_masks: (B, T) bool, True = real token.
    Returns (B, T, T) bool, allowed[b, i, j] = token i may attend to token j.
    """
    return build_cross_mask(groups, pad_masks, groups, pad_masks, mode)


def build_cross_mask(
    row_groups: TokenLayout | Tensor, row_pads: Tensor, col_groups: TokenLayout | Tensor, col_pads: Tensor, mode: str
) -> Tensor:
    """The may-attend matrix of query rows over key columns in any order (the same rules, by group).

    A replan whose history keys/values come from the background pass has the history columns first in its KV
    cache, then P_std and the queries: the rules depend on groups only, so the column order does not matter.
    row_groups: layout or (Tq,) / (B, Tq) ids, row_pads (B, Tq); col_groups: layout or (Tk,) / (B, Tk), col_pads
    (B, Tk). Returns (B, Tq, Tk) bool.
    """
    row_groups, col_groups = _group_ids(row_groups, row_pads.device), _group_ids(col_groups, col_pads.device)
    rule = rule_matrix(mode).to(row_groups.device)
    if row_groups.dim() == 1 and col_groups.dim() == 1:  # one layout for the batch: index (Tq, Tk) once
        allowed = rule[row_groups[:, None], col_groups[None, :]][None]  # (1, Tq, Tk)
    else:
        bsize = row_pads.shape[0]
        row_groups = row_groups.expand(bsize, -1) if row_groups.dim() == 1 else row_groups
        col_groups = col_groups.expand(bsize, -1) if col_groups.dim() == 1 else col_groups
        allowed = rule[row_groups[:, :, None], col_groups[:, None, :]]  # (B, Tq, Tk)
    return allowed & col_pads[:, None, :] & row_pads[:, :, None]


def group_names(groups: TokenLayout | Tensor) -> list[str]:
    if isinstance(groups, TokenLayout):
        return groups.names()
    return [GROUP_NAMES[TokenGroup(int(g))] for g in groups.tolist()]
