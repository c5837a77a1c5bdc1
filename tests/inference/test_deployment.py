"""The deployment paths: lerobot-eval with the cache on, and RTC refusing a history policy."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_lerobot_eval_completes_with_the_async_cache(tiny_checkpoint, tmp_path):
    """The real console script, the plugin discovered with no flag (lerobot_policy_temporalflow distribution)."""
    exe = Path(sys.executable).parent / "lerobot-eval"
    out = tmp_path / "eval"
    cmd = [str(exe), f"--policy.path={tiny_checkpoint}", "--env.type=temporalflow_toy", "--env.episode_length=40",
           "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=false", "--policy.device=cpu",
           "--policy.history_cache=async", f"--output_dir={out}"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2, overall
    # The cache logs the episode's first replan with unpadded history: step 16 reads frames 1 and 8, both encoded
    # and run through the VLM in their roles by the worker while the first chunk executed.
    log = proc.stderr + proc.stdout
    assert "history cache (async): first replan with full history at step 16 reads steps [1, 8] (2/2 prepared " \
        "(VLM K/V) by the worker)" in log, log[-3000:]


@pytest.mark.slow
def test_lerobot_eval_refuses_another_control_rate_and_history_fps_overrides(tiny_checkpoint, tiny_dataset, tmp_path):
    """History offsets count control ticks: a policy trained on the 10 fps dataset evaluated at 20 Hz would read
    t-15 0.75 s back instead of 1.5 s. The checkpoint records the rate; a dataset whose frames are ticks of another
    rate than its fps metadata trains with --policy.history_fps, and then that rate passes."""
    from tests.policy.tiny import make_policy_and_processors

    assert json.loads((tiny_checkpoint / "config.json").read_text())["history_fps"] == 10.0
    exe = Path(sys.executable).parent / "lerobot-eval"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}

    def evaluate(ckpt, name):
        cmd = [str(exe), f"--policy.path={ckpt}", "--env.type=temporalflow_toy", "--env.fps=20",
               "--env.episode_length=4", "--eval.n_episodes=1", "--eval.batch_size=1", "--eval.use_async_envs=false",
               "--policy.device=cpu", f"--output_dir={tmp_path / name}"]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)

    refused = evaluate(tiny_checkpoint, "refused")
    out = refused.stdout + refused.stderr
    assert refused.returncode != 0
    assert ("--env.type=temporalflow_toy (env fps) runs at 20 Hz but this policy's history was trained at 10 Hz"
            in out), out[-3000:]
    assert not (tmp_path / "refused" / "eval_info.json").exists()

    policy, pre, post = make_policy_and_processors(tiny_dataset.meta, history_fps=20)  # make_policy(ds_meta), as train
    assert policy.config.history_fps == 20
    ckpt = tmp_path / "override" / "pretrained_model"
    policy.save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)
    policy.close()
    passed = evaluate(ckpt, "passed")
    assert passed.returncode == 0, (passed.stdout + passed.stderr)[-3000:]
    assert json.loads((tmp_path / "passed" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1


def test_rtc_refuses_a_history_policy_and_accepts_pi05_mode(tiny_checkpoint, tiny_dataset):
    """LeRobot 0.7's RTC engine keeps only the latest capture (lerobot/inference/rtc.py, notify_observation:
    ``self._obs_holder["obs"] = owned``) and reads it when a chunk is due, so the ticks in between never reach the
    history: with history, supports_rtc() is False and lerobot-rollout's --inference.type=rtc stops at build
    time with its 'use --inference.type=sync' message, before any hardware."""
    from threading import Event

    from lerobot.configs import PreTrainedConfig
    from lerobot.inference import supports_rtc_inference
    from lerobot.inference.factory import RTCInferenceConfig
    from lerobot.rollout.context import build_rollout_context

    from tests.policy.tiny import make_policy_and_processors

    policy_cfg = PreTrainedConfig.from_pretrained(tiny_checkpoint)
    policy_cfg.pretrained_path = tiny_checkpoint
    cfg = SimpleNamespace(policy=policy_cfg, inference=RTCInferenceConfig(), use_torch_compile=False, device="cpu",
                          tf32=None)
    cfg.inference.rtc.enabled = True
    with pytest.raises(ValueError, match=r"RTC inference is not supported by policy type 'temporalflow'.*"
                                         r"--inference.type=sync"):
        build_rollout_context(cfg, Event())

    with_history, _, _ = make_policy_and_processors(tiny_dataset.meta)
    without, _, _ = make_policy_and_processors(tiny_dataset.meta, history_mode="none")
    assert not with_history.supports_rtc() and not supports_rtc_inference(with_history)
    assert without.supports_rtc() and supports_rtc_inference(without)  # pi05's RTC path stays available
    with_history.close()
