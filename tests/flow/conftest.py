from pathlib import Path

import pytest
from flow_fixtures import so101_urdf, write_toy_robot

from lerobot_temporalflow.flow import RobotModel


@pytest.fixture(scope="session")
def panda() -> RobotModel:
    return RobotModel.from_robosuite("Panda", "PandaGripper")


@pytest.fixture(scope="session")
def so101() -> RobotModel:
    return RobotModel.from_urdf(so101_urdf())


@pytest.fixture
def toy_urdf(tmp_path) -> Path:
    return write_toy_robot(tmp_path)
