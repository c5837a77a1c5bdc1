"""TemporalFlowPolicy: the LeRobot face of TemporalFlow-VLA (training forward, select_action, checkpoints).

Subclasses LeRobot's PI05Policy; the model itself is ``temporal_model.TemporalFlowPytorch``.
"""

from __future__ import annotations

import contextvars
import logging
from pathlib import Path

import numpy as np
import torch
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from lerobot.utils.import_utils import require_package
from torch import Tensor

from .configuration_temporalflow import TemporalFlowConfig
from .constants import FLOW_GRID, flow_key, flow_mask_key
from .flow.policy_plane import ImageTransform, transform_image
from .inference.history_cache import HistoryCache
from .temporal import group_names, masked_flow_loss
from .temporal_model import History, TemporalFlowPytorch

logger = logging.getLogger(__name__)

# Set while from_pretrained builds the policy: the checkpoint's weights replace any warm start, so skip it.
_LOADING_CHECKPOINT = contextvars.ContextVar("temporalflow_loading_checkpoint", default=False)


def to_siglip_input(img: Tensor, resolution: tuple[int, int]) -> Tensor:
    """(B, C, H, W) in [0, 1] -> (B, C, 224, 224) in [-1, 1], as PI05Policy._preprocess_images does for one image
    (modeling_pi05.py:975-996). The resize is the policy-plane mapping the flow labels are computed on
    (flow.policy_plane.transform_image), so history pixels and label patches line up by construction."""
    plane = transform_image(img.to(torch.float32), ImageTransform(size=resolution[0]))
    return plane * 2.0 - 1.0


