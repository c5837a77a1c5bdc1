"""make_temporalflow_pre_post_processors: pi05's pipeline (``make_pi05_pre_post_processors``) with two changes.

1. ``temporalflow_select_current_frame`` right after batching: any non-history observation that arrives with a time
   axis (LeRobot 0.6.1 gives every ``observation.*`` key the history offsets unless the plugin's dataset hook is
   active, e.g. a hand-built dataset) is reduced to its current frame, before relative actions, normalization and
   pi05's state tokenizer see it. The history camera keeps its (B, T, C, H, W) frames; with ``history_mode=mem``
   every camera keeps its MEM memory frames (pi05's ``_preprocess_images`` takes them with their ``_is_pad``).
2. The tokenizer is configurable (``config.tokenizer_name``); small/tiny presets use a built-in char tokenizer.

The standard step names (rename, device, normalizer, unnormalizer) are kept: lerobot-train/-eval override them.
"""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.utils.constants import OBS_IMAGE
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RelativeActionsProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_temporalflow import TemporalFlowConfig
from .tokenization import TemporalFlowTokenizerStep


@ProcessorStepRegistry.register(name="temporalflow_select_current_frame")
@dataclass
class SelectCurrentFrameStep(ProcessorStep):
    """Keep only the current (last) frame of every time-stacked observation except the history camera (and, with
    ``keep_images``, every camera: MEM's memory frames)."""

    history_camera: str | None = None
    keep_images: bool = False

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION) or {}
        complementary = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        stacked = [
            k for k in observation
            if k != self.history_camera and "_is_pad" not in k
            and not (self.keep_images and k.startswith(OBS_IMAGE))
            and (f"{k}_is_pad" in complementary or f"{k}_is_pad" in observation)
        ]
        if not stacked:
            return transition
        transition = transition.copy()
        observation = dict(observation)
        for key in stacked:
            value = observation[key]
            if isinstance(value, torch.Tensor) and value.dim() >= 2:
                observation[key] = value[:, -1]  # (B, T, ...) -> (B, ...)
        transition[TransitionKey.OBSERVATION] = observation
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"history_camera": self.history_camera, "keep_images": self.keep_images}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_temporalflow_pre_post_processors(
    config: TemporalFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    relative_step = RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=getattr(config, "relative_exclude_joints", []),
        action_names=getattr(config, "action_feature_names", None),
    )
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        SelectCurrentFrameStep(history_camera=config.history_camera if config.uses_history else None,
                               keep_images=config.uses_memory),
        relative_step,
        steps.normalize,  # must precede the state tokenizer, which expects state in [-1, 1] (processor_pi05.py)
        Pi05PrepareStateTokenizerProcessorStep(max_state_dim=config.max_state_dim),
        TemporalFlowTokenizerStep(
            tokenizer_name=config.tokenizer_name,
            max_length=config.tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        ),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [
        steps.unnormalize,
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative_step),
        steps.to_cpu,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
