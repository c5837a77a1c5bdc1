"""Every token sequence of one configuration, planned once (paper eq. prefix, eq. querymask, eq. jointattn).

All token counts follow from the config: pi05 pads every camera's image tokens (absent cameras included) and the
language tokens to ``tokenizer_max_length`` (``PI05Pytorch.embed_prefix``), the appended block holds each history
frame's N patches and the queries, and the action suffix is ``chunk_size`` tokens (``embed_suffix``). So the layouts of
every pass this model runs — the training forward, the full prefix pass, a history frame's background pass, the cached
replan, the denoising steps over either prefix — their action-readable columns, the temporal RoPE positions and the
configured kernel's plans are made here, once, in ``TemporalFlowPytorch.__init__``; a step only picks its pass.

The device-side pieces (RoPE positions, the kept-column index, P_std's column mask) are non-persistent buffers, so they
move with the module and never enter a checkpoint; a kernel's plan is made once per (pass, device).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .attention_layout import LayoutRule, TokenGroup, TokenLayout, is_std_group
from .history_frames import HistoryFrames


@dataclass(frozen=True)
class Pass:
    """Query rows over key columns of one attention pass."""

    name: str
    rows: TokenLayout
    cols: TokenLayout


@dataclass(frozen=True)
class ReadableColumns:
    """The columns of one prefix's KV cache that action rows may read (eq. jointattn: never V8/V15 with queries)."""

    kept: tuple[int, ...]  # indices into the prefix's columns, in order
    layout: TokenLayout  # the kept columns' groups

    @property
    def contiguous(self) -> bool:  # the cached pass's [V15; V8; P_std; q8; q15] keeps a slice
        return self.kept[-1] + 1 - self.kept[0] == len(self.kept)


