"""The simulator adapter shape (sim/env_config.py): every env type the plugin registers is a SimEnvConfig, a new adapter
that states the contract gets LeRobot's env plumbing from the base (make_env, the policy features), one that misses a
piece fails with one error naming it; and the MuJoCo camera readout the adapters' embodiment files come from."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_temporalflow.sim.env_config import SimEnvConfig, register_gym_env

TEST_GYM_ID = "temporalflow/TestAdapter-v0"
TEST_ENV_TYPE = "temporalflow_test_adapter"


class _DotEnv(gym.Env):
    """The smallest env of the adapter shape: one camera of a requested size, a 2-D state and action."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, size: int = 8, render_mode: str = "rgb_array"):
        self.size, self.render_mode = size, render_mode
        self.task = self.task_description = "watch the dot"
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({"cam": gym.spaces.Box(0, 255, (size, size, 3), np.uint8)}),
            "agent_pos": gym.spaces.Box(-1, 1, (2,), np.float32),
        })
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        return {"pixels": {"cam": np.zeros((self.size, self.size, 3), np.uint8)}, "agent_pos": np.zeros(2, np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {"is_success": False}

    def step(self, action):
        return self._obs(), 0.0, False, False, {"is_success": False}

    def render(self):
        return self._obs()["pixels"]["cam"]


register_gym_env(TEST_GYM_ID, _DotEnv)


@dataclass
class DotEnvConfig(SimEnvConfig):
    GYM_ID = TEST_GYM_ID
    CAMERAS = {"cam": (8, 8)}
    STATE_DIM = ACTION_DIM = 2

    task: str | None = "TestAdapter-v0"
    fps: int = 5
    episode_length: int = 3
    size: int = 8

    def validate(self) -> None:
        if self.size <= 0:
            raise ValueError(f"size must be positive, got {self.size}")

    def camera_shapes(self):
        return {"cam": (self.size, self.size)}

    def env_kwargs(self):
        return {"size": self.size}


if TEST_ENV_TYPE not in EnvConfig.get_known_choices():
    EnvConfig.register_subclass(TEST_ENV_TYPE)(DotEnvConfig)


def _plugin_env_types() -> dict[str, type]:
    import lerobot_temporalflow

    lerobot_temporalflow.register()
    return {name: cls for name, cls in EnvConfig.get_known_choices().items()
            if cls.__module__.startswith("lerobot_temporalflow.")}


def test_every_env_type_the_plugin_registers_is_a_complete_sim_env_config():
    types = _plugin_env_types()
    assert {"temporalflow_toy", "so101_pickplace", "so101_sweep"} <= set(types)
    for name, cls in types.items():
        assert issubclass(cls, SimEnvConfig), name
        cfg = cls()  # the contract is checked here
        assert cfg.type == name and cfg.gym_id in gym.registry and cfg.package_name == cls.__module__
        assert cfg.gym_kwargs["max_episode_steps"] == cfg.episode_length
        cameras = list(cfg.camera_shapes())  # the default options' cameras, a subset of CAMERAS
        assert cameras and set(cameras) <= set(cls.CAMERAS), name
        assert list(cfg.features) == ["action", "agent_pos", *(f"pixels/{c}" for c in cameras)]
        assert cfg.features_map == {"action": "action", "agent_pos": "observation.state",
                                    **{f"pixels/{c}": f"observation.images.{c}" for c in cameras}}


def test_a_new_adapter_gets_lerobots_env_plumbing_from_the_base():
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import env_to_policy_features

    cfg = DotEnvConfig(size=6)
    assert cfg.gym_kwargs == {"size": 6, "max_episode_steps": 3}
    assert cfg.features["pixels/cam"] == PolicyFeature(type=FeatureType.VISUAL, shape=(6, 6, 3))
    assert env_to_policy_features(cfg) == {
        "action": PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
        "observation.images.cam": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 6, 6)),
    }
    envs = make_env(cfg, n_envs=1)
    try:
        (vec,) = (env for tasks in envs.values() for env in tasks.values())
        obs, _ = vec.reset(seed=0)  # LeRobot's vector env names the observation as the policy features do
        assert {k: v.shape for k, v in obs.items()} == {"observation.images.cam": (1, 6, 6, 3),
                                                        "observation.state": (1, 2)}
        truncated = [vec.step(np.zeros((1, 2), np.float32))[3][0] for _ in range(3)]
        assert truncated == [False, False, True]  # episode_length reached gym as max_episode_steps
    finally:
        for tasks in envs.values():
            for env in tasks.values():
                env.close()
    with pytest.raises(ValueError, match="size must be positive, got 0"):
        DotEnvConfig(size=0)


