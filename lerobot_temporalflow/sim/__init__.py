"""Simulator adapters: SO-101 pick-and-place (recorder, env with a visible goal) and sweep, LIBERO set-up /
calibration / scripted demos, gym-aloha, and a toy env for CI (the experiments that use them:
lerobot_temporalflow.experiments). Each simulator package is imported only when its env is built. What an env
adapter provides, and what it gets: env_config.SimEnvConfig."""
