"""Backbone size presets: pi05's exact PaliGemma + Gemma-expert stack at full size, the same architecture smaller.

``full`` builds LeRobot's own ``PaliGemmaWithExpertModel`` unchanged (so pi05 checkpoints load key for key and the
parameter count is pi05's). ``small``/``tiny`` build the same classes (PaliGemma with SigLIP, PiGemma expert with
AdaRMS) from smaller HF configs; LeRobot hard-codes the So400m vision tower and the 257k vocabulary inside
``PaliGemmaWithExpertModel.__init__`` (modeling_pi05.py:198-236), so that constructor is mirrored here with the
sizes exposed. The joint attention layer (``compute_layer_complete``) requires 8 heads and equal depth / heads /
head_dim in the VLM and the expert; every preset keeps that.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.policies.pi05.modeling_pi05 import GemmaConfig, PaliGemmaWithExpertModel, get_gemma_config
from lerobot.policies.pi_gemma import PaliGemmaForConditionalGenerationWithPiGemma, PiGemmaForCausalLM
from transformers.models.auto import CONFIG_MAPPING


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
        return BackboneSize(get_gemma_config(paligemma_variant), get_gemma_config(action_expert_variant), None, 257152)
    if model_size == "small":  # ~1/8 width of pi05, for CPU benchmarks at "a larger size"
        return BackboneSize(
            vlm=GemmaConfig(width=256, depth=4, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=32),
            expert=GemmaConfig(width=128, depth=4, mlp_dim=512, num_heads=8, num_kv_heads=1, head_dim=32),
            vision=VisionSize(hidden=192, layers=4, heads=4, mlp=768),
            vocab_size=1024,
        )
    if model_size == "tiny":  # CPU tests: builds in ~1 s, forward+backward at batch 2 in well under 2 s
        return BackboneSize(
            vlm=GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
            expert=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16),
            vision=VisionSize(hidden=32, layers=1, heads=2, mlp=64),
            vocab_size=1024,
        )
    raise ValueError(f"model_size={model_size!r}: expected full, small or tiny")


def build_paligemma_with_expert(config) -> PaliGemmaWithExpertModel:
    """The VLM + action expert for a TemporalFlowConfig (or any PI05Config with a `model_size`)."""
    size = backbone_size(config.model_size, config.paligemma_variant, config.action_expert_variant)
    kwargs = dict(
        use_adarms=[False, True],  # as PI05Pytorch.__init__ (modeling_pi05.py:418)
        precision=config.dtype,
        image_size=config.image_resolution[0],
        freeze_vision_encoder=config.freeze_vision_encoder,
        train_expert_only=config.train_expert_only,
    )
    if size.vision is None:
        return PaliGemmaWithExpertModel(size.vlm, size.expert, **kwargs)
    return _sized_paligemma_with_expert(size, **kwargs)


def _sized_paligemma_with_expert(
    size: BackboneSize, use_adarms, precision, image_size, freeze_vision_encoder, train_expert_only
) -> PaliGemmaWithExpertModel:
    # Mirrors PaliGemmaWithExpertModel.__init__ (modeling_pi05.py:186-240) with vocabulary and vision sizes exposed.
    model = PaliGemmaWithExpertModel.__new__(PaliGemmaWithExpertModel)
    super(PaliGemmaWithExpertModel, model).__init__()
    model.freeze_vision_encoder = freeze_vision_encoder
    model.train_expert_only = train_expert_only

    vlm, expert, vision = size.vlm, size.expert, size.vision
    vlm_hf = CONFIG_MAPPING["paligemma"]()
    vlm_hf._vocab_size = size.vocab_size  # noqa: SLF001
    vlm_hf.image_token_index = size.vocab_size
    text = vlm_hf.text_config
    text.hidden_size, text.intermediate_size = vlm.width, vlm.mlp_dim
    text.num_attention_heads, text.head_dim = vlm.num_heads, vlm.head_dim
    text.num_hidden_layers, text.num_key_value_heads = vlm.depth, vlm.num_kv_heads
    text.hidden_activation, text.dtype, text.vocab_size = "gelu_pytorch_tanh", "float32", size.vocab_size
    text.use_adarms = use_adarms[0]
    text.adarms_cond_dim = vlm.width if use_adarms[0] else None
    vis = vlm_hf.vision_config
    vis.image_size, vis.patch_size = image_size, 14
    vis.hidden_size, vis.num_hidden_layers = vision.hidden, vision.layers
    vis.num_attention_heads, vis.intermediate_size = vision.heads, vision.mlp
    vis.projection_dim = vlm.width  # the projector maps SigLIP features to the VLM width (2048 at full size)
    vis.projector_hidden_act, vis.dtype = "gelu_fast", "float32"
    vlm_hf.projection_dim = vlm.width
    vlm_hf.hidden_size = vlm.width

    expert_hf = CONFIG_MAPPING["gemma"](
        head_dim=expert.head_dim,
        hidden_size=expert.width,
        intermediate_size=expert.mlp_dim,
        num_attention_heads=expert.num_heads,
        num_hidden_layers=expert.depth,
        num_key_value_heads=expert.num_kv_heads,
        vocab_size=size.vocab_size,
        hidden_activation="gelu_pytorch_tanh",
        dtype="float32",
        use_adarms=use_adarms[1],
        adarms_cond_dim=expert.width if use_adarms[1] else None,
    )
    model.paligemma = PaliGemmaForConditionalGenerationWithPiGemma(config=vlm_hf)
    model.gemma_expert = PiGemmaForCausalLM(config=expert_hf)
    model.gemma_expert.model.embed_tokens = None
    model.to_bfloat16_for_selected_params(precision)
    model._set_requires_grad()  # noqa: SLF001
    return model
