"""lerobot-eval's policy construction checks the control rate against the rate the history was trained at.

LeRobot builds the policy for an env with ``make_policy(cfg, env_cfg=...)`` (lerobot_eval.eval_main) and never
tells the policy the env's rate. A temporalflow policy counts its history offsets in control ticks
(``TemporalFlowConfig.history_fps``), so an env stepping at another rate would read other past frames with no error.
The wrapper calls ``check_control_rate(env_cfg.fps)`` first; every other policy and call passes through untouched.
Before that, the config's history_fps must be the one saved in the checkpoint's config.json: a
``--policy.history_fps`` override at eval would make the rate check pass at any rate without changing what the
offsets were trained on (``check_history_fps_is_the_checkpoints``).
Installed once, when the plugin is imported (``plugin.register``), on ``lerobot.policies.factory``, the
``lerobot.policies`` re-export and an already imported ``lerobot.scripts.lerobot_eval`` (its ``from ... import``
bound the name before plugins load): lerobot_glue's table.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path


def saved_config(pretrained_path, revision=None) -> tuple[dict, str]:
    """(config.json of a checkpoint as saved, where it was read): a local folder or a hub id (the hub's cached file)."""
    local = Path(pretrained_path) / "config.json"
    if local.is_file():
        return json.loads(local.read_text()), str(local)
    from huggingface_hub import hf_hub_download

    path = hf_hub_download(str(pretrained_path), "config.json", revision=revision)
    return json.loads(Path(path).read_text()), f"{pretrained_path}/config.json"


def install() -> None:
    from . import lerobot_glue

    lerobot_glue.substitute("lerobot.policies.factory", "make_policy", _rate_checked)


def _rate_checked(original):
    @functools.wraps(original)
    def make_policy(cfg, *args, **kwargs):
        from .configuration_temporalflow import TemporalFlowConfig

        env_cfg = kwargs.get("env_cfg")
        if isinstance(cfg, TemporalFlowConfig) and env_cfg is not None and getattr(env_cfg, "fps", None):
            if cfg.pretrained_path is not None:
                saved, source = saved_config(cfg.pretrained_path, getattr(cfg, "pretrained_revision", None))
                cfg.check_history_fps_is_the_checkpoints(saved.get("history_fps"), source)
            cfg.check_control_rate(env_cfg.fps, f"--env.type={env_cfg.type} (env fps)")
        return original(cfg, *args, **kwargs)

    return make_policy