def test_an_adapter_that_misses_part_of_the_contract_fails_with_one_error_naming_each_piece():
    @dataclass
    class Incomplete(SimEnvConfig):
        CAMERAS = {"cam": (8, 8)}
        STATE_DIM = 2
        task: str | None = "Nothing-v0"

    with pytest.raises(TypeError, match=r"^Incomplete is not a complete SimEnvConfig adapter: it lacks class attribute "
                                        r"GYM_ID; class attribute ACTION_DIM; a default of its own for `fps`; a default"
                                        r" of its own for `episode_length` \(see lerobot_temporalflow.sim.env_config"):
        Incomplete()

    @dataclass
    class Unregistered(DotEnvConfig):
        GYM_ID = "temporalflow/NeverRegistered-v0"

    with pytest.raises(TypeError, match=r"lacks the gymnasium registration of 'temporalflow/NeverRegistered-v0' "
                                        r"\(register_gym_env in "):
        Unregistered()

    @dataclass
    class UnknownCamera(DotEnvConfig):
        def camera_shapes(self):
            return {"other": (4, 4)}

    with pytest.raises(TypeError, match=r"camera_shapes\(\) names \['other'\], which CAMERAS does not"):
        UnknownCamera()


def test_an_adapter_checks_its_options_in_validate_not_post_init():
    with pytest.raises(TypeError, match="SimEnvConfig owns __post_init__"):
        @dataclass
        class OwnPostInit(DotEnvConfig):
            def __post_init__(self):
                pass


def test_the_so101_pair_shares_the_front_camera_options():
    from lerobot_temporalflow.sim.so101_env import SO101FrontCameraEnvConfig, SO101PickPlaceEnv
    from lerobot_temporalflow.sim.so101_sweep import SO101SweepEnvConfig

    for cls in (SO101PickPlaceEnv, SO101SweepEnvConfig):
        assert issubclass(cls, SO101FrontCameraEnvConfig)
        cfg = cls(observation_height=96, observation_width=64)
        assert cfg.features["pixels/front"].shape == (96, 64, 3)
        assert {k: cfg.gym_kwargs[k] for k in ("observation_height", "observation_width")} == {
            "observation_height": 96, "observation_width": 64}
        with pytest.raises(ValueError, match=r"^observation_height/width must be positive, got 0x64$"):
            cls(observation_height=0, observation_width=64)
    with pytest.raises(TypeError, match="not a complete SimEnvConfig adapter"):
        SO101FrontCameraEnvConfig()  # the shared options, not an env type


# ------------------------------------------------------------------------------------- MuJoCo camera -> OpenCV
CAMERA_MJCF = """
<mujoco>
  <worldbody>
    <camera name="down" pos="0 0 1" fovy="60"/>
    <body name="base" pos="0.1 0 0"><geom type="sphere" size="0.01"/></body>
  </worldbody>
</mujoco>
"""


def test_mujoco_camera_calibration_projects_like_the_pinhole_it_describes():
    mujoco = pytest.importorskip("mujoco")
    from lerobot_temporalflow.flow.camera import fovy_intrinsics, mujoco_camera_calibration

    m = mujoco.MjModel.from_xml_string(CAMERA_MJCF)
    world = mujoco_camera_calibration(m, "down", 80, 60)
    based = mujoco_camera_calibration(m, "down", 80, 60, base_body="base")
    np.testing.assert_array_equal(world["K"], fovy_intrinsics(60.0, 80, 60))
    assert (world["fovy_deg"], world["width"], world["height"]) == (60.0, 80, 60)
    # the camera at z = 1 looks down MuJoCo's -z with +y up: OpenCV's x = world x, y = -world y, depth 1
    x = world["T_cam_from_base"] @ [0.1, 0.2, 0.0, 1.0]
    np.testing.assert_allclose(x, [0.1, -0.2, 1.0, 1.0], atol=1e-12)
    # in the base body's frame (origin at world x = 0.1) the base origin is the same world point
    np.testing.assert_allclose(based["T_cam_from_base"] @ [0, 0, 0, 1.0], [0.1, 0.0, 1.0, 1.0], atol=1e-12)
    with pytest.raises(ValueError, match="model has no camera 'front'"):
        mujoco_camera_calibration(m, "front", 80, 60)
    with pytest.raises(ValueError, match="model has no body 'arm'"):
        mujoco_camera_calibration(m, "down", 80, 60, base_body="arm")
