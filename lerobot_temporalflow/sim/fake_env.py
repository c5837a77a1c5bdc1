"""A fast toy gymnasium env for CI: ``lerobot-eval --env.type=temporalflow_toy`` drives the policy exactly as on
LIBERO (vector env, preprocess_observation, select_action every step) in milliseconds per step.

The scene matches tests/policy/tiny.make_dataset: a head camera (60x80) with a square moving left to right (so
history matters), a 32x32 wrist camera, a 6-D state and 6-D action. The episode succeeds when the mean action is
positive; it exists to exercise the plumbing, not to be solved.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from lerobot.envs.configs import EnvConfig

from lerobot_temporalflow.sim.env_config import SimEnvConfig, register_gym_env

GYM_ID = "temporalflow/Toy-v0"
HEAD_HW, WRIST_HW, DIM = (60, 80), (32, 32), 6
TASK = "push the square"


class ToyEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, episode_length: int = 40, render_mode: str = "rgb_array"):
        self.episode_length = episode_length
        self.render_mode = render_mode
        self.task = self.task_description = TASK
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict(
                    {
                        "head": gym.spaces.Box(0, 255, (*HEAD_HW, 3), np.uint8),
                        "wrist": gym.spaces.Box(0, 255, (*WRIST_HW, 3), np.uint8),
                    }
                ),
                "agent_pos": gym.spaces.Box(-10, 10, (DIM,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-10, 10, (DIM,), np.float32)
        self._t, self._state, self._rng = 0, np.zeros(DIM, np.float32), np.random.default_rng(0)

    def _head(self) -> np.ndarray:
        h, w = HEAD_HW
        img = np.zeros((h, w, 3), np.uint8)
        x = int((self._t / self.episode_length) * (w - 10))
        img[h // 3 : h // 3 + 10, x : x + 10] = 255
        return img

    def _obs(self) -> dict:
        wrist = self._rng.integers(0, 255, (*WRIST_HW, 3), dtype=np.uint8)
        return {"pixels": {"head": self._head(), "wrist": wrist}, "agent_pos": self._state.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._rng = np.random.default_rng(seed)
        self._t, self._state = 0, np.zeros(DIM, np.float32)
        return self._obs(), {"is_success": False}

    def step(self, action):
        action = np.asarray(action, np.float32)
        self._t += 1
        self._state = (0.9 * self._state + 0.1 * action).astype(np.float32)
        success = bool(action.mean() > 0)
        return self._obs(), float(success), False, False, {"is_success": success}

    def render(self):
        return self._head()


register_gym_env(GYM_ID, ToyEnv)


@EnvConfig.register_subclass("temporalflow_toy")
@dataclass
class TemporalFlowToyEnv(SimEnvConfig):
    GYM_ID = GYM_ID
    CAMERAS = {"head": HEAD_HW, "wrist": WRIST_HW}
    STATE_DIM = ACTION_DIM = DIM

    task: str | None = "Toy-v0"
    fps: int = 10
    episode_length: int = 40

    def env_kwargs(self) -> dict:
        return {"episode_length": self.episode_length}
