"""The shipped training recipes parse as LeRobot TrainPipelineConfigs with the paper's numbers."""

from pathlib import Path

import draccus
import pytest
from lerobot.configs.train import TrainPipelineConfig

import lerobot_policy_temporalflow  # noqa: F401  registers the policy type

RECIPES = Path(__file__).resolve().parents[2] / "configs" / "train"


@pytest.mark.parametrize("name, steps", [("libero.yaml", 30_000), ("robotwin.yaml", 60_000)])
def test_paper_recipe_parses(name, steps):
    cfg = draccus.parse(TrainPipelineConfig, config_path=str(RECIPES / name), args=[])
    assert type(cfg.policy).__name__ == "TemporalFlowConfig"
    assert cfg.steps == steps and cfg.batch_size == 32
    assert cfg.policy.flow_loss_weight == 1.0 and cfg.policy.history_offsets == (15, 8)
    assert cfg.policy.init_from_pi05 == "lerobot/pi05_base" and cfg.policy.pretrained_path is None
    assert cfg.policy.n_action_steps == 16 and not cfg.dataset.image_transforms.enable


def test_libero_recipe_names_lerobots_dataset_and_the_labelling_command_that_fits_it():
    """The comment's command labels the recipe's own dataset with a file whose camera is the recipe's history camera
    (that file labelling LeRobot's LIBERO layout, suites mixed, is tests/data/test_scenes.py)."""
    import re

    from lerobot_temporalflow.data.scenes import SceneSet, load_embodiment

    text = (RECIPES / "libero.yaml").read_text()
    cfg = draccus.parse(TrainPipelineConfig, config_path=str(RECIPES / "libero.yaml"), args=[])
    assert cfg.dataset.repo_id == "HuggingFaceVLA/libero"  # what LeRobot's docs fine-tune pi0.5 on
    (repo, emb_file), = re.findall(r"^#\s+lerobot-temporalflow-label (\S+) (\S+)$", text, re.M)
    assert repo == cfg.dataset.repo_id
    emb = load_embodiment(RECIPES.parents[1] / emb_file)
    assert isinstance(emb, SceneSet) and emb.pose is not None  # scene per episode, joints from the eef pose
    assert emb.camera_key == cfg.policy.history_camera == "observation.images.image"
