"""The LIBERO recipe counts history at the frames' real rate: LeRobot's LIBERO datasets declare 10 fps but hold one
frame per 20 Hz control step (configs/train/libero.yaml says how that was found), the rate --env.type=libero steps
at. With the card's 10 fps the checkpoint's t-15 would mean 1.5 s and lerobot-eval on LIBERO would refuse it."""

from pathlib import Path

import draccus
from lerobot.configs.train import TrainPipelineConfig
from lerobot.envs.configs import LiberoEnvConfig

import lerobot_policy_temporalflow  # noqa: F401  registers the policy type

RECIPE = Path(__file__).resolve().parents[2] / "configs" / "train" / "libero.yaml"


def test_libero_recipe_history_fps_is_the_env_rate_not_the_card():
    cfg = draccus.parse(TrainPipelineConfig, config_path=str(RECIPE), args=[])
    assert cfg.policy.history_fps == LiberoEnvConfig().fps == 20
    cfg.policy.record_dataset_fps(10, "HuggingFaceVLA/libero")  # what training reads from the card: kept at 20
    assert cfg.policy.history_fps == 20
    cfg.policy.check_control_rate(LiberoEnvConfig().fps, "lerobot-eval --env.type=libero")  # accepted
