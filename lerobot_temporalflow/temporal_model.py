"""TemporalFlowPytorch: PI05Pytorch with the temporal pathway (paper §III-C, eq. prefix ... objective).

pi05's pieces are reused as they are (``embed_prefix`` for P_std, ``embed_suffix``, the joint
``PaliGemmaWithExpertModel.forward``, ``euler_integrate``); what changes is the prefix (history patches and queries
appended after P_std) and the attention mask, which comes from ``temporal.attention_layout`` instead of
``make_att_2d_masks``, identically for the training pass, the prefix/KV pass and every denoising step.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.policies.common.flow_matching import FlowConvention, euler_integrate, make_flow_matching_inputs
from lerobot.policies.common.vla_utils import prepare_attention_masks_4d
from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch, _prepare_trained_rtc_prefix, clone_past_key_values
from transformers import DynamicCache
from torch import Tensor, nn

from .backbone import sized_pi05
from .lerobot_glue import use_attention_kernel
from .temporal import FlowDecoder, TemporalTokens, TokenGroup, build_attention_mask, build_cross_mask
from .temporal.attention_layout import TokenLayout
from .temporal.attention_kernels import KERNEL_NAME, KERNELS, joint_attention
from .temporal.attention_kernels import install as install_attention_kernels
from .temporal.kernel_protocol import LayoutPlan, key_padding_mask
from .temporal.sequence_plan import SequencePlan
from .temporal.history_frames import HistoryFrames


@dataclass
class History:
    """History-camera inputs for one forward.

    features: (B, H, N, D) SigLIP+projector features of the history frames in prefix order (long offset first).
    is_pad: (B, H) bool, True where the frame precedes the episode start (LeRobot repeats the first frame).
    """

    features: Tensor
    is_pad: Tensor


@dataclass(frozen=True)
class ModelInputs:
    """What every TemporalFlowPytorch pass reads of one batch (``TemporalFlowPolicy.model_inputs`` builds it).

    The first four are pi05's prefix inputs, exactly as PI05Policy.forward / predict_action_chunk prepare them
    (``_preprocess_images`` and the tokenizer step's keys) and pass them to ``PI05Pytorch.embed_prefix``; one object
    instead of pi05's four positional tensors, so that the history travels with them and no caller can swap them.
    """

    images: list[Tensor]  # per camera (B, C, 224, 224) in [-1, 1]; (B, T, C, 224, 224) with MEM (history_mode=mem)
    image_masks: list[Tensor]  # per camera (B,) bool, False for a camera pi05 pads; (B, T) with MEM
    tokens: Tensor  # (B, L) language token ids, L = tokenizer_max_length (pi05's tokenizer pads to it)
    token_masks: Tensor  # (B, L) bool, False on padding
    history: History | None = None  # the history frames' features; None without a history pathway, or at a replan
    # that reads the history cache (the policy fills it in) or the background pass's K/V (``history_kv``)


@dataclass(frozen=True)
class HistoryKV:
    """One history frame's keys and values at every VLM layer, computed in its role by the background pass.

    A history frame's tokens read only that frame (attention_layout), and its positions are fixed
    (``TemporalFlowPytorch.position_ids``), so at every layer its K/V depend on the frame, its role (its offset
    ``rho``) and the weights alone, never on the current observation: they can be computed ticks before the replan
    that reads them.
    layers: one (keys, values, sliding_window) per VLM layer as a DynamicCache iterates them; keys/values
    (B, H_kv, N, D_head) with RoPE applied.
    """

    rho: int
    layers: tuple[tuple[Tensor, Tensor, Any], ...]


class TemporalPathway(nn.Module):
    """Every parameter the paper adds to pi05: frame-identity / invalid embeddings, q8/q15, decoders D8/D15."""

    def __init__(self, config, width: int):
        super().__init__()
        self.frames = HistoryFrames.from_config(config)
        self.tokens = TemporalTokens(width, len(self.frames), len(self.frames.query_rhos))
        # "flow_8" / "flow_15": separate decoders, no shared parameters (eq. filmdecoder).
        self.decoders = nn.ModuleDict(
            {f"flow_{rho}": FlowDecoder(width, config.flow_decoder_hidden) for rho in self.frames.query_rhos}
        )
        if not config.trains_flow:
            # lambda = 0 ("2Q w/o flow"): no loss reads the decoders, so training neither runs them nor holds their
            # parameters as trainable (under DDP they would be unused parameters). They stay in the checkpoint, and
            # the diagnostic still decodes with them (TemporalFlowPytorch.forward(decode_flow=True)).
            self.decoders.requires_grad_(False)


class TemporalFlowPytorch(PI05Pytorch):
    def __init__(self, config, rtc_processor=None):
        # pi05's own constructor at the configured size (backbone.sized_pi05), then the temporal pathway.
        with sized_pi05(config.model_size, config.paligemma_variant, config.action_expert_variant):
            super().__init__(config, rtc_processor=rtc_processor)
        install_attention_kernels()  # registers the plan-aware kernel (eager without a plan)
        if config.use_visual_memory:  # MEM (history_mode=mem): its space-time layers must exist in this tower
            depth = len(self.paligemma_with_expert.paligemma.model.vision_tower.encoder.layers)
            if config.memory_temporal_attention_every > depth:
                raise ValueError(
                    f"memory_temporal_attention_every={config.memory_temporal_attention_every} exceeds the "
                    f"{depth} SigLIP layers of model_size={config.model_size!r}: MEM would have no space-time layer. "
                    f"Set --policy.memory_temporal_attention_every<={depth} (pi05's 4 keeps 6 of 27 layers temporal "
                    "at full size; 4 of small's 4 layers keeps 1; tiny has 1 layer: 1)"
                )
        vlm_width = self.paligemma_with_expert.paligemma.config.text_config.hidden_size
        # Lives inside self.model: PI05Policy.from_pretrained prefixes "model." to every saved key without it
        # (_convert_openpi_state_dict) and loads strictly, so a module beside self.model would not load
        # (tests/policy/test_policy.py::test_save_and_load_round_trip_is_exact).
        self.temporal = TemporalPathway(config, vlm_width) if config.uses_history else None
        # Every pass's layout, positions and kernel plan, from the config alone (temporal/sequence_plan.py)
        self.sequence = SequencePlan(
            frames=None if self.temporal is None else self.temporal.frames, n_cameras=len(config.image_features),
            tokens_per_frame=self.history_tokens_per_frame, tokenizer_max_length=config.tokenizer_max_length,
            chunk_size=config.chunk_size, mode=config.history_mode, kernel=KERNELS[config.attention_kernel],
        )

    # Prefix --------------------------------------------------------------------------------------------------
    def embed_history_frame(self, frame: Tensor) -> Tensor:
        """(B, C, 224, 224) in [-1, 1] -> (B, N, D); the cache stores exactly this (eq. cachewrite).

        History frames are frozen visual tokens (paper §IV-D): no gradient, so training sees the same features
        the inference cache holds.
        """
        with torch.no_grad():
            return self.paligemma_with_expert.embed_image(frame)

    def embed_std_prefix(self, inputs: ModelInputs) -> tuple[Tensor, Tensor]:
        """P_std(V0, L, s): pi05's ``embed_prefix`` of the current frame and the prompt, untouched (its own
        positional signature stays pi05's). Returns embs (B, P_std, D) and pad_masks (B, P_std) bool."""
        embs, pad_masks, _ = self.embed_prefix(inputs.images, inputs.image_masks, inputs.tokens, inputs.token_masks)
        return embs, pad_masks

    def embed_temporal_prefix(self, inputs: ModelInputs):
        """P^0 = [P_std(V0, L, s); V15; V8; q8; q15] (eq. prefix).

        Returns embs (B, P, D), pad_masks (B, P) bool, and the prefix's TokenLayout (host).
        """
        embs, pad_masks = self.embed_std_prefix(inputs)
        layout = self.prefix_layout(inputs.images, embs.shape[1])
        history = inputs.history
        if self.temporal is not None:
            if history is None:
                raise ValueError(f"history_mode={self.config.history_mode!r} needs history-frame features")
            bsize, n_hist, n_patch, width = history.features.shape
            if n_patch != self.history_tokens_per_frame:
                raise ValueError(
                    f"history features have {n_patch} tokens per frame, expected {self.history_tokens_per_frame} "
                    f"(image_resolution={self.config.image_resolution})"
                )
            hist = self.temporal.tokens.history_tokens(history.features.to(embs.dtype), history.is_pad)
            hist = hist.reshape(bsize, n_hist * n_patch, width)  # (B, H, N, D) -> (B, H*N, D)
            parts, pads = [embs, hist], [pad_masks, pad_masks.new_ones(bsize, n_hist * n_patch)]
            if self.temporal.tokens.queries is not None:
                queries = self.temporal.tokens.query_tokens(bsize, embs.dtype)  # (B, Q, D)
                parts.append(queries)
                pads.append(pad_masks.new_ones(bsize, queries.shape[1]))
            embs, pad_masks = torch.cat(parts, dim=1), torch.cat(pads, dim=1)
        return embs, pad_masks, layout

    @property
    def history_tokens_per_frame(self) -> int:
        patch = self.paligemma_with_expert.paligemma.config.vision_config.patch_size
        height, width = self.config.image_resolution
        return (height // patch) * (width // patch)

    def std_layout(self, images, std_len: int) -> TokenLayout:
        """P_std's groups in pi05's order (embed_prefix: every camera's image tokens, then the language tokens), after
        checking that pi05's prefix has the length the plan was made for (the temporal positions start after it)."""
        self._check_std_len(std_len)
        n_images = sum(self._num_image_tokens(img) for img in images)
        if n_images != len(self.sequence.std) - self.config.tokenizer_max_length:
            raise ValueError(
                f"{len(images)} camera image(s) give {n_images} image tokens, expected "
                f"{len(self.config.image_features)} cameras x {self.history_tokens_per_frame} "
                f"(image_resolution={self.config.image_resolution})"
            )
        return self.sequence.std

    def temporal_layout(self) -> TokenLayout:
        """The appended block in prefix order: each history frame's N patches, then the queries (eq. prefix)."""
        return self.sequence.temporal

    def prefix_layout(self, images, std_len: int) -> TokenLayout:
        """[P_std; appended block] of the full prefix pass."""
        self.std_layout(images, std_len)
        return self.sequence.prefix

    @property
    def std_prefix_len(self) -> int:
        """P_std's padded length: every camera's image tokens (pi05 pads absent cameras, ``empty_cameras`` included)
        plus the language tokens, which pi05's tokenizer step pads to ``tokenizer_max_length``."""
        return len(self.config.image_features) * self.history_tokens_per_frame + self.config.tokenizer_max_length

    def _check_std_len(self, std_len: int) -> None:
        if std_len != self.std_prefix_len:
            raise ValueError(
                f"pi05's prefix has {std_len} tokens, expected {self.std_prefix_len} = "
                f"{len(self.config.image_features)} cameras x {self.history_tokens_per_frame} image tokens + "
                f"tokenizer_max_length={self.config.tokenizer_max_length}: the temporal tokens' positions start "
                "after the padded prefix, so the language tokens must be padded to tokenizer_max_length "
                "(pi05's tokenizer step does: padding='max_length')"
            )

    def position_ids(self, std_pad_masks: Tensor, temporal_slots: range, suffix_len: int = 0) -> Tensor:
        """RoPE positions (B, P_std + len(temporal_slots) + suffix_len) of [P_std; chosen temporal tokens; actions].

        P_std keeps pi05's positions (cumsum of its real tokens - 1) and so do the actions (right after P_std's
        real tokens, modeling_pi05.py ``denoise_step``), so a warm-started action expert sees P_std at the offsets it
        was trained with. The token in slot k of the appended block [V15; V8; q8; q15] sits at
        ``std_prefix_len + k``: independent of the prompt, the state tokens and the cameras present, which is what
        lets the background pass compute a history frame's K/V before the replan's observation exists.
        std_pad_masks (B, P_std) bool; temporal_slots: indices into temporal_layout(), a contiguous range.
        """
        bsize = std_pad_masks.shape[0]
        std = torch.cumsum(std_pad_masks, dim=1) - 1  # (B, P_std), pi05's
        temporal = self.sequence.temporal_positions(temporal_slots, bsize)  # (B, K)
        actions = self.action_positions(std_pad_masks.sum(dim=1, keepdim=True), suffix_len)  # (B, suffix_len)
        return torch.cat([std, temporal, actions], dim=1)

    @staticmethod
    def action_positions(n_std_real: Tensor, suffix_len: int) -> Tensor:
        """(B, suffix_len) RoPE positions of the action tokens: right after P_std's real tokens (n_std_real (B, 1)),
        as pi05's (modeling_pi05.py ``denoise_step``), in training and in every denoising step, in any column order."""
        return n_std_real + torch.arange(suffix_len, device=n_std_real.device)[None]

    def _num_image_tokens(self, image: Tensor) -> int:
        patch = self.paligemma_with_expert.paligemma.config.vision_config.patch_size
        return (image.shape[-1] // patch) * (image.shape[-2] // patch)

    def sequence_groups(self, prefix_pad_masks: Tensor, prefix_layout: TokenLayout,
                        suffix_len: int) -> tuple[TokenLayout, Tensor]:
        """Layout and pad masks (B, T) of prefix + action suffix."""
        bsize = prefix_pad_masks.shape[0]
        if suffix_len != len(self.sequence.actions):
            raise ValueError(f"an action suffix of {suffix_len} tokens, expected chunk_size={self.config.chunk_size}")
        layout = self.sequence.with_actions(prefix_layout)
        pad = torch.cat([prefix_pad_masks, prefix_pad_masks.new_ones(bsize, suffix_len)], dim=1)
        return layout, pad

    def sequence_layout(self, prefix_pad_masks: Tensor, prefix_layout: TokenLayout, suffix_len: int):
        """Layout, pad masks (B, T) and the (B, T, T) may-attend matrix of prefix + action suffix."""
        layout, pad = self.sequence_groups(prefix_pad_masks, prefix_layout, suffix_len)
        return layout, pad, build_attention_mask(layout, pad, self.sequence.rule)

    def attention_mask_4d(self, plan: LayoutPlan | None, row_groups: TokenLayout, row_pads: Tensor,
                          col_groups: TokenLayout, col_pads: Tensor) -> Tensor:
        """The additive mask the VLM/expert attention receives for these rows over these columns.

        With a plan (block_sparse's blocks, flex's BlockMask) the plan applies the layout's group rules and only the
        key padding is left: (B, 1, 1, Tk) (kernel_protocol.key_padding_mask). Without one
        (``attention_kernel=dense``) the full layout mask (B, 1, Tq, Tk), as pi05's ``prepare_attention_masks_4d``
        builds it.
        """
        # knowledge insulation (a PaliGemmaWithExpertModel switch, off in pi05) splits the rows: eager, full mask
        if plan is not None and not self.paligemma_with_expert.knowledge_insulation:
            return key_padding_mask(col_pads)
        return prepare_attention_masks_4d(
            build_cross_mask(row_groups, row_pads, col_groups, col_pads, self.sequence.rule)
        )

    # Training ------------------------------------------------------------------------------------------------
    def forward(self, inputs: ModelInputs, actions, noise, time, prefix_mask: Tensor | None = None,
                decode_flow: bool | None = None):
        """Returns (action losses (B, chunk, A) as pi05, {rho: predicted flow (B, N, 2)}).

        PI05Pytorch.forward with its four prefix tensors in ``inputs`` (and the history beside them); pi05's one
        caller of the positional form, PI05Policy.forward, is overridden by TemporalFlowPolicy.forward.

        prefix_mask (B, chunk): training-time RTC's clean action prefix, exactly as PI05Pytorch.forward.
        decode_flow: run the flow decoders; None: only when the objective has a flow term (config.trains_flow)."""
        x_t, u_t, time = make_flow_matching_inputs(
            actions, noise, time, convention=FlowConvention.NOISE_AT_ONE, prefix_mask=prefix_mask
        )

        prefix_embs, prefix_pad_masks, prefix_groups = self.embed_temporal_prefix(inputs)
        suffix_embs, _, _, adarms_cond = self.embed_suffix(x_t, time)
        if self._backbone_dtype() == torch.bfloat16:
            suffix_embs, prefix_embs = suffix_embs.to(torch.bfloat16), prefix_embs.to(torch.bfloat16)

        suffix_len = suffix_embs.shape[1]
        groups, pad_masks = self.sequence_groups(prefix_pad_masks, prefix_groups, suffix_len)
        n_std = prefix_groups.std_len  # P_std first, then the appended block
        position_ids = self.position_ids(prefix_pad_masks[:, :n_std], range(len(prefix_groups) - n_std), suffix_len)
        plan = self.sequence.kernel_plan("training", prefix_pad_masks.device)
        mask_4d = self.attention_mask_4d(plan, groups, pad_masks, groups, pad_masks)

        def forward_func(prefix_embs, suffix_embs, mask_4d, position_ids, adarms_cond):
            (prefix_out, suffix_out), _ = self.paligemma_with_expert.forward(
                attention_mask=mask_4d,
                position_ids=position_ids,
                past_key_values=None,
                inputs_embeds=[prefix_embs, suffix_embs],
                use_cache=False,
                adarms_cond=[None, adarms_cond],
                # bound to the plan: pi05's per-layer gradient checkpointing recomputes the layers in backward
                attention_fn=functools.partial(joint_attention, plan=plan),
            )
            return prefix_out, suffix_out

        prefix_out, suffix_out = self._apply_checkpoint(
            forward_func, prefix_embs, suffix_embs, mask_4d, position_ids, adarms_cond
        )
        suffix_out = suffix_out[:, -self.config.chunk_size :].to(torch.float32)
        v_t = self._apply_checkpoint(self.action_out_proj, suffix_out)
        decode = self.config.trains_flow if decode_flow is None else decode_flow
        return F.mse_loss(u_t, v_t, reduction="none"), self.decode_flow(prefix_out, prefix_groups) if decode else {}

    def decode_flow(self, prefix_out: Tensor, prefix_groups: TokenLayout) -> dict[int, Tensor]:
        """D_rho(V_rho, z_rho) on the final prefix states (eq. filmdecoder); training only."""
        if self.temporal is None:
            return {}
        preds = {}
        for rho in self.temporal.frames.query_rhos:
            frame = self.temporal.frames[rho]
            patch_pos = prefix_groups.positions(frame.patch_group)  # host indices: a contiguous run of N
            patches = prefix_out[:, patch_pos[0] : patch_pos[-1] + 1].float()  # (B, N, D) final V_rho states
            query = prefix_out[:, prefix_groups.positions(frame.query_group)[0]].float()  # (B, D) z_rho
            preds[rho] = self.temporal.decoders[f"flow_{rho}"](patches, query)
        return preds

    def _backbone_dtype(self) -> torch.dtype:
        return self.paligemma_with_expert.paligemma.model.language_model.layers[0].self_attn.q_proj.weight.dtype

    # Inference -----------------------------------------------------------------------------------------------
    def _prefix_pass(self, pass_name: str, embs, row_pads, col_pads, position_ids, past_key_values=None):
        """The VLM over the rows of the SequencePlan's pass ``pass_name`` (pi05's prefix/KV pass, modeling_pi05.py
        ``sample_actions``), optionally on top of cached columns. Returns (prefix_out (B, rows, D), past_key_values
        over all columns).

        The language model is called as PaliGemmaWithExpertModel.forward calls it for a prefix-only pass, one level
        down so that the plan can go with it: its ``block_plan`` keyword reaches our kernel (dispatch_attention)."""
        row_groups, col_groups = self.sequence.passes[pass_name].rows, self.sequence.passes[pass_name].cols
        plan = self.sequence.kernel_plan(pass_name, embs.device)
        language_model = self.paligemma_with_expert.paligemma.model.language_model
        # pi05 sets "eager" here (modeling_pi05.py sample_actions); the plan-aware kernel is eager without a plan.
        use_attention_kernel(language_model.config, KERNEL_NAME)
        out = language_model.forward(
            inputs_embeds=embs,
            attention_mask=self.attention_mask_4d(plan, row_groups, row_pads, col_groups, col_pads),
            position_ids=position_ids,
            past_key_values=past_key_values,
            use_cache=True,
            adarms_cond=None,
            block_plan=plan,
        )
        return out.last_hidden_state, out.past_key_values

    def encode_prefix(self, inputs: ModelInputs):
        """The full prefix/KV pass (see openpi `sample_actions`): (prefix_out, past_key_values, pad_masks, groups).

        This is ``history_cache=naive`` and every replan with padded history (an episode start)."""
        prefix_embs, prefix_pad_masks, prefix_groups = self.embed_temporal_prefix(inputs)
        n_std = prefix_groups.std_len  # P_std first, then the appended block
        position_ids = self.position_ids(prefix_pad_masks[:, :n_std], range(len(prefix_groups) - n_std))
        prefix_out, past_key_values = self._prefix_pass("prefix", prefix_embs, prefix_pad_masks, prefix_pad_masks,
                                                        position_ids)
        return prefix_out, past_key_values, prefix_pad_masks, prefix_groups

    @torch.no_grad()
    def prepare_history_frame(self, features: Tensor, rho: int) -> HistoryKV:
        """The background pass: the history frame at offset ``rho`` through every VLM layer in its role.

        features (B, N, D) from ``embed_history_frame``. Only valid frames go this way (an episode start's padded
        history takes the full pass), so the invalid embedding is not added. Its rows read only its own columns,
        exactly its rows of the full pass, so the K/V equal the full pass's up to float summation order.
        """
        if self.temporal is None:
            raise ValueError(f"history_mode={self.config.history_mode!r} has no history frames to prepare")
        try:
            frame = self.temporal.frames[rho]
        except KeyError as err:
            raise ValueError(str(err.args[0])) from None
        bsize, n_patch = features.shape[:2]
        # In the features' dtype, as embed_temporal_prefix adds them (TemporalTokens.history_tokens): pi05's prefix
        # embeddings keep SigLIP's output dtype, so casting here first (bf16) would round differently.
        tokens = self.temporal.tokens.frame_tokens(
            features, frame.slot, torch.zeros(bsize, dtype=torch.bool, device=features.device)
        )  # (B, N, D)
        if n_patch != self.history_tokens_per_frame:
            raise ValueError(
                f"history features have {n_patch} tokens per frame, expected {self.history_tokens_per_frame}")
        pads = torch.ones(bsize, n_patch, dtype=torch.bool, device=features.device)
        position_ids = self.sequence.temporal_positions(self.temporal.frames.frame_slots(rho, n_patch),
                                                        bsize)  # (B, N): this frame's slots in the block
        _, past_key_values = self._prefix_pass(f"frame {rho}", tokens, pads, pads, position_ids)
        return HistoryKV(rho, tuple(tuple(layer) for layer in past_key_values))

    def encode_prefix_cached(self, inputs: ModelInputs, history_kv: list[HistoryKV]):
        """The replan's prefix pass over P_std and the queries only, attending to the history frames' cached K/V.

        The history is ``history_kv``'s: ``inputs.history`` is not read (its frames' K/V are what the cache holds).

        The KV cache's columns come out as [V_15; V_8 (cached); P_std; q8; q15]; the returned pad masks and groups
        follow that order, which the denoising steps' masks (by group) and positions (P_std's real tokens) respect.
        """
        rhos = () if self.temporal is None else self.temporal.frames.rhos
        if sorted(kv.rho for kv in history_kv) != sorted(rhos) or not rhos:
            raise ValueError(
                f"cached history for offsets {[kv.rho for kv in history_kv]}, expected one per history frame "
                f"{self.config.history_frame_offsets}"
            )
        history_kv = sorted(history_kv, key=lambda kv: self.temporal.frames[kv.rho].slot)  # prefix order
        std_embs, std_pads = self.embed_std_prefix(inputs)
        self.std_layout(inputs.images, std_embs.shape[1])  # checks pi05's prefix is the planned one
        bsize = std_embs.shape[0]
        temporal = self.temporal_layout()
        n_hist_tokens = len(history_kv) * self.history_tokens_per_frame
        n_queries = len(temporal) - n_hist_tokens
        row_embs, row_pads = std_embs, std_pads
        if n_queries:
            row_embs = torch.cat([std_embs, self.temporal.tokens.query_tokens(bsize, std_embs.dtype)], dim=1)
            row_pads = torch.cat([std_pads, std_pads.new_ones(bsize, n_queries)], dim=1)
        if self._backbone_dtype() == torch.bfloat16:
            row_embs = row_embs.to(torch.bfloat16)
        col_groups = self.sequence.cached_cols  # [V15; V8; P_std; q8; q15]
        col_pads = torch.cat([std_pads.new_ones(bsize, n_hist_tokens), row_pads], dim=1)
        position_ids = self.position_ids(std_pads, range(n_hist_tokens, n_hist_tokens + n_queries))
        # per layer: (B, H_kv, N, D) per frame -> (B, H_kv, H*N, D) in prefix order
        cache = DynamicCache(
            tuple(
                (torch.cat([kv.layers[i][0] for kv in history_kv], dim=2),
                 torch.cat([kv.layers[i][1] for kv in history_kv], dim=2),
                 history_kv[0].layers[i][2])
                for i in range(len(history_kv[0].layers))
            )
        )
        prefix_out, past_key_values = self._prefix_pass("cached", row_embs, row_pads, col_pads, position_ids,
                                                        past_key_values=cache)
        return prefix_out, past_key_values, col_pads, col_groups

    @torch.no_grad()
    def sample_actions(self, inputs: ModelInputs, noise=None, num_steps=None,
                       history_kv: list[HistoryKV] | None = None, **kwargs):
        """PI05Pytorch.sample_actions (RTC guided and trained included) over the temporal prefix.

        The history is ``inputs.history``'s features (the full prefix pass), or with ``history_kv`` the frames'
        background-pass K/V instead (``encode_prefix_cached``). pi05's own caller of the positional form,
        PI05Policy.predict_action_chunk, is overridden by TemporalFlowPolicy.predict_action_chunk."""
        tokens = inputs.tokens
        if num_steps is None:
            num_steps = self.config.num_inference_steps
        if noise is None:
            shape = (tokens.shape[0], self.config.chunk_size, self.config.max_action_dim)
            noise = self.sample_noise(shape, tokens.device)
        else:
            noise = noise.to(device=tokens.device, dtype=torch.float32)
        if history_kv is not None:
            _, past_key_values, prefix_pad_masks, prefix_groups = self.encode_prefix_cached(inputs, history_kv)
        else:
            _, past_key_values, prefix_pad_masks, prefix_groups = self.encode_prefix(inputs)
        past_key_values, prefix_pad_masks, prefix_groups = self.action_readable_cache(
            past_key_values, prefix_pad_masks, prefix_groups
        )
        rtc_mode, hard_prefix, hard_prefix_mask = "guided", None, None
        if self._rtc_enabled():
            rtc_mode = self.rtc_processor.rtc_config.mode
            if rtc_mode == "trained":  # as PI05Pytorch.sample_actions
                hard_prefix, hard_prefix_mask = _prepare_trained_rtc_prefix(
                    noise, kwargs.get("prev_chunk_left_over"), int(kwargs.get("inference_delay") or 0),
                    int(self.config.rtc_training_max_delay),
                )
        return euler_integrate(
            lambda x_t, t: self.denoise_step(prefix_pad_masks, past_key_values, x_t, t, prefix_groups=prefix_groups),
            noise,
            num_steps,
            rtc_processor=self.rtc_processor,
            rtc_enabled=self._rtc_enabled() and rtc_mode == "guided",
            inference_delay=kwargs.get("inference_delay"),
            prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
            execution_horizon=kwargs.get("execution_horizon"),
            hard_prefix=hard_prefix,
            hard_prefix_mask=hard_prefix_mask,
            precompute_times=self.precompute_denoise_times,
        )

    def action_readable_cache(self, past_key_values, prefix_pad_masks: Tensor, prefix_groups: TokenLayout):
        """The prefix KV cache restricted to the columns actions may read (eq. jointattn: never V8/V15 with queries).

        Every denoising step clones the cache and attends over it; columns no action row reads contribute exactly
        nothing (masked, or skipped by the block plan), so dropping them once leaves the velocities unchanged and
        makes each step's cache pi0.5's plus the two queries. multi_frame (actions read the history) keeps all.
        Returns (cache, pad masks, layout) over the kept columns, in their order. Which columns is decided on the host.
        """
        kind = self.sequence.prefix_variant(prefix_groups)  # "prefix" (full pass) or "cached" (replan)
        readable = self.sequence.readable[kind]
        if len(readable.kept) == len(prefix_groups):
            return past_key_values, prefix_pad_masks, prefix_groups
        first, last = readable.kept[0], readable.kept[-1] + 1
        index = slice(first, last) if readable.contiguous else self.sequence.readable_index(kind)

        def cut(x: Tensor) -> Tensor:  # (B, H_kv, P, D) -> (B, H_kv, kept, D)
            return x[:, :, index] if readable.contiguous else x.index_select(2, index)

        cache = DynamicCache(tuple((cut(k), cut(v), sliding) for k, v, sliding in past_key_values))
        return cache, prefix_pad_masks[:, index], readable.layout

    def denoise_step(self, prefix_pad_masks, past_key_values, x_t, timestep, *, prefix_groups):
        """One Euler step's velocity (PI05Pytorch.denoise_step) with the action rows of the shared layout."""
        suffix_embs, _, _, adarms_cond = self.embed_suffix(x_t, timestep)
        suffix_len = suffix_embs.shape[1]
        groups, pads = self.sequence_groups(prefix_pad_masks, prefix_groups, suffix_len)
        step = self.sequence.denoise_pass(prefix_groups)  # action rows over the cached prefix + suffix keys
        rows, plan = step.rows, self.sequence.kernel_plan(step.name, x_t.device)
        std_columns = self.sequence.std_columns(prefix_groups)[None]  # (1, P): P_std's columns, in any column order
        position_ids = self.action_positions(torch.sum(prefix_pad_masks & std_columns, dim=-1)[:, None], suffix_len)
        expert = self.paligemma_with_expert.gemma_expert.model
        use_attention_kernel(expert.config, KERNEL_NAME)
        # PaliGemmaWithExpertModel.forward's suffix-only call, one level down so the plan goes with it (block_plan):
        # actions never read V8/V15 (the plan's columns, or the dense mask)
        out = expert.forward(
            inputs_embeds=suffix_embs,
            attention_mask=self.attention_mask_4d(plan, rows, pads[:, -suffix_len:], groups, pads),
            position_ids=position_ids,
            past_key_values=clone_past_key_values(past_key_values),
            use_cache=False,
            adarms_cond=adarms_cond,
            block_plan=plan,
        )
        suffix_out = out.last_hidden_state[:, -self.config.chunk_size :].to(torch.float32)
        return self.action_out_proj(suffix_out)
