import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import pytest

from tests.policy.tiny import make_dataset


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """2 episodes x 24 frames, a non-square head camera, a wrist camera, synthetic flow labels as features."""
    return make_dataset(tmp_path_factory.mktemp("ds") / "tiny")
