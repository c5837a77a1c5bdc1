"""Training proof: the plugin is found by LeRobot's own CLI with no flag, and the tiny model overfits."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.policy.tiny import make_dataset, make_policy_and_processors, training_batch

VENV_BIN = Path(sys.executable).parent


def _env():
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled",
               OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)  # the subprocess must find the plugin as an installed distribution, not via tests
    return env


def test_plugin_is_discovered_without_importing_it():
    code = (
        "import sys\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "assert 'lerobot_temporalflow' not in sys.modules\n"
        "register_third_party_plugins()\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.policies.factory import get_policy_class\n"
        "cls = PreTrainedConfig.get_choice_class('temporalflow')\n"
        "print(cls.__name__, get_policy_class('temporalflow').__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, cwd="/")
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-2:] == ["TemporalFlowConfig", "TemporalFlowPolicy"]


@pytest.mark.slow
def test_lerobot_train_cli_runs_temporalflow(tiny_dataset, tmp_path):
    out_dir = tmp_path / "run"
    cmd = [
        str(VENV_BIN / "lerobot-train"), "--policy.type=temporalflow", "--policy.model_size=tiny",
        f"--dataset.repo_id={tiny_dataset.repo_id}", f"--dataset.root={tiny_dataset.root}", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--policy.chunk_size=16", "--policy.tokenizer_max_length=64",
        "--steps=3", "--batch_size=2", "--num_workers=0", "--save_freq=3", "--log_freq=1", "--env_eval_freq=0",
        f"--output_dir={out_dir}",
    ]
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, cwd="/", timeout=600)
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]
    ckpt = out_dir / "checkpoints" / "000003" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "temporalflow" and cfg["history_camera"] == "observation.images.head"
    assert (ckpt / "model.safetensors").exists() and (ckpt / "policy_preprocessor.json").exists()
    assert "flow_loss" in res.stdout + res.stderr or "loss" in res.stdout + res.stderr


def test_overfits_one_episode_action_and_flow_losses_fall_by_half(tmp_path):
    # one short episode, head camera only and a short prompt: the smallest sequence the architecture allows
    ds = make_dataset(tmp_path / "one", episodes=1, length=20, wrist=False)
    policy, pre, _ = make_policy_and_processors(ds.meta, tokenizer_max_length=40)
    batch = pre(training_batch(ds, policy.config, indices=(9, 13, 16, 19)))
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    policy.train()
    history = []
    for _ in range(25):
        torch.manual_seed(0)  # same noise and time every step: memorize one batch
        loss, info = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append((info["action_loss"], info["flow_loss"]))
    (a0, f0), (a1, f1) = history[0], history[-1]
    assert a1 <= 0.5 * a0, history
    assert f1 <= 0.5 * f0, history
