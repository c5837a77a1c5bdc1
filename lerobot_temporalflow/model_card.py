"""The hub model card of a temporalflow checkpoint says what LeRobot's generic card cannot.

LeRobot renders every policy's card from one template (``lerobot.common.train_utils.generate_model_card``), whose
description of an unknown policy type is one generic line. A temporalflow checkpoint cannot be loaded without this
plugin, and what it was trained on changes how it may be deployed, so the card gains a section with: the method and
paper, the install line, the history camera, offsets and the control rate they count ticks at, and whether the
queries were trained with flow labels (lambda). Installed once by ``plugin.register`` on ``train_utils`` (its
``_push_bundle`` looks the function up there at call time); other policy types get LeRobot's card unchanged.
"""

from __future__ import annotations

import functools
from importlib import metadata

DISTRIBUTION = "lerobot_policy_temporalflow"
PAPER = "TemporalFlow-VLA: Learning Physically Grounded Execution History for Long-Horizon Robot Manipulation"


def repository_url() -> str | None:
    """The installed distribution's `Repository` Project-URL (pyproject's [project.urls]), or None where the installed
    metadata has none (an install made before the table existed, or no install at all)."""
    try:
        urls = metadata.metadata(DISTRIBUTION).get_all("Project-URL") or []
    except metadata.PackageNotFoundError:
        return None
    for entry in urls:  # core metadata writes each as "label, url"
        label, _, url = entry.partition(",")
        if label.strip().lower() == "repository" and url.strip():
            return url.strip()
    return None


def install_line(version: str) -> str:
    """The card's pip line: the release, and the repository where the metadata names one."""
    line = f"pip install {DISTRIBUTION}=={version}"
    url = repository_url()
    return f"{line}   # or from its repository: pip install git+{url}" if url else line


def card_section(cfg) -> str:
    """Markdown for a TemporalFlowConfig: method, install, history, flow supervision."""
    try:
        version = metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        version = "unknown"
    lines = [
        "## TemporalFlow-VLA",
        "",
        f"A TemporalFlow-VLA policy (paper: *{PAPER}*): pi0.5 with a temporal pathway, trained with the LeRobot "
        f"plugin `{DISTRIBUTION}` {version}. Loading it needs that plugin installed next to LeRobot:",
        "",
        "```bash",
        install_line(version),
        "```",
        "",
        f"- history mode: `{cfg.history_mode}`, backbone size `{cfg.model_size}`",
    ]
    if cfg.uses_history:
        lines += [
            f"- history camera: `{cfg.history_camera}` at offsets "
            f"{', '.join(f't-{o}' for o in cfg.history_frame_offsets)} (frames)",
            f"- control rate the offsets count ticks at: {cfg.history_fps if cfg.history_fps else 'not recorded'} Hz"
            " (`history_fps`; lerobot-eval and the policy server refuse another rate)",
        ]
    elif cfg.uses_memory:
        lines.append(f"- pi0.5 MEM visual memory: {cfg.memory_frames} frames, stride {cfg.memory_stride}, at "
                     f"{cfg.history_fps if cfg.history_fps else 'an unrecorded'} Hz")
    if cfg.query_offsets:
        trained = (f"yes: robot-surface flow labels for rho = {', '.join(map(str, cfg.query_offsets))}, "
                   f"lambda = {cfg.flow_loss_weight:g}" if cfg.trains_flow else
                   "no (lambda = 0, the '2Q w/o flow' ablation): the flow decoders are untrained")
        lines.append(f"- queries trained with flow labels: {trained}")
    lines.append(f"- prompt budget: {cfg.tokenizer_max_length} tokens ({cfg.tokenizer_name})")
    return "\n".join(lines) + "\n"


def install() -> None:
    from . import lerobot_glue

    lerobot_glue.substitute("lerobot.common.train_utils", "generate_model_card", _with_temporalflow_section)


def _with_temporalflow_section(original):
    @functools.wraps(original)
    def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
        from .configuration_temporalflow import TemporalFlowConfig

        card = original(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        if isinstance(model_cfg, TemporalFlowConfig):
            head, sep, rest = card.text.partition("\n## ")  # after LeRobot's title and description
            card.text = f"{head.rstrip()}\n\n{card_section(model_cfg)}\n{sep.lstrip()}{rest}"
        return card

    return generate_model_card
