"""The shipped training recipes parse as LeRobot TrainPipelineConfigs with the paper's numbers."""

from pathlib import Path

import draccus
import pytest
from lerobot.configs.train import TrainPipelineConfig

import lerobot_temporalflow  # noqa: F401  registers the policy type

RECIPES = Path(__file__).resolve().parents[2] / "configs" / "train"


@pytest.mark.parametrize("name, steps", [("libero.yaml", 30_000), ("robotwin.yaml", 60_000)])
def test_paper_recipe_parses(name, steps):
    cfg = draccus.parse(TrainPipelineConfig, config_path=str(RECIPES / name), args=[])
    assert type(cfg.policy).__name__ == "TemporalFlowConfig"
    assert cfg.steps == steps and cfg.batch_size == 32
    assert cfg.policy.flow_loss_weight == 1.0 and cfg.policy.history_offsets == (15, 8)
    assert cfg.policy.init_from_pi05 == "lerobot/pi05_base" and cfg.policy.pretrained_path is None
    assert cfg.policy.n_action_steps == 16 and not cfg.dataset.image_transforms.enable