class TemporalFlowPolicy(PI05Policy):
    config_class = TemporalFlowConfig
    name = "temporalflow"

    def __init__(self, config: TemporalFlowConfig, dataset_meta=None, **kwargs):
        # Mirrors PI05Policy.__init__ (modeling_pi05.py:720-744) with our model class.
        require_package("transformers", extra="pi")
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        self.init_rtc_processor()
        self.model = TemporalFlowPytorch(config, rtc_processor=self.rtc_processor)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        self.model.to(config.device)
        self.label_lookup = None
        if dataset_meta is not None and config.trains_flow:
            self.label_lookup = _open_label_lookup(config, dataset_meta)
        if config.init_from_pi05 and not _LOADING_CHECKPOINT.get():
            self.load_pi05_backbone(config.init_from_pi05)
        self.reset()

    def supports_rtc(self) -> bool:
        # RTC's engine only forwards the latest observation to predict_action_chunk, so the history cache would
        # miss every tick in between; with history the policy would silently lose its temporal pathway.
        return not self.config.uses_history

    # Checkpoints ---------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, strict: bool = True, **kwargs):
        """Our own checkpoints load strictly through LeRobot's generic loader (PreTrainedPolicy.from_pretrained);
        PI05Policy's loader would swallow a mismatch into a printed warning. pi05 checkpoints: `init_from_pi05`."""
        token = _LOADING_CHECKPOINT.set(True)
        try:
            return PreTrainedPolicy.from_pretrained.__func__(
                cls, pretrained_name_or_path, config=config, strict=strict, **kwargs
            )
        finally:
            _LOADING_CHECKPOINT.reset(token)

    def load_pi05_backbone(self, source: str | Path) -> list[str]:
        """Warm start from a pi05 checkpoint (hub id or local dir). Backbone weights load; the temporal modules
        start fresh and are logged; any other mismatch is an error. Returns the freshly initialised keys."""
        from safetensors.torch import load_file
        from transformers.utils import cached_file

        resolved = cached_file(str(source), "model.safetensors")
        state = self._fix_pytorch_state_dict_keys(load_file(resolved), self.config)  # pi05's key fixes
        state = {k if k.startswith("model.") else f"model.{k}": v for k, v in state.items()}  # as PI05Policy
        own = self.state_dict()
        shape_mismatch = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
        missing, unexpected = self.load_state_dict(
            {k: v for k, v in state.items() if k not in shape_mismatch}, strict=False
        )
        new_keys = [k for k in missing if k.startswith("model.temporal.")]
        problems = {
            "missing (not in the checkpoint)": [k for k in missing if k not in new_keys],
            "unexpected (not in this model)": list(unexpected),
            "shape mismatch": [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                               for k in shape_mismatch],
        }
        problems = {kind: keys for kind, keys in problems.items() if keys}
        if problems:
            detail = "; ".join(f"{len(v)} {kind}, e.g. {v[:3]}" for kind, v in problems.items())
            raise ValueError(
                f"init_from_pi05={source!s}: the checkpoint does not match model_size={self.config.model_size!r} "
                f"({detail}). Use a pi05 checkpoint of the same size."
            )
        logger.info("init_from_pi05=%s: backbone loaded; %d new temporal parameters start fresh: %s",
                    source, len(new_keys), new_keys)
        return new_keys

    def _get_default_peft_targets(self) -> dict:
        targets = super()._get_default_peft_targets()
        # The temporal pathway is new: train it fully and save it with the adapter.
        targets["modules_to_save"] = ["temporal"] if self.config.uses_history else []
        return targets

    # Inputs --------------------------------------------------------------------------------------------------
    @property
    def history_camera(self) -> str | None:
        return self.config.history_camera if self.config.uses_history else None

    def _split_history_camera(self, batch: dict[str, Tensor]):
        """Current-frame batch for P_std (pi05's path, untouched) and the (B, H, C, H', W') history frames + is_pad,
        or None when the batch has no time axis (inference: the history cache supplies the frames)."""
        cam = self.history_camera
        if cam is None:
            return batch, None
        if cam not in batch:
            raise KeyError(f"history camera {cam!r} missing from the batch (keys: {sorted(batch)})")
        frames = batch[cam]
        if frames.dim() == 4:
            return batch, None
        n_hist = len(self.config.history_frame_offsets)
        if frames.dim() != 5 or frames.shape[1] != n_hist + 1:
            raise ValueError(
                f"{cam}: expected (B, {n_hist + 1}, C, H, W) frames at offsets "
                f"{self.config.image_observation_delta_indices}, got {tuple(frames.shape)}"
            )
        is_pad = batch.get(f"{cam}_is_pad")
        if is_pad is None:
            is_pad = torch.zeros(frames.shape[:2], dtype=torch.bool, device=frames.device)
        current = {**batch, cam: frames[:, -1]}
        return current, (frames[:, :-1], is_pad[:, :-1].bool())

    def _encode_history(self, frames: Tensor, is_pad: Tensor) -> History:
        device = next(self.parameters()).device
        feats = [
            self.model.embed_history_frame(to_siglip_input(frames[:, i].to(device), self.config.image_resolution))
            for i in range(frames.shape[1])
        ]
        return History(torch.stack(feats, dim=1), is_pad.to(device))  # (B, H, N, D)

    def _model_inputs(self, batch: dict[str, Tensor]):
        current, history_frames = self._split_history_camera(batch)
        images, img_masks = self._preprocess_images(current)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        history = None
        if history_frames is not None:
            history = self._encode_history(*history_frames)
        return images, img_masks, tokens, masks, history

    # Training ------------------------------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """L = L_action + lambda * L_temp (eq. objective); reports each term and the valid-patch fraction."""
        images, img_masks, tokens, masks, history = self._model_inputs(batch)
        if self.config.uses_history and history is None:
            raise ValueError(
                f"training needs {self.history_camera} at offsets {self.config.image_observation_delta_indices}: "
                "build the dataset through lerobot's make_dataset (or delta_timestamps from the config)"
            )
        actions = self.prepare_action(batch)
        noise = self.model.sample_noise(actions.shape, actions.device)
        time = self.model.sample_time(actions.shape[0], actions.device)
        action_losses, flow_preds = self.model.forward(images, img_masks, tokens, masks, actions, noise, time, history)
        action_losses = action_losses[:, :, : self.config.output_features[ACTION].shape[0]]
        per_sample = action_losses.mean(dim=(1, 2))  # (B,)
        info = {"loss_per_dim": action_losses.mean(dim=[0, 1]).detach().cpu().numpy().tolist(),
                "action_loss": per_sample.mean().item()}

        if self.config.trains_flow:
            flow_losses, valid, total = [], 0.0, 0
            for rho in self.config.query_offsets:
                target, mask = self._flow_target(batch, rho, history)
                loss_rho, n_valid = masked_flow_loss(flow_preds[rho], target, mask, self.config.flow_huber_delta)
                flow_losses.append(loss_rho)
                info[f"flow_loss_{rho}"] = loss_rho.mean().item()
                valid, total = valid + n_valid.sum().item(), total + mask.numel()
            temp = torch.stack(flow_losses).mean(0)  # L_temp = mean over the queries (eq. temploss), (B,)
            per_sample = per_sample + self.config.flow_loss_weight * temp
            info["flow_loss"] = temp.mean().item()
            info["flow_valid_fraction"] = valid / total

        if reduction == "none":
            info["loss"] = per_sample.mean().item()
            return per_sample, info
        loss = per_sample.mean()
        info["loss"] = loss.item()
        return loss, info

    def _flow_target(self, batch, rho: int, history: History) -> tuple[Tensor, Tensor]:
        """Label (B, 256, 2) and mask (B, 256) for interval rho; a padded source frame masks everything."""
        if flow_key(rho) in batch:
            target, mask = batch[flow_key(rho)], batch[flow_mask_key(rho)]
        elif self.label_lookup is not None:
            if "index" not in batch:
                raise KeyError("flow labels are looked up by the batch's global 'index', which is missing")
            target, mask = self.label_lookup(batch["index"], rho)
        else:
            raise ValueError(
                f"flow_loss_weight={self.config.flow_loss_weight} but the batch has no {flow_key(rho)!r} labels. "
                "Label the dataset (lerobot-temporalflow-label) or train without flow (--policy.flow_loss_weight=0)."
            )
        device = history.features.device
        target = target.to(device, torch.float32).reshape(-1, FLOW_GRID * FLOW_GRID, 2)  # (B,16,16,2)->(B,256,2)
        mask = mask.to(device, torch.float32).reshape(-1, FLOW_GRID * FLOW_GRID)  # (B,16,16)->(B,256)
        frame = self.config.history_frame_offsets.index(rho)
        return target, mask * (~history.is_pad[:, frame])[:, None].float()

    # Introspection -------------------------------------------------------------------------------------------
    @torch.no_grad()
    def attention_layout(self, batch: dict[str, Tensor]) -> tuple[list[str], Tensor]:
        """(group name of every prefix+suffix position, (B, T, T) bool may-attend matrix) that forward uses."""
        images, img_masks, tokens, masks, history = self._model_inputs(batch)
        if self.config.uses_history and history is None:
            # A single-frame (inference) batch: the layout depends on token counts and padding only, so stand-in
            # features suffice. Reading the cache here would advance its replan schedule and evict entries.
            n_patch = self.model._num_image_tokens(images[0])
            width = self.model.paligemma_with_expert.paligemma.config.text_config.hidden_size
            n_hist = len(self.config.history_frame_offsets)
            history = History(images[0].new_zeros(tokens.shape[0], n_hist, n_patch, width),
                              torch.zeros(tokens.shape[0], n_hist, dtype=torch.bool, device=tokens.device))
        _, prefix_pad, prefix_groups = self.model.embed_temporal_prefix(images, img_masks, tokens, masks, history)
        groups, _, allowed = self.model.sequence_layout(prefix_pad, prefix_groups, self.config.chunk_size)
        return group_names(groups), allowed

    # Inference -----------------------------------------------------------------------------------------------
    def reset(self):
        super().reset()
        old = getattr(self, "history_cache", None)
        if old is not None:
            old.close()
        self.history_cache = None
        if self.config.uses_history:
            self.history_cache = HistoryCache(
                encode=self.model.embed_history_frame,
                offsets=self.config.history_frame_offsets,
                n_action_steps=self.config.n_action_steps,
                mode=self.config.history_cache,
            )

    def close(self) -> None:
        """Stop the history worker (also happens on reset and garbage collection)."""
        if self.history_cache is not None:
            self.history_cache.close()

    def _observe(self, batch: dict[str, Tensor]) -> None:
        cam = self.history_camera
        if cam is None:
            return
        if cam not in batch:
            raise KeyError(f"history camera {cam!r} missing from the observation (keys: {sorted(batch)})")
        if batch[cam].dim() != 4:
            raise ValueError(f"{cam}: select_action expects one (B, C, H, W) frame per step, got {tuple(batch[cam].shape)}")
        device = next(self.parameters()).device
        self.history_cache.observe(to_siglip_input(batch[cam].to(device), self.config.image_resolution))

    def _history_from_cache(self, step: int | None = None) -> History:
        feats, is_pad, _ = self.history_cache.history_at_replan(step)
        return History(feats, is_pad)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor]) -> Tensor:
        """Every control step: the frame enters the history cache; a replan happens when the queue is empty."""
        self.eval()
        self._observe(batch)
        if len(self._action_queue) == 0:
            actions = self._predict_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))  # (B, n, A) -> (n, B, A)
        return self._action_queue.popleft()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """A chunk for this observation. A batch with a (B, T, C, H, W) history camera brings its own history;
        a single frame is recorded in the history cache first (callers that skip select_action, e.g. a server)."""
        self.eval()
        cam = self.history_camera
        if cam is not None and cam in batch and batch[cam].dim() == 4:
            self._observe(batch)
        return self._predict_chunk(batch, **kwargs)

    def _predict_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None,
                       history_step: int | None = None, **kwargs) -> Tensor:
        """history_step: the cache step this observation was recorded at (default: the latest; the policy server
        replans on an observation that may be older than the latest it recorded)."""
        images, img_masks, tokens, masks, history = self._model_inputs(batch)
        if self.config.uses_history and history is None:
            history = self._history_from_cache(history_step)
        actions = self.model.sample_actions(images, img_masks, tokens, masks, noise=noise, history=history, **kwargs)
        return actions[:, :, : self.config.output_features[ACTION].shape[0]]