class SequencePlan(nn.Module):
    """The layouts, positions and kernel plans of one configuration (module docstring)."""

    def __init__(self, *, frames: HistoryFrames | None, n_cameras: int, tokens_per_frame: int,
                 tokenizer_max_length: int, chunk_size: int, mode: str, kernel):
        super().__init__()
        self.mode, self.kernel, self.tokens_per_frame = mode, kernel, tokens_per_frame
        # the may-attend rule of these frames (attention_layout.LayoutRule): every mask and kernel plan reads it
        self.rule = LayoutRule.of(mode, frames)
        self.std = TokenLayout.of([TokenGroup.IMAGE] * (n_cameras * tokens_per_frame)
                                  + [TokenGroup.LANGUAGE] * tokenizer_max_length)
        self.temporal = TokenLayout(frames.block_groups(tokens_per_frame) if frames is not None else ())
        self.prefix = self.std + self.temporal  # [P_std; V15; V8; q8; q15] (eq. prefix)
        self.actions = TokenLayout.of([TokenGroup.ACTION] * chunk_size)
        n_history = len(frames) * tokens_per_frame if frames is not None else 0
        # The replan on cached history: rows P_std and the queries; its KV cache's columns hold the history first
        self.cached_rows = self.std + self.temporal[n_history:]
        self.cached_cols = self.temporal[:n_history] + self.cached_rows

        passes = [Pass("training", self.prefix + self.actions, self.prefix + self.actions),
                  Pass("prefix", self.prefix, self.prefix),
                  Pass("cached", self.cached_rows, self.cached_cols)]
        for frame in frames if frames is not None else ():  # the background pass: a frame reads itself only
            patches = TokenLayout.of([frame.patch_group] * tokens_per_frame)
            passes.append(Pass(f"frame {frame.rho}", patches, patches))
        # A denoising step's cache is a prefix's action-readable columns (TemporalFlowPytorch.action_readable_cache)
        # or, where nothing is cut, the prefix itself; its keys are those columns and then the actions.
        self.readable = {"prefix": _readable(self.prefix, self.rule),
                         "cached": _readable(self.cached_cols, self.rule)}
        self._prefixes: list[tuple[str, TokenLayout]] = []
        for kind, full in (("prefix", self.prefix), ("cached", self.cached_cols)):
            for variant, layout in ((kind, full), (f"{kind} readable", self.readable[kind].layout)):
                if all(layout != seen for _, seen in self._prefixes):
                    self._prefixes.append((variant, layout))
                    passes.append(Pass(f"denoise {variant}", self.actions, layout + self.actions))
        self.passes = {p.name: p for p in passes}
        self._kernel_plans: dict[tuple[str, torch.device], object] = {}

        # RoPE: slot k of the appended block sits at len(P_std) + k, whatever the prompt, the state tokens and the
        # cameras present (TemporalFlowPytorch.position_ids), which lets the background pass run before the replan.
        self.register_buffer("temporal_position_ids", torch.arange(len(self.std), len(self.prefix)), persistent=False)
        for kind, readable in self.readable.items():
            self.register_buffer(_index_name(kind), torch.tensor(readable.kept, dtype=torch.long), persistent=False)
        for variant, layout in self._prefixes:
            self.register_buffer(_std_name(variant), torch.tensor([is_std_group(g) for g in layout.groups],
                                                                   dtype=torch.bool), persistent=False)

    def names(self, layout: TokenLayout) -> list[str]:
        """Every position's group name under this configuration's frames (``V0``, ``L``, ``V15``, ``q8``, ``action``)."""
        return layout.names(self.rule)

    # Which pass ------------------------------------------------------------------------------------------------
    def prefix_variant(self, layout: TokenLayout) -> str:
        """The name of a prefix layout this plan made ("prefix", "cached", "prefix readable", "cached readable")."""
        for variant, known in self._prefixes:
            if layout is known:
                return variant
        for variant, known in self._prefixes:  # a layout rebuilt elsewhere with the same groups
            if layout == known:
                return variant
        raise ValueError(
            f"a prefix of {len(layout)} tokens that this configuration never lays out (its prefixes: "
            f"{', '.join(f'{v} ({len(lay)})' for v, lay in self._prefixes)}): layouts come from the model's "
            "SequencePlan"
        )

    def denoise_pass(self, prefix_layout: TokenLayout) -> Pass:
        return self.passes[f"denoise {self.prefix_variant(prefix_layout)}"]

    def with_actions(self, prefix_layout: TokenLayout) -> TokenLayout:
        """prefix + the action suffix, as laid out by this plan."""
        return self.denoise_pass(prefix_layout).cols

    def frame_pass(self, rho: int) -> Pass:
        return self.passes[f"frame {rho}"]

    # Device-side pieces ----------------------------------------------------------------------------------------
    def kernel_plan(self, name: str, device) -> object | None:
        """The configured kernel's plan of pass ``name`` on ``device`` (None: dense), made on first use and kept."""
        key = (name, torch.device(device))
        if key not in self._kernel_plans:
            p = self.passes[name]
            # A plan made under torch.inference_mode (lerobot-eval) must still serve a later training backward.
            with torch.inference_mode(False):
                self._kernel_plans[key] = self.kernel.plan(p.rows, p.cols, self.rule, device)
        return self._kernel_plans[key]

    def readable_index(self, kind: str) -> Tensor:
        """(K,) long: the kept columns of the ``kind`` prefix ("prefix" or "cached"), on the module's device."""
        return getattr(self, _index_name(kind))

    def std_columns(self, prefix_layout: TokenLayout) -> Tensor:
        """(P,) bool: which of this prefix's columns are P_std (pi05's own prefix), on the module's device."""
        return getattr(self, _std_name(self.prefix_variant(prefix_layout)))

    def temporal_positions(self, slots: range, bsize: int) -> Tensor:
        """(B, K) RoPE positions of the appended block's slots ``slots`` (a contiguous range)."""
        return self.temporal_position_ids[slots.start:slots.stop][None].expand(bsize, -1)


def _readable(layout: TokenLayout, rule: LayoutRule) -> ReadableColumns:
    readable = rule.matrix[int(TokenGroup.ACTION)].tolist()  # (G,) on the host, at construction
    kept = tuple(i for i, g in enumerate(layout.groups) if readable[g])
    return ReadableColumns(kept, TokenLayout(tuple(layout.groups[i] for i in kept)))


def _index_name(kind: str) -> str:
    return f"_readable_index_{kind}"


def _std_name(variant: str) -> str:
    return "_std_columns_" + variant.replace(" ", "_")
