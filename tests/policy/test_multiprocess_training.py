"""Two-process data-parallel training through LeRobot's own accelerate path (gloo on CPU), and which parameters get
no gradient in each configuration (why LeRobot's DDP default `find_unused_parameters=True` must stay)."""

import hashlib
import json
import shutil
import sys
from pathlib import Path

import pytest

from lerobot_temporalflow.experiments.cli_runs import parse_train_losses, run_logged
from tests.policy.tiny import make_policy_and_processors, training_batch

VENV_BIN = Path(sys.executable).parent
IMAGE = "observation.images.image"


def torchrun_train_cmd(root, out_dir, *extra, steps=3, nproc=2):
    """The tested CPU command (README, Multi-GPU): `accelerate launch --cpu --num_processes=2` would silently start
    ONE process (accelerate's simple launcher); torchrun gives two gloo ranks that LeRobot's Accelerator joins."""
    return [
        str(VENV_BIN / "torchrun"), "--standalone", f"--nproc_per_node={nproc}", str(VENV_BIN / "lerobot-train"),
        "--policy.type=temporalflow", "--policy.model_size=tiny", "--dataset.repo_id=local/libero_tiny",
        f"--dataset.root={root}", f"--policy.history_camera={IMAGE}", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--policy.chunk_size=16", "--policy.tokenizer_max_length=64",
        f"--steps={steps}", "--batch_size=2", "--num_workers=0", f"--save_freq={steps}", "--log_freq=1",
        "--env_eval_freq=0", f"--output_dir={out_dir}", *extra,
    ]


def _tree_digest(d: Path) -> dict:
    return {str(p.relative_to(d)): (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def sidecar_root(tmp_path_factory):
    from lerobot_temporalflow.data.labelling import label_dataset
    from lerobot_temporalflow.data.synthetic import LIBERO_YAML, make_libero_like_dataset

    root = make_libero_like_dataset(tmp_path_factory.mktemp("ddp") / "libero_tiny", lengths=(20, 18))
    label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    return root


def _assert_two_ranks(out_dir: Path, log: Path) -> list[dict]:
    text = log.read_text()
    assert "Effective batch size: 2 x 2 dp workers" in text, text[-3000:]
    rows = parse_train_losses(log)
    assert [r["step"] for r in rows] == [1, 2, 3] and [r["smpl"] for r in rows] == [4, 8, 12], rows  # 2 ranks x 2
    ckpt = out_dir / "checkpoints" / "000003"
    state = json.loads((ckpt / "training_state" / "training_step.json").read_text())
    assert state["dp_world_size"] == 2 and state["parallelism"]["dp_replicate"] == 2, state
    return rows


@pytest.mark.slow
def test_two_processes_train_with_sidecar_labels_read_only_in_every_rank(sidecar_root, tmp_path):
    before = _tree_digest(sidecar_root / "temporal_flow")
    out_dir, log = tmp_path / "run", tmp_path / "train.log"
    run_logged(torchrun_train_cmd(sidecar_root, out_dir), log, timeout=600)
    rows = _assert_two_ranks(out_dir, log)
    # the logged metrics are means over both ranks (lerobot_train.py train_metrics): each rank read its own labels
    assert all(r["flow_valid_fraction"] > 0 and r["flow_loss"] > 0 for r in rows), rows
    assert _tree_digest(sidecar_root / "temporal_flow") == before  # no rank wrote, touched or rewrote the sidecar
    cfg = json.loads((out_dir / "checkpoints" / "000003" / "pretrained_model" / "config.json").read_text())
    assert cfg["history_mode"] == "queries" and cfg["flow_loss_weight"] == 1.0


@pytest.mark.slow
def test_two_processes_train_without_flow_loss_and_without_labels(sidecar_root, tmp_path):
    # "2Q w/o flow" on a dataset with no sidecar: the flow decoders and the VLM's last layer get no gradient here
    root = tmp_path / "unlabelled"
    shutil.copytree(sidecar_root, root, ignore=shutil.ignore_patterns("temporal_flow"))
    out_dir, log = tmp_path / "run", tmp_path / "train.log"
    run_logged(torchrun_train_cmd(root, out_dir, "--policy.flow_loss_weight=0"), log, timeout=600)
    rows = _assert_two_ranks(out_dir, log)
    assert all(r["loss"] == r["action_loss"] and "flow_loss" not in r for r in rows), rows


# Parameters that get no gradient from one training forward, per configuration (tiny: 2 VLM layers). pi05 itself has
# some in every configuration: the two lm_heads are never called, and without a flow loss nothing reads the VLM's last
# layer output (the action expert reads only its keys/values), as in pi05. That is why LeRobot keeps DDP's
# find_unused_parameters=True by default (lerobot/configs/accelerator.py DDPConfig) and we rely on it rather than
# building per-mode module trees: `--accelerator.ddp.find_unused_parameters=false` stops DDP at the second step.
LM_HEADS = {"model.paligemma_with_expert.paligemma.lm_head.weight", "model.paligemma_with_expert.gemma_expert.lm_head.weight"}
LAST_VLM_LAYER = {f"model.paligemma_with_expert.paligemma.model.language_model.{n}" for n in (
    "layers.1.self_attn.o_proj.weight", "layers.1.mlp.gate_proj.weight", "layers.1.mlp.up_proj.weight",
    "layers.1.mlp.down_proj.weight", "layers.1.post_attention_layernorm.weight", "norm.weight")}


def _decoder(rho):
    return {f"model.temporal.decoders.flow_{rho}.{n}.{w}" for n in ("norm", "film_gamma", "film_beta", "hidden", "out")
            for w in ("weight", "bias")}


@pytest.mark.parametrize("mode, flow_loss_weight, unused", [
    ("queries", 1.0, LM_HEADS),
    # lambda = 0: the decoders are frozen (requires_grad False), so they are not unused trainable parameters
    ("queries", 0.0, LM_HEADS | LAST_VLM_LAYER),
    ("q8_only", 0.0, LM_HEADS | LAST_VLM_LAYER),
    ("q15_only", 1.0, LM_HEADS),
    ("multi_frame", 1.0, LM_HEADS | LAST_VLM_LAYER),
    ("none", 1.0, LM_HEADS | LAST_VLM_LAYER),
])
def test_parameters_without_gradient_per_configuration(tiny_dataset, mode, flow_loss_weight, unused):
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta, history_mode=mode, flow_loss_weight=flow_loss_weight)
    policy.train()
    loss, _ = policy.forward(pre(training_batch(tiny_dataset, policy.config, indices=(3, 20))))
    loss.backward()
    assert {n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None} == unused
    frozen = {n for n, p in policy.named_parameters() if not p.requires_grad}
    rhos = policy.config.query_offsets
    assert frozen == (set().union(*(_decoder(r) for r in rhos)) if flow_loss_weight == 0 else set())
