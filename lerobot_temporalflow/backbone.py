"""Backbone size presets: pi05's exact PaliGemma + Gemma-expert stack at full size, the same architecture smaller.

``full`` is LeRobot's own ``PI05Pytorch`` construction unchanged (pi05 checkpoints load key for key). ``small`` /
``tiny`` run the very same constructors (``PI05Pytorch.__init__`` -> ``PaliGemmaWithExpertModel.__init__``) with
smaller sizes: LeRobot reads the Gemma widths from ``get_gemma_config`` and hard-codes the So400m vision tower and
the 257k vocabulary into the HF configs it hands to ``PaliGemmaForConditionalGenerationWithPiGemma`` /
``PiGemmaForCausalLM`` (``PaliGemmaWithExpertModel.__init__``). ``sized_pi05`` substitutes exactly those three names
of ``modeling_pi05`` while a model is built (rows of lerobot_glue's table), so every attribute a LeRobot release adds to its constructors
(``precision``, ``fp32_joint_attention``, MEM's ``proprio_history_proj`` ...) is set by LeRobot's own code. This
module is the one place that touches pi05's construction internals: a port to a new LeRobot release starts here.

The joint attention layer (``compute_layer_complete``) requires equal depth / heads / head_dim in the VLM and the
expert; every preset keeps that (8 heads, as pi05).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.modeling_pi05 import GemmaConfig

from . import lerobot_glue

PI05_VOCAB_SIZE = 257152  # hard-coded in modeling_pi05.PaliGemmaWithExpertModel.__init__


@dataclass(frozen=True)
class VisionSize:
    hidden: int
    layers: int
    heads: int
    mlp: int


@dataclass(frozen=True)
class BackboneSize:
    vlm: GemmaConfig
    expert: GemmaConfig
    vision: VisionSize | None  # None: PaliGemma's default SigLIP So400m/14 (pi05)
    vocab_size: int


def backbone_size(model_size: str, paligemma_variant: str, action_expert_variant: str) -> BackboneSize:
    if model_size == "full":
        return BackboneSize(
            modeling_pi05.get_gemma_config(paligemma_variant),
            modeling_pi05.get_gemma_config(action_expert_variant),
            None,
            PI05_VOCAB_SIZE,
        )
    if model_size == "small":  # ~1/8 width of pi05, for CPU benchmarks at "a larger size"
        return BackboneSize(
            vlm=GemmaConfig(width=256, depth=4, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=32),
            expert=GemmaConfig(width=128, depth=4, mlp_dim=512, num_heads=8, num_kv_heads=1, head_dim=32),
            vision=VisionSize(hidden=192, layers=4, heads=4, mlp=768),
            vocab_size=1024,
        )
    if model_size == "tiny":  # CPU tests: small enough to build and train a step in a test's time
        return BackboneSize(
            vlm=GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
            expert=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16),
            vision=VisionSize(hidden=32, layers=1, heads=2, mlp=64),
            vocab_size=1024,
        )
    raise ValueError(f"model_size={model_size!r}: expected full, small or tiny")


@contextlib.contextmanager
def sized_pi05(model_size: str, paligemma_variant: str, action_expert_variant: str) -> Iterator[BackboneSize]:
    """Within this context ``PI05Pytorch(config)`` (or any subclass) builds the ``model_size`` backbone."""
    size = backbone_size(model_size, paligemma_variant, action_expert_variant)
    if size.vision is None:
        yield size  # full: pi05's own sizes, nothing substituted
        return
    if paligemma_variant == action_expert_variant:
        raise ValueError(
            f"paligemma_variant == action_expert_variant == {paligemma_variant!r}: a sized backbone tells the VLM "
            "and the expert apart by variant name"
        )
    by_variant = {paligemma_variant: size.vlm, action_expert_variant: size.expert}
    real_vlm, real_expert = modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma, modeling_pi05.PiGemmaForCausalLM
    real_gemma_config = modeling_pi05.get_gemma_config

    def get_gemma_config(variant: str) -> GemmaConfig:
        return by_variant[variant] if variant in by_variant else real_gemma_config(variant)

    def build_vlm(config):
        # The HF config pi05 built for PaliGemma, with our vocabulary and vision sizes (text sizes came from
        # get_gemma_config above).
        config._vocab_size = size.vocab_size  # noqa: SLF001
        config.image_token_index = size.vocab_size
        config.text_config.vocab_size = size.vocab_size
        vis = config.vision_config
        vis.patch_size = 14
        vis.hidden_size, vis.num_hidden_layers = size.vision.hidden, size.vision.layers
        vis.num_attention_heads, vis.intermediate_size = size.vision.heads, size.vision.mlp
        vis.projection_dim = size.vlm.width  # the projector maps SigLIP features to the VLM width (2048 at full)
        config.projection_dim = config.hidden_size = size.vlm.width
        return real_vlm(config=config)

    def build_expert(config):
        config.vocab_size = size.vocab_size  # the expert's embedding is dropped (embed_tokens = None) anyway
        return real_expert(config=config)

    with lerobot_glue.substituted("lerobot.policies.pi05.modeling_pi05", {
        "get_gemma_config": get_gemma_config,
        "PaliGemmaForConditionalGenerationWithPiGemma": build_vlm,
        "PiGemmaForCausalLM": build_expert,
    }):
        yield size
