"""`--env.*` flags parsed as lerobot-eval parses them: draccus on a dataclass whose one field is the `env` of
lerobot-eval's EvalPipelineConfig, so a test sees the env config (or the error) a user's command line gives."""

from dataclasses import dataclass

import draccus
from lerobot.envs.configs import EnvConfig


@dataclass
class EvalEnvArgs:  # the `env` field of lerobot-eval's EvalPipelineConfig
    env: EnvConfig


def parse_env_flags(args: list[str]) -> EnvConfig:
    """The EnvConfig of ``args`` (``--env.type=...`` and its fields); draccus's error, wrapping the config's own
    (``__cause__``), where they are refused."""
    return draccus.parse(config_class=EvalEnvArgs, args=args).env
