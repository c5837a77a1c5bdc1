"""Training proof: the plugin is found by LeRobot's own CLI with no flag, and the tiny model overfits."""

import json
import os
import re
import shlex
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
    assert cfg["history_fps"] == 10.0  # the dataset's fps: the rate the history offsets count ticks at
    assert (ckpt / "model.safetensors").exists() and (ckpt / "policy_preprocessor.json").exists()
    assert "flow_loss" in res.stdout + res.stderr or "loss" in res.stdout + res.stderr


def _train_cmd(ds, out_dir, steps=2):
    return [
        str(VENV_BIN / "lerobot-train"), "--policy.type=temporalflow", "--policy.model_size=tiny",
        f"--dataset.repo_id={ds.repo_id}", f"--dataset.root={ds.root}", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--policy.chunk_size=16", "--policy.tokenizer_max_length=64",
        f"--steps={steps}", "--batch_size=2", "--num_workers=0", f"--save_freq={steps}", "--log_freq=1",
        "--env_eval_freq=0", f"--output_dir={out_dir}",
    ]


@pytest.mark.slow
def test_lerobot_train_cli_refuses_geometric_augmentation_and_its_suggested_flag_trains(tiny_dataset, tmp_path):
    # LeRobot 0.7's default transform set has a RandomAffine: refused before any data is read, naming the flag that
    # keeps the photometric ones (draccus takes `tfs` only whole, as JSON: `tfs.affine.weight=0` is no argument).
    base = _train_cmd(tiny_dataset, tmp_path / "refused") + ["--dataset.image_transforms.enable=true"]
    res = subprocess.run(base, env=_env(), capture_output=True, text=True, cwd="/", timeout=600)
    out = res.stdout + res.stderr
    assert res.returncode != 0 and "tfs.affine (RandomAffine) is a geometric augmentation" in out, out[-4000:]
    flag = re.search(r"--dataset\.image_transforms\.tfs='\{.*?\}'", out)
    assert flag, out[-4000:]
    assert flag.group(0) in (Path(__file__).resolve().parents[2] / "README.md").read_text()  # README gives the same
    # pasted into a shell as the message (and README) writes it, through the real console script
    out_dir = tmp_path / "photometric"
    line = " ".join([shlex.join(_train_cmd(tiny_dataset, out_dir)), "--dataset.image_transforms.enable=true",
                     flag.group(0)])
    res = subprocess.run(["bash", "-c", line], env=_env(), capture_output=True, text=True, cwd="/", timeout=600)
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]
    saved = json.loads((out_dir / "checkpoints" / "000002" / "pretrained_model" / "train_config.json").read_text())
    tfs = saved["dataset"]["image_transforms"]
    assert tfs["enable"] and sorted(tfs["tfs"]) == ["brightness", "contrast", "hue", "saturation", "sharpness"]
    assert {t["type"] for t in tfs["tfs"].values()} == {"ColorJitter", "SharpnessJitter"}


def test_overfits_one_episode_action_and_flow_losses_fall_by_half(tmp_path):
    # one short episode, head camera only and the shortest prompt budget that holds its task and state (63 tokens)
    ds = make_dataset(tmp_path / "one", episodes=1, length=20, wrist=False)
    policy, pre, _ = make_policy_and_processors(ds.meta, tokenizer_max_length=64)
    batch = pre(training_batch(ds, policy.config, indices=(9, 13, 16, 19)))
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    policy.train()
    history = []
    # 40 steps: at 25 (enough on LeRobot 0.6.1) the flow loss on 0.7 is still above its start, having first risen
    # while the action expert moved the shared backbone (measured: 0.00098 -> 0.00138 at 25, 7e-5 at 37).
    for _ in range(40):
        torch.manual_seed(0)  # same noise and time every step: memorize one batch
        loss, info = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append((info["action_loss"], info["flow_loss"]))
    (a0, f0), (a1, f1) = history[0], history[-1]
    assert a1 <= 0.5 * a0, history
    assert f1 <= 0.5 * f0, history
