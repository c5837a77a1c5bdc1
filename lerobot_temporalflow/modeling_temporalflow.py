"""TemporalFlowPolicy: the LeRobot face of TemporalFlow-VLA (training forward, select_action, checkpoints).

Subclasses LeRobot's PI05Policy; the model itself is ``temporal_model.TemporalFlowPytorch``.
"""

import contextvars
import logging
import zlib
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from lerobot.policies.pi05.modeling_pi05 import (
    PI05Policy,
    _reduce_training_rtc_loss,
    _sample_training_rtc_prefix_mask,
)
from lerobot.policies import ChunkPolicySpec, ExecutionMode
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor

from .configuration_temporalflow import TemporalFlowConfig
from .constants import FLOW_GRID, flow_key, flow_mask_key
from .flow.policy_plane import ImageTransform, transform_image
from .inference.history_cache import HistoryCache
from .inference.history_wire import as_time_axis, history_feature_names
from .temporal import masked_flow_loss
from .temporal_model import History, HistoryKV, ModelInputs, TemporalFlowPytorch

logger = logging.getLogger(__name__)

# Set while from_pretrained builds the policy: the checkpoint's weights replace any warm start, so skip it.
_LOADING_CHECKPOINT = contextvars.ContextVar("temporalflow_loading_checkpoint", default=False)


def to_siglip_input(img: Tensor, resolution: tuple[int, int]) -> Tensor:
    """(B, C, H, W) in [0, 1] -> (B, C, 224, 224) in [-1, 1], as PI05Policy._preprocess_images does for one image.
    The resize is the policy-plane mapping the flow labels are computed on (flow.policy_plane.transform_image), so
    history pixels and label patches line up by construction."""
    plane = transform_image(img.to(torch.float32), ImageTransform(size=resolution[0]))
    return plane * 2.0 - 1.0


@dataclass(frozen=True)
class FlowLoss:
    """L_flow^rho of one query (eq. temploss), per sample, from temporal.masked_flow_loss."""

    loss: Tensor  # (B,) masked Huber loss over the valid patches; exactly 0 for a sample without one
    valid_patches: Tensor  # (B,) float: patches the label marks valid and whose source frame t-rho is real
    patches: int  # label patches in the batch, valid or not (B * 256): the valid fraction's denominator


@dataclass(frozen=True)
class TrainingLosses:
    """What ``TemporalFlowPolicy.losses`` returns: every term of the objective as a tensor, none read back.

    action: () the action flow-matching loss as PI05Policy.forward's reduction="mean" reduces it (the global mean
    over the valid steps and dims); action_per_sample (B,): its reduction="none" (each sample's mean over its valid
    steps); action_per_dim (A,): the mean over the valid steps of each action dim (PI05Policy.forward's
    loss_per_dim); flow {rho: FlowLoss}: per query offset, in config.query_offsets order, empty without a flow term;
    predicted_flow {rho: (B, 256, 2)}: the decoded flow (empty unless decoded); history: the History the model saw
    (None without a history pathway)."""

    action: Tensor
    action_per_sample: Tensor
    action_per_dim: Tensor
    flow: dict[int, FlowLoss]
    predicted_flow: dict[int, Tensor]
    history: History | None

    @property
    def temporal_per_sample(self) -> Tensor | None:
        """L_temp per sample (B,): the mean over the queries (eq. temploss); None without a flow term."""
        if not self.flow:
            return None
        return torch.stack([term.loss for term in self.flow.values()]).mean(0)  # (Q, B) -> (B,)


def _read_back(values: dict) -> dict:
    """Every logged tensor in one device-to-host copy: a () tensor becomes a float, a (n,) one a list of floats.

    One transfer where reading each value (.item(), .cpu()) would wait on the device once per value. The values are
    floating point (losses and patch counts); torch.cat promotes mixed precisions to the widest, which holds every
    narrower value exactly, so the floats are those that .item() or .cpu().numpy().tolist() would give."""
    flat = torch.cat([v.detach().reshape(-1) for v in values.values()]).tolist()
    out, start = {}, 0
    for key, v in values.items():
        out[key] = flat[start] if v.dim() == 0 else flat[start : start + v.numel()]
        start += v.numel()
    return out


