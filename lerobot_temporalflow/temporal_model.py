"""TemporalFlowPytorch: PI05Pytorch with the temporal pathway (paper §III-C, eq. prefix ... objective).

pi05's pieces are reused as they are (``embed_prefix`` for P_std, ``embed_suffix``, the joint
``PaliGemmaWithExpertModel.forward``, ``euler_integrate``); what changes is the prefix (history patches and queries
appended after P_std) and the attention mask, which comes from ``temporal.attention_layout`` instead of
``make_att_2d_masks``, identically for the training pass, the prefix/KV pass and every denoising step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.common.vla_utils import prepare_attention_masks_4d
from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch, clone_past_key_values
from torch import Tensor, nn

from .backbone import build_paligemma_with_expert
from .temporal import FlowDecoder, TemporalTokens, TokenGroup, build_attention_mask
from .temporal.block_attention import KERNEL_NAME, BlockPlan, block_sparse_attention, plan_blocks
from .temporal.block_attention import install as install_block_attention

HISTORY_GROUP = {0: TokenGroup.HISTORY_15, 1: TokenGroup.HISTORY_8}  # index in history_offsets -> group
QUERY_GROUP = {0: TokenGroup.QUERY_15, 1: TokenGroup.QUERY_8}


@dataclass
class History:
    """History-camera inputs for one forward.

    features: (B, H, N, D) SigLIP+projector features of the history frames in prefix order (long offset first).
    is_pad: (B, H) bool, True where the frame precedes the episode start (LeRobot repeats the first frame).
    """

    features: Tensor
    is_pad: Tensor


class TemporalPathway(nn.Module):
    """Every parameter the paper adds to pi05: frame-identity / invalid embeddings, q8/q15, decoders D8/D15."""

    def __init__(self, config, width: int):
        super().__init__()
        offsets = config.history_offsets
        self.history_index = [offsets.index(o) for o in config.history_frame_offsets]
        self.query_index = [offsets.index(o) for o in config.query_offsets]
        self.tokens = TemporalTokens(width, len(self.history_index), len(self.query_index))
        # "flow_8" / "flow_15": separate decoders, no shared parameters (eq. filmdecoder).
        self.decoders = nn.ModuleDict(
            {f"flow_{rho}": FlowDecoder(width, config.flow_decoder_hidden) for rho in config.query_offsets}
        )

    def groups(self) -> list[TokenGroup]:
        return [HISTORY_GROUP[i] for i in self.history_index] + [QUERY_GROUP[i] for i in self.query_index]


class TemporalFlowPytorch(PI05Pytorch):
    def __init__(self, config, rtc_processor=None):
        # Mirrors PI05Pytorch.__init__ (modeling_pi05.py:404-441) with the backbone taken from a size preset.
        nn.Module.__init__(self)
        self.config = config
        self.rtc_processor = rtc_processor
        if config.image_resolution[0] != config.image_resolution[1]:
            raise ValueError(f"PaliGemma expects a square image_resolution, got {config.image_resolution}")
        self.paligemma_with_expert = build_paligemma_with_expert(config)
        install_block_attention()  # routes pi05's attention through the plan-aware kernel (eager without a plan)
        vlm_width = self.paligemma_with_expert.paligemma.config.text_config.hidden_size
        expert_width = self.paligemma_with_expert.gemma_expert.config.hidden_size
        self.action_in_proj = nn.Linear(config.max_action_dim, expert_width)
        self.action_out_proj = nn.Linear(expert_width, config.max_action_dim)
        self.time_mlp_in = nn.Linear(expert_width, expert_width)
        self.time_mlp_out = nn.Linear(expert_width, expert_width)
        # Lives inside self.model so LeRobot's "model." key prefixing keeps it (notes: strict-load trap).
        self.temporal = TemporalPathway(config, vlm_width) if config.uses_history else None
        self.gradient_checkpointing_enabled = False
        if config.compile_model:
            torch.set_float32_matmul_precision("high")
            self.sample_actions = torch.compile(self.sample_actions, mode=config.compile_mode)
            self.forward = torch.compile(self.forward, mode=config.compile_mode)

    # Prefix --------------------------------------------------------------------------------------------------
    def embed_history_frame(self, frame: Tensor) -> Tensor:
        """(B, C, 224, 224) in [-1, 1] -> (B, N, D); the cache stores exactly this (eq. cachewrite).

        History frames are frozen visual tokens (paper §IV-D): no gradient, so training sees the same features
        the inference cache holds.
        """
        with torch.no_grad():
            return self.paligemma_with_expert.embed_image(frame)

    def embed_temporal_prefix(self, images, img_masks, tokens, masks, history: History | None):
        """P^0 = [P_std(V0, L, s); V15; V8; q8; q15] (eq. prefix).

        Returns embs (B, P, D), pad_masks (B, P) bool, groups (P,) long TokenGroup ids.
        """
        embs, pad_masks, _ = self.embed_prefix(images, img_masks, tokens, masks)  # pi05's P_std, untouched
        n_images = sum(self._num_image_tokens(img) for img in images)
        groups = [TokenGroup.IMAGE] * n_images + [TokenGroup.LANGUAGE] * (embs.shape[1] - n_images)
        if self.temporal is not None:
            if history is None:
                raise ValueError(f"history_mode={self.config.history_mode!r} needs history-frame features")
            bsize, n_hist, n_patch, width = history.features.shape
            hist = self.temporal.tokens.history_tokens(history.features.to(embs.dtype), history.is_pad)
            hist = hist.reshape(bsize, n_hist * n_patch, width)  # (B, H, N, D) -> (B, H*N, D)
            parts, pads = [embs, hist], [pad_masks, pad_masks.new_ones(bsize, n_hist * n_patch)]
            for group in self.temporal.groups()[:n_hist]:
                groups += [group] * n_patch
            if self.temporal.tokens.queries is not None:
                queries = self.temporal.tokens.query_tokens(bsize, embs.dtype)  # (B, Q, D)
                parts.append(queries)
                pads.append(pad_masks.new_ones(bsize, queries.shape[1]))
                groups += self.temporal.groups()[n_hist:]
            embs, pad_masks = torch.cat(parts, dim=1), torch.cat(pads, dim=1)
        return embs, pad_masks, torch.tensor([int(g) for g in groups], device=pad_masks.device)

    def _num_image_tokens(self, image: Tensor) -> int:
        patch = self.paligemma_with_expert.paligemma.config.vision_config.patch_size
        return (image.shape[-1] // patch) * (image.shape[-2] // patch)

    def sequence_layout(self, prefix_pad_masks: Tensor, prefix_groups: Tensor, suffix_len: int):
        """Groups (T,), pad masks (B, T) and the (B, T, T) may-attend matrix of prefix + action suffix."""
        bsize = prefix_pad_masks.shape[0]
        groups = torch.cat([prefix_groups, prefix_groups.new_full((suffix_len,), int(TokenGroup.ACTION))])
        pad = torch.cat([prefix_pad_masks, prefix_pad_masks.new_ones(bsize, suffix_len)], dim=1)
        return groups, pad, build_attention_mask(groups, pad, self.config.history_mode)

    # Training ------------------------------------------------------------------------------------------------
    def forward(self, images, img_masks, tokens, masks, actions, noise, time, history: History | None = None):
        """Returns (action losses (B, chunk, A) as pi05, {rho: predicted flow (B, N, 2)})."""
        time_expanded = time[:, None, None]
        x_t = time_expanded * noise + (1 - time_expanded) * actions  # as PI05Pytorch.forward
        u_t = noise - actions

        prefix_embs, prefix_pad_masks, prefix_groups = self.embed_temporal_prefix(
            images, img_masks, tokens, masks, history
        )
        suffix_embs, _, _, adarms_cond = self.embed_suffix(x_t, time)
        if self._backbone_dtype() == torch.bfloat16:
            suffix_embs, prefix_embs = suffix_embs.to(torch.bfloat16), prefix_embs.to(torch.bfloat16)

        groups, pad_masks, allowed = self.sequence_layout(prefix_pad_masks, prefix_groups, suffix_embs.shape[1])
        position_ids = torch.cumsum(pad_masks, dim=1) - 1  # appended tokens leave P_std's positions unchanged
        mask_4d = prepare_attention_masks_4d(allowed)
        plan = self.attention_plan(groups, groups)

        def forward_func(prefix_embs, suffix_embs, mask_4d, position_ids, adarms_cond):
            # The plan is set inside the checkpointed function so a gradient-checkpointing recompute uses it too.
            with block_sparse_attention(plan):
                (prefix_out, suffix_out), _ = self.paligemma_with_expert.forward(
                    attention_mask=mask_4d,
                    position_ids=position_ids,
                    past_key_values=None,
                    inputs_embeds=[prefix_embs, suffix_embs],
                    use_cache=False,
                    adarms_cond=[None, adarms_cond],
                )
            return prefix_out, suffix_out

        prefix_out, suffix_out = self._apply_checkpoint(
            forward_func, prefix_embs, suffix_embs, mask_4d, position_ids, adarms_cond
        )
        suffix_out = suffix_out[:, -self.config.chunk_size :].to(torch.float32)
        v_t = self._apply_checkpoint(self.action_out_proj, suffix_out)
        return F.mse_loss(u_t, v_t, reduction="none"), self.decode_flow(prefix_out, prefix_groups)

    def decode_flow(self, prefix_out: Tensor, prefix_groups: Tensor) -> dict[int, Tensor]:
        """D_rho(V_rho, z_rho) on the final prefix states (eq. filmdecoder); training only."""
        if self.temporal is None:
            return {}
        preds = {}
        for rho, qi in zip(self.config.query_offsets, self.temporal.query_index, strict=True):
            patch_pos = (prefix_groups == int(HISTORY_GROUP[qi])).nonzero().squeeze(-1)
            query_pos = (prefix_groups == int(QUERY_GROUP[qi])).nonzero().squeeze(-1)
            patches = prefix_out[:, patch_pos].float()  # (B, N, D) final V_rho states
            query = prefix_out[:, query_pos[0]].float()  # (B, D) z_rho
            preds[rho] = self.temporal.decoders[f"flow_{rho}"](patches, query)
        return preds

    def attention_plan(self, row_groups: Tensor, col_groups: Tensor) -> BlockPlan | None:
        """The blocks of the layout the joint attention evaluates (temporal/block_attention.py); None: dense."""
        if self.config.attention_kernel == "dense":
            return None
        return plan_blocks(row_groups, col_groups, self.config.history_mode)

    def _backbone_dtype(self) -> torch.dtype:
        return self.paligemma_with_expert.paligemma.model.language_model.layers[0].self_attn.q_proj.weight.dtype

    # Inference -----------------------------------------------------------------------------------------------
    def encode_prefix(self, images, img_masks, tokens, masks, history: History | None = None):
        """The prefix/KV pass (see openpi `sample_actions`): (prefix_out, past_key_values, pad_masks, groups)."""
        prefix_embs, prefix_pad_masks, prefix_groups = self.embed_temporal_prefix(
            images, img_masks, tokens, masks, history
        )
        allowed = build_attention_mask(prefix_groups, prefix_pad_masks, self.config.history_mode)
        position_ids = torch.cumsum(prefix_pad_masks, dim=1) - 1
        # pi05 sets "eager" here (modeling_pi05.py sample_actions); the plan-aware kernel is eager without a plan.
        self.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = KERNEL_NAME  # noqa: SLF001
        with block_sparse_attention(self.attention_plan(prefix_groups, prefix_groups)):
            (prefix_out, _), past_key_values = self.paligemma_with_expert.forward(
                attention_mask=prepare_attention_masks_4d(allowed),
                position_ids=position_ids,
                past_key_values=None,
                inputs_embeds=[prefix_embs, None],
                use_cache=True,
            )
        return prefix_out, past_key_values, prefix_pad_masks, prefix_groups

    @torch.no_grad()
    def sample_actions(self, images, img_masks, tokens, masks, noise=None, num_steps=None, history=None, **kwargs):
        if num_steps is None:
            num_steps = self.config.num_inference_steps
        if noise is None:
            shape = (tokens.shape[0], self.config.chunk_size, self.config.max_action_dim)
            noise = self.sample_noise(shape, tokens.device)
        _, past_key_values, prefix_pad_masks, prefix_groups = self.encode_prefix(
            images, img_masks, tokens, masks, history
        )
        return euler_integrate(
            lambda x_t, t: self.denoise_step(prefix_pad_masks, past_key_values, x_t, t, prefix_groups=prefix_groups),
            noise,
            num_steps,
            rtc_processor=self.rtc_processor,
            rtc_enabled=self._rtc_enabled(),
            inference_delay=kwargs.get("inference_delay"),
            prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
            execution_horizon=kwargs.get("execution_horizon"),
        )

    def denoise_step(self, prefix_pad_masks, past_key_values, x_t, timestep, *, prefix_groups):
        """One Euler step's velocity (PI05Pytorch.denoise_step) with the action rows of the shared layout."""
        suffix_embs, _, _, adarms_cond = self.embed_suffix(x_t, timestep)
        suffix_len = suffix_embs.shape[1]
        groups, _, allowed = self.sequence_layout(prefix_pad_masks, prefix_groups, suffix_len)
        action_rows = allowed[:, -suffix_len:, :]  # (B, S, P+S): actions never read V8/V15
        prefix_offsets = torch.sum(prefix_pad_masks, dim=-1)[:, None]
        position_ids = prefix_offsets + torch.arange(suffix_len, device=x_t.device)[None]  # = training's cumsum
        self.paligemma_with_expert.gemma_expert.model.config._attn_implementation = KERNEL_NAME  # noqa: SLF001
        # action rows over the cached prefix + suffix keys
        with block_sparse_attention(self.attention_plan(groups[-suffix_len:], groups)):
            outputs_embeds, _ = self.paligemma_with_expert.forward(
                attention_mask=prepare_attention_masks_4d(action_rows),
                position_ids=position_ids,
                past_key_values=clone_past_key_values(past_key_values),
                inputs_embeds=[None, suffix_embs],
                use_cache=False,
                adarms_cond=[None, adarms_cond],
            )
        suffix_out = outputs_embeds[1][:, -self.config.chunk_size :].to(torch.float32)
        return self.action_out_proj(suffix_out)