def _open_label_lookup(config: TemporalFlowConfig, dataset_meta):
    """Labels for training: the dataset's own label features, or the sidecar found in its root (looked up by the
    global frame index). None of them with lambda > 0 is a start-up error, never a NaN loss later."""
    features = getattr(dataset_meta, "features", {}) or {}
    if all(flow_key(rho) in features for rho in config.query_offsets):
        return None  # materialized into the dataset (add_features): they arrive in the batch
    from .data.label_store import find_label_store

    root = getattr(dataset_meta, "root", None)
    store = find_label_store(root) if root is not None else None
    if store is None:
        raise ValueError(
            f"flow_loss_weight={config.flow_loss_weight} with history_mode={config.history_mode!r} needs temporal-flow "
            f"labels, but dataset {getattr(dataset_meta, 'repo_id', '?')} (root {root}) has neither "
            f"{flow_key(config.query_offsets[0])!r} features nor a label sidecar. Run `lerobot-temporalflow-label` "
            "on it, or set --policy.flow_loss_weight=0 (the '2Q w/o flow' ablation)."
        )
    return SidecarLabels(store, dataset_meta, config.query_offsets)


class SidecarLabels:
    """Flow labels of a batch looked up by its global frame `index` in the memory-mapped sidecar (no dataset copy)."""

    def __init__(self, store, dataset_meta, intervals: tuple[int, ...]):
        store.check_fresh(dataset_meta.root)  # refuses labels of another dataset state
        missing = [rho for rho in intervals if rho not in store.intervals]
        if missing:
            raise ValueError(f"{store.dir}: labels for intervals {store.intervals}, the policy needs {missing}")
        if store.num_frames != dataset_meta.total_frames:
            raise ValueError(f"{store.dir}: labels for {store.num_frames} frames, dataset has {dataset_meta.total_frames}")
        self.store = store
        self._arrays = None  # mapped lazily, after any fork

    def __call__(self, index: Tensor, rho: int) -> tuple[Tensor, Tensor]:
        if self._arrays is None:
            self._arrays = self.store.arrays(mmap=True)
        idx = index.detach().cpu().long().numpy()
        flow = torch.from_numpy(np.asarray(self._arrays[f"flow_{rho}"][idx], dtype=np.float32))  # (B, 16, 16, 2)
        mask = torch.from_numpy(np.asarray(self._arrays[f"mask_{rho}"][idx], dtype=np.float32))  # (B, 16, 16)
        return flow, mask