def _grad_shares(norms: dict[str, float]) -> dict[str, float]:
    """TemporalFlowPolicy.grad_share's report from its gradient norms on the host: per site, the two norms and
    grad_share_temp_<site> = |g_temp| / (|g_temp| + |g_action|), 0 when neither term sends gradient there."""
    info = {}
    for key in norms:
        if key.startswith("grad_norm_action_"):
            site = key[len("grad_norm_action_"):]
            g_act, g_temp = norms[key], norms[f"grad_norm_temp_{site}"]
            info[f"grad_norm_action_{site}"], info[f"grad_norm_temp_{site}"] = g_act, g_temp
            info[f"grad_share_temp_{site}"] = g_temp / (g_temp + g_act) if g_temp + g_act > 0 else 0.0
    return info


class TemporalFlowPolicy(PI05Policy):
    config_class = TemporalFlowConfig
    name = "temporalflow"
    model_class = TemporalFlowPytorch  # PI05Policy.__init__ builds self.model from this
    use_native_pretrained_loader = True

    def __init__(self, config: TemporalFlowConfig, dataset_meta=None, **kwargs):
        super().__init__(config)  # validate_features, RTC processor, model, checkpointing, device, reset()
        if dataset_meta is not None and getattr(dataset_meta, "fps", None):
            config.record_dataset_fps(dataset_meta.fps, f"dataset {getattr(dataset_meta, 'repo_id', '?')}")
        # The flow labels are not the policy's to find: they join the batch on the dataset side (the plugin's
        # make_dataset hook, data/training_labels.py), checked there; forward reads batch[flow_key(rho)].
        if config.init_from_pi05 and not _LOADING_CHECKPOINT.get():
            self.load_pi05_backbone(config.init_from_pi05)

    def supports_rtc(self) -> bool:
        # RTC's engine only forwards the latest observation to predict_action_chunk, so the history cache (or MEM's
        # memory queue) would miss every tick in between; the policy would silently lose its history.
        return not (self.config.uses_history or self.config.uses_memory)

    # Checkpoints ---------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, strict: bool = True, **kwargs):
        """Our own checkpoints load strictly through LeRobot's generic loader (PreTrainedPolicy.from_pretrained);
        pi05's conversion loader would swallow a mismatch into a printed warning. pi05 checkpoints: `init_from_pi05`."""
        token = _LOADING_CHECKPOINT.set(True)
        try:  # use_native_pretrained_loader: PI05Policy defers to PreTrainedPolicy.from_pretrained
            return super().from_pretrained(pretrained_name_or_path, config=config, strict=strict, **kwargs)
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
        or None when the batch brings no history (select_action: the history cache supplies the frames).

        One history format: the history camera as a time axis with ``<camera>_is_pad``, as LeRobotDataset writes it
        at the config's delta indices. A remote request's history features are converted to it at the edge
        (predict_action_chunk, history_wire.as_time_axis)."""
        cam = self.history_camera
        if cam is None:
            return batch, None
        if cam not in batch:
            raise KeyError(f"history camera {cam!r} missing from the batch (keys: {sorted(batch)})")
        frames = batch[cam]
        n_hist = len(self.config.history_frame_offsets)
        if frames.dim() == 4:
            return batch, None
        if frames.dim() != 5 or frames.shape[1] != n_hist + 1:
            raise ValueError(
                f"{cam}: expected (B, {n_hist + 1}, C, H, W) frames at offsets "
                f"{self.config.image_observation_delta_indices}, got {tuple(frames.shape)}"
            )
        is_pad = batch.get(f"{cam}_is_pad")
        if is_pad is None:
            # "all valid" would be a guess: an episode start's clamped frames would enter as real motion and the
            # invalid-frame embedding would never train. LeRobotDataset writes the key at the config's delta indices.
            raise KeyError(
                f"{cam}: a (B, {n_hist + 1}, C, H, W) history batch needs {cam}_is_pad (B, {n_hist + 1}) bool, which "
                f"LeRobotDataset writes for delta_timestamps; the batch has {sorted(k for k in batch if 'is_pad' in k)}"
            )
        if tuple(is_pad.shape) != tuple(frames.shape[:2]):
            raise ValueError(f"{cam}_is_pad must have shape {tuple(frames.shape[:2])}, got {tuple(is_pad.shape)}")
        current = {**batch, cam: frames[:, -1]}
        return current, (frames[:, :-1], is_pad[:, :-1].bool())

    def _brings_memory(self, batch: dict[str, Tensor]) -> bool:
        """A time axis on a camera: the batch carries its MEM frames (as PI05Policy.predict_action_chunk decides)."""
        return any(key in batch and batch[key].ndim == 5 for key in self.config.image_features)

    def _check_memory_frames(self, batch: dict[str, Tensor]) -> None:
        """mem training: every camera at the MEM offsets; a single frame would train pi05 without memory."""
        want = self.config.memory_frames
        for key in self.config.image_features:
            if key in batch and (batch[key].ndim != 5 or batch[key].shape[1] != want):
                raise ValueError(
                    f"history_mode='mem' trains on {want} frames per camera at offsets "
                    f"{self.config.image_observation_delta_indices}, but {key} is {tuple(batch[key].shape)}: build "
                    "the dataset through lerobot's make_dataset (or delta_timestamps from the config)"
                )

    def _batch_brings_history(self, batch: dict[str, Tensor]) -> bool:
        cam = self.history_camera
        return cam is not None and cam in batch and batch[cam].dim() == 5

    def _encode_history(self, frames: Tensor, is_pad: Tensor) -> History:
        device = next(self.parameters()).device
        bsize, n_hist = frames.shape[:2]
        # Every history frame through SigLIP in one call: (B, H, C, h, w) -> (B*H, C, h, w) -> (B*H, N, D)
        flat = to_siglip_input(frames.flatten(0, 1).to(device), self.config.image_resolution)
        feats = self.model.embed_history_frame(flat)
        return History(feats.unflatten(0, (bsize, n_hist)), is_pad.to(device))  # (B*H, N, D) -> (B, H, N, D)

    def model_inputs(self, batch: dict[str, Tensor]) -> ModelInputs:
        """A preprocessed batch as the model reads it: pi05's prefix inputs of the current frame (as
        PI05Policy.forward prepares them) and, when the batch brings its history camera's past frames, their
        features (``history``; None for a single frame, whose history the cache supplies at a replan)."""
        current, history_frames = self._split_history_camera(batch)
        images, image_masks = self._preprocess_images(current)
        history = None
        if history_frames is not None:
            history = self._encode_history(*history_frames)
        return ModelInputs(images, image_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK],
                           history)

    # Training ------------------------------------------------------------------------------------------------
    def losses(self, batch: dict[str, Tensor], noise: Tensor | None = None, time: Tensor | None = None, *,
               sample_rtc_prefix: bool = True, flow_loss: bool | None = None,
               decode_flow: bool | None = None) -> TrainingLosses:
        """The terms of L = L_action + lambda * L_temp (eq. objective) for a preprocessed batch, as tensors on the
        model's device. Nothing is read back to the host, so a caller reduces, weights or logs them as it needs;
        ``forward`` is the training caller. The flow labels are the batch's ``flow_key(rho)`` / ``flow_mask_key(rho)``
        (joined on the dataset side); a batch without them is refused before the model runs.

        noise (B, chunk, max_action_dim), time (B,): the flow-matching draw; None draws from pi05's own
        distributions (PI05Pytorch.sample_noise / sample_time), as PI05Policy.forward does.
        sample_rtc_prefix: sample training-time RTC's clean action prefix (config.rtc_training_max_delay) and leave
        it out of the action loss, as PI05Policy.forward; False scores every step (an evaluation at a matched draw).
        flow_loss: score each query's decoded flow against its labels; None: when the objective has a flow term
        (config.trains_flow). decode_flow: run the flow decoders D_rho (``predicted_flow``); None: when flow_loss.
        """
        flow_loss = self.config.trains_flow if flow_loss is None else flow_loss
        decode_flow = flow_loss if decode_flow is None else decode_flow
        if flow_loss and not decode_flow:
            raise ValueError("flow_loss=True scores the decoded flow: it needs decode_flow=True (or None)")
        if flow_loss:
            self._check_flow_labels(batch)
        inputs = self.model_inputs(batch)
        if self.config.uses_history and inputs.history is None:
            raise ValueError(
                f"training needs {self.history_camera} at offsets {self.config.image_observation_delta_indices}: "
                "build the dataset through lerobot's make_dataset (or delta_timestamps from the config)"
            )
        if self.config.uses_memory:
            self._check_memory_frames(batch)
        actions = self.prepare_action(batch)
        if noise is None:
            noise = self.model.sample_noise(actions.shape, actions.device)
        if time is None:
            time = self.model.sample_time(actions.shape[0], actions.device)
        # Training-time RTC's clean prefix and padded steps past the episode end leave the action loss, exactly as
        # PI05Policy.forward.
        prefix_mask = None
        if sample_rtc_prefix:
            prefix_mask = _sample_training_rtc_prefix_mask(
                actions.shape[0], actions.shape[1], self.config.rtc_training_max_delay, actions.device
            )
        action_losses, flow_preds = self.model.forward(
            inputs, actions, noise, time, prefix_mask=prefix_mask, decode_flow=decode_flow
        )
        action_losses = action_losses[:, :, : self.config.output_features[ACTION].shape[0]]
        loss_mask = prefix_mask
        if (is_pad := batch.get("action_is_pad")) is not None:
            is_pad = torch.as_tensor(is_pad, dtype=torch.bool, device=action_losses.device)
            if is_pad.shape != action_losses.shape[:2]:  # PI05Policy.forward's check
                raise ValueError(
                    f"action_is_pad must have shape {tuple(action_losses.shape[:2])}, got {tuple(is_pad.shape)}"
                )
            loss_mask = is_pad if loss_mask is None else loss_mask | is_pad
        if loss_mask is None:
            per_dim = action_losses.mean(dim=(0, 1))
        else:
            valid = (~loss_mask).unsqueeze(-1).expand_as(action_losses)
            per_dim = (action_losses * valid).sum(dim=(0, 1)) / valid.sum(dim=(0, 1)).clamp(min=1)

        flow = {}
        if flow_loss:
            for rho in self.config.query_offsets:
                target, mask = self.flow_target(batch, rho, inputs.history)
                loss_rho, n_valid = masked_flow_loss(flow_preds[rho], target, mask, self.config.flow_huber_delta)
                flow[rho] = FlowLoss(loss=loss_rho, valid_patches=n_valid, patches=mask.numel())
        return TrainingLosses(
            # "mean" is pi05's global mean over valid steps (not the mean of per-sample means when steps are masked)
            action=_reduce_training_rtc_loss(action_losses, loss_mask, reduction="mean"),
            action_per_sample=_reduce_training_rtc_loss(action_losses, loss_mask, reduction="none"),
            action_per_dim=per_dim,
            flow=flow,
            predicted_flow=flow_preds,
            history=inputs.history,
        )

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """L = L_action + lambda * L_temp (eq. objective); reports each term and the valid-patch fraction.

        The terms come from ``losses``; the report reaches the host in one copy (``_read_back``), where
        PI05Policy.forward reads loss_per_dim and loss separately."""
        terms = self.losses(batch)
        loss, per_sample = terms.action, terms.action_per_sample
        action_term, temp_term = loss, None
        logged = {"loss_per_dim": terms.action_per_dim, "action_loss": terms.action}
        valid_counts = {}
        if terms.flow:
            for rho, term in terms.flow.items():
                logged[f"flow_loss_{rho}"] = term.loss.mean()
                valid_counts[rho] = term.valid_patches.sum()
            temp = terms.temporal_per_sample  # L_temp = mean over the queries (eq. temploss), (B,)
            per_sample = per_sample + self.config.flow_loss_weight * temp
            temp_mean = temp.mean()
            temp_term = self.config.flow_loss_weight * temp_mean
            loss = loss + temp_term
            logged["flow_loss"] = temp_mean
        out = per_sample if reduction == "none" else loss
        grad_norms = self._grad_norms(action_term, temp_term) if self._grad_share_due() else {}
        host = _read_back({**logged, **{("valid", rho): n for rho, n in valid_counts.items()}, **grad_norms,
                           "loss": per_sample.mean() if reduction == "none" else loss})
        info = {key: host[key] for key in logged}
        if terms.flow:
            valid = sum(host["valid", rho] for rho in terms.flow)  # Python floats, summed in query order
            info["flow_valid_fraction"] = valid / sum(term.patches for term in terms.flow.values())
        if grad_norms:
            info.update(_grad_shares({key: host[key] for key in grad_norms}))
        info["loss"] = host["loss"]
        return out, info

    def _grad_share_due(self) -> bool:
        """Every grad_share_freq-th training forward. lerobot-train runs one forward per step (without gradient
        accumulation) and logs the window's average of each reported metric at step % log_freq == 0 (``is_log_step``
        in lerobot_train.train), so with grad_share_freq = log_freq every logged window holds one measurement whatever
        step the run resumed from."""
        if not (self.config.grad_share_freq and self.training and torch.is_grad_enabled()):
            return False
        self._train_forwards = getattr(self, "_train_forwards", 0) + 1
        return self._train_forwards % self.config.grad_share_freq == 0

    def grad_share(self, action_term: Tensor, temp_term: Tensor | None) -> dict[str, float]:
        """How much gradient lambda*L_temp and L_action each send into the queries and into the VLM's last layer
        (is the flow term doing anything?). grad_share_temp_* = |g_temp| / (|g_temp| + |g_action|),
        exactly 0 when the objective has no flow term (lambda = 0 or no queries). The two autograd.grad calls keep
        the graph, so the training backward that follows is unchanged and .grad is never touched."""
        norms = self._grad_norms(action_term, temp_term)
        return _grad_shares(_read_back(norms)) if norms else {}

    def _grad_norms(self, action_term: Tensor, temp_term: Tensor | None) -> dict[str, Tensor]:
        """grad_share's gradient norms as () tensors, {grad_norm_action_<site>, grad_norm_temp_<site>} per site, so
        that forward reads them back with the rest of its report; {} when no site trains."""
        sites = {}
        if self.model.temporal is not None and self.model.temporal.tokens.queries is not None:
            sites["queries"] = [self.model.temporal.tokens.queries]
        last = self.model.paligemma_with_expert.paligemma.model.language_model.layers[-1]
        sites["vlm"] = [p for p in last.parameters() if p.requires_grad]  # empty when the VLM is frozen
        sites = {name: params for name, params in sites.items() if params and all(p.requires_grad for p in params)}
        params = [p for group in sites.values() for p in group]
        if not params:
            return {}
        zero = params[0].new_zeros((), dtype=torch.float32)  # the norm of no gradient, as the fp32 norms below

        def norms(term: Tensor | None) -> list[Tensor]:
            if term is None or not term.requires_grad:
                return [zero] * len(sites)
            grads = iter(torch.autograd.grad(term, params, retain_graph=True, allow_unused=True))
            out = []
            for group in sites.values():
                squares = [g.float().pow(2).sum() for g in (next(grads) for _ in group) if g is not None]
                out.append(torch.stack(squares).sum().sqrt() if squares else zero)
            return out

        out = {}
        for name, g_act, g_temp in zip(sites, norms(action_term), norms(temp_term), strict=True):
            out[f"grad_norm_action_{name}"], out[f"grad_norm_temp_{name}"] = g_act, g_temp
        return out

    def _check_flow_labels(self, batch, offsets: tuple[int, ...] | None = None) -> None:
        """The batch carries the label and mask of every query offset (``offsets``: the config's), or one error that
        says where they come from."""
        offsets = self.config.query_offsets if offsets is None else offsets
        missing = [key for rho in offsets for key in (flow_key(rho), flow_mask_key(rho)) if key not in batch]
        if not missing:
            return
        raise ValueError(
            f"the flow term (flow_loss_weight={self.config.flow_loss_weight}) scores the queries {list(offsets)} "
            f"against flow labels, but the batch has no {missing}: the labels join the batch on the dataset side, and "
            "this batch's dataset was not made through the plugin's hook. Train with lerobot-train, or make the "
            "dataset with lerobot.datasets.make_dataset after `import lerobot_policy_temporalflow`, or join the "
            "labels to a dataset built by hand with lerobot_temporalflow.data.join_training_labels(dataset, "
            "policy.config); label the dataset first (lerobot-temporalflow-label), or train without flow "
            "(--policy.flow_loss_weight=0)."
        )

    def flow_target(self, batch, rho: int, history: History) -> tuple[Tensor, Tensor]:
        """What L_flow^rho scores the decoded flow against (eq. temploss): the batch's label (B, 256, 2) and mask
        (B, 256) for interval rho, on the history's device; a padded source frame (history.is_pad) masks
        everything. ``losses`` reads it; so do the diagnostics, with the History that ``losses`` returns."""
        self._check_flow_labels(batch, (rho,))
        target, mask = batch[flow_key(rho)], batch[flow_mask_key(rho)]
        device = history.features.device
        target = target.to(device, torch.float32).reshape(-1, FLOW_GRID * FLOW_GRID, 2)  # (B,16,16,2)->(B,256,2)
        mask = mask.to(device, torch.float32).reshape(-1, FLOW_GRID * FLOW_GRID)  # (B,16,16)->(B,256)
        slot = self.model.temporal.frames[rho].slot  # History is in prefix order
        return target, mask * (~history.is_pad[:, slot])[:, None].float()

    # Introspection -------------------------------------------------------------------------------------------
    @torch.no_grad()
    def attention_layout(self, batch: dict[str, Tensor]) -> tuple[list[str], Tensor]:
        """(group name of every prefix+suffix position, (B, T, T) bool may-attend matrix) that forward uses."""
        inputs = self.model_inputs(batch)
        if self.config.uses_history and inputs.history is None:
            # A single-frame (inference) batch: the layout depends on token counts and padding only, so stand-in
            # features suffice. Reading the cache here would advance its replan schedule and evict entries.
            image, tokens = inputs.images[0], inputs.tokens
            n_patch = self.model._num_image_tokens(image)
            width = self.model.paligemma_with_expert.paligemma.config.text_config.hidden_size
            n_hist = len(self.config.history_frame_offsets)
            inputs = replace(inputs, history=History(
                image.new_zeros(tokens.shape[0], n_hist, n_patch, width),
                torch.zeros(tokens.shape[0], n_hist, dtype=torch.bool, device=tokens.device)))
        _, prefix_pad, prefix_groups = self.model.embed_temporal_prefix(inputs)
        groups, _, allowed = self.model.sequence_layout(prefix_pad, prefix_groups, self.config.chunk_size)
        return self.model.sequence.names(groups), allowed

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
                # async: the worker also runs each needed frame's VLM pass in its role (temporal_model.HistoryKV)
                prepare=self.model.prepare_history_frame,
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

    def _history_from_cache(self) -> tuple[History | None, list[HistoryKV] | None]:
        """The replan's history: background-pass K/V when every frame is valid (async), else features."""
        replan = self.history_cache.history_at_replan()
        if replan.prepared is not None:
            return None, replan.prepared
        return History(replan.features, replan.is_pad), None

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], *, noise: Tensor | None = None) -> Tensor:
        """Every control step: the frame enters the history cache; a replan happens when the queue is empty."""
        assert not self._rtc_enabled(), "RTC is not supported for select_action, use it with predict_action_chunk"
        self.eval()
        if self.config.uses_memory:  # every tick enters pi05's MEM queue, as PI05Policy.select_action
            batch = self._stack_inference_memory(batch)
        self._observe(batch)
        if len(self._action_queue) == 0:
            actions = self._predict_chunk(batch, noise=noise)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))  # (B, n, A) -> (n, B, A)
        return self._action_queue.popleft()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], *, noise: Tensor | None = None, **kwargs) -> Tensor:
        """A chunk (B, chunk_size, action dim) for this observation, callable any number of times, with
        PI05Policy.predict_action_chunk's signature (noise (B, chunk_size, max_action_dim): the denoising start;
        None: ``inference_noise_seed``'s, else fresh). A batch that brings its own history (a time axis on the
        history camera, or a remote request's history features) leaves the cache alone; a single frame is recorded
        in the history cache first, as one control tick."""
        self.eval()
        if self.history_camera is not None:  # the edge where remote requests arrive (lerobot-policy-server)
            batch = as_time_axis(batch, self.history_camera, self.config.history_frame_offsets)
        if self.config.uses_memory:
            if not self._brings_memory(batch):  # as PI05Policy.predict_action_chunk: one tick into the MEM queue
                batch = self._stack_inference_memory(batch)
        elif not self._batch_brings_history(batch):
            self._observe(batch)
        return self._predict_chunk(batch, noise=noise, **kwargs)

    def _predict_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """The chunk of a batch already at the model's edge (select_action and predict_action_chunk have recorded
        the tick): a single frame's history is read from the cache, which counts as the replan."""
        inputs = self.model_inputs(batch)
        history_kv = None
        if self.config.uses_history and inputs.history is None:
            history, history_kv = self._history_from_cache()
            inputs = replace(inputs, history=history)
        if noise is None:
            noise = self._observation_seeded_noise(inputs.images[0])
        actions = self.model.sample_actions(inputs, noise=noise, history_kv=history_kv, **kwargs)
        actions = actions[:, :, : self.config.output_features[ACTION].shape[0]]
        if not torch.isfinite(actions).all():
            raise FloatingPointError(
                f"temporalflow ({self.config.pretrained_path or 'in-memory policy'}) produced non-finite actions: "
                "refusing to send them to the robot. Check the checkpoint's weights and the observation's values."
            )
        return actions

    def _observation_seeded_noise(self, image: Tensor) -> Tensor | None:
        """With ``inference_noise_seed`` set, each row's initial noise is a function of the seed and of that row's
        first camera image as the model sees it, so the same observation gives the same chunk in any process
        (local rollout, a policy server, a replay). None: pi05's fresh noise."""
        seed = self.config.inference_noise_seed
        if seed is None:
            return None
        rows = []
        for frame in image.detach().to("cpu", torch.float32):  # (B, C, H, W) -> B x (C, H, W)
            digest = zlib.crc32(frame.contiguous().numpy().tobytes())
            generator = torch.Generator().manual_seed((int(seed) << 32) ^ digest)
            rows.append(torch.randn(self.config.chunk_size, self.config.max_action_dim, generator=generator))
        return torch.stack(rows).to(image.device)

    # LeRobot 0.7 chunk-serving contract ------------------------------------------------------------------------
    def chunk_inference_spec(self) -> ChunkPolicySpec:
        """pi05's contract without history; with history, the observation a chunk runner hands over must carry
        the history camera's past frames (inference/history_wire.py), which ``validate_chunk_input_features``
        checks: then the current observation suffices, and the chunk depends on nothing kept between calls."""
        if not self.config.uses_history:
            return super().chunk_inference_spec()
        return ChunkPolicySpec(
            prediction_steps=self.config.chunk_size,
            execution_steps=self.config.n_action_steps,
            modes=(ExecutionMode.CHUNK,),  # no RTC with history: see supports_rtc
        )

    def validate_chunk_input_features(self, features) -> None:
        if not self.config.uses_history:
            return super().validate_chunk_input_features(features)
        cam = self.history_camera
        wire = history_feature_names(cam, self.config.history_frame_offsets)
        supplied = {feature.name: feature for feature in features}
        missing = [name for name in wire if name not in supplied]
        if missing:
            raise ValueError(
                f"temporalflow (history_mode={self.config.history_mode!r}) reads {cam} at t-"
                f"{' and t-'.join(map(str, self.config.history_frame_offsets))}, but the served features lack "
                f"{missing}: a chunk runner that sees one observation per chunk would silently drop the history. "
                "Serve with `lerobot-temporalflow-serve` (it declares them) and roll out with "
                "`lerobot-rollout --inference.type=temporalflow_remote` (it sends them), or roll out locally with "
                "`--inference.type=sync`."
            )
        camera = supplied.get(cam)
        for name in wire[:-1]:
            if camera is not None and (supplied[name].kind, supplied[name].shape, supplied[name].dtype) != (
                    camera.kind, camera.shape, camera.dtype):
                raise ValueError(f"history feature {name}: {supplied[name]} differs from its camera {camera}")
        pad = supplied[wire[-1]]
        if (pad.kind, pad.shape, pad.dtype) != ("tensor", (len(wire) - 1,), "bool"):
            raise ValueError(f"history feature {pad.name}: expected a ({len(wire) - 1},) bool tensor, got {pad}")
        super().validate_chunk_input_features([f for f in features if f.name not in wire])

