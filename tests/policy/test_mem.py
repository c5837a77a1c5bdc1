"""history_mode=mem: pi05 + LeRobot's MEM visual memory (lerobot/policies/pi05/memory.py) at our size presets.

Training and inference run pi05's own MEM code (PI05Policy._preprocess_images' 5-D path -> embed_image(frame_mask)
-> memory.encode_video_with_mem; PI05Policy._stack_inference_memory at inference), with pi05's attention mask.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.policy.tiny import HEAD, WRIST, make_policy_and_processors, tiny_config, training_batch

MEM = dict(history_mode="mem", use_visual_memory=True, memory_frames=3, memory_stride=8,
           memory_temporal_attention_every=1)  # the tiny preset's SigLIP has one layer
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def mem_bundle(tiny_dataset):
    policy, pre, post = make_policy_and_processors(tiny_dataset.meta, seed=2, **MEM)
    return policy, pre, post, pre(training_batch(tiny_dataset, policy.config))


# Config --------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("overrides, message", [
    (dict(history_mode="mem"), "set use_visual_memory=true"),
    (dict(use_visual_memory=True), "use_visual_memory=true with history_mode='queries'"),
    (dict(history_mode="none", use_visual_memory=True), "use_visual_memory=true with history_mode='none'"),
    (dict(history_mode="mem", use_visual_memory=True, use_proprioceptive_memory=True), "use_proprioceptive_memory"),
])
def test_mem_and_use_visual_memory_go_together(overrides, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(**overrides)


@pytest.mark.parametrize("frames, stride, indices", [(3, 8, [-16, -8, 0]), (3, 7, [-14, -7, 0]),
                                                      (6, 30, [-150, -120, -90, -60, -30, 0]), (1, 8, [0])])
def test_mem_delta_indices_are_pi05s(frames, stride, indices):
    cfg = tiny_config(**{**MEM, "memory_frames": frames, "memory_stride": stride})
    assert cfg.image_observation_delta_indices == indices and cfg.observation_delta_indices is None
    assert cfg.state_observation_delta_indices is None
    assert cfg.uses_memory and not cfg.uses_history and cfg.history_frame_offsets == () and not cfg.trains_flow


def test_a_temporal_cadence_deeper_than_the_preset_is_a_startup_error(tiny_dataset):
    with pytest.raises(ValueError, match=r"memory_temporal_attention_every=4 exceeds the 1 SigLIP layers"):
        make_policy_and_processors(tiny_dataset.meta, **{**MEM, "memory_temporal_attention_every": 4})


# Dataset -------------------------------------------------------------------------------------------------------
def test_every_camera_reads_the_memory_frames_with_is_pad(tiny_dataset, mem_bundle):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    policy, pre, _, _ = mem_bundle
    single = LeRobotDataset(tiny_dataset.repo_id, root=tiny_dataset.root)
    idx = (3, 12, 20, 24 + 17)  # ep 0 at t=3, 12, 20; ep 1 at t=17
    raw = training_batch(tiny_dataset, policy.config, indices=idx)
    assert raw[HEAD].shape == (4, 3, 3, 60, 80) and raw[WRIST].shape == (4, 3, 3, 32, 32)
    assert raw["observation.state"].shape == (4, 6)  # state stays single-frame (no proprioceptive memory)
    for row, i in enumerate(idx):
        ep_start = 0 if i < 24 else 24
        t = i - ep_start
        expected_pad = [t - 16 < 0, t - 8 < 0, False]
        assert raw[f"{HEAD}_is_pad"][row].tolist() == expected_pad
        for k, off in enumerate((16, 8, 0)):
            src = ep_start + max(t - off, 0)  # LeRobot repeats the first frame where it pads
            assert torch.equal(raw[HEAD][row, k], single[src][HEAD]) and torch.equal(raw[WRIST][row, k], single[src][WRIST])
    batch = pre(raw)  # the preprocessor keeps every camera's memory frames
    assert batch[HEAD].shape == (4, 3, 3, 60, 80) and batch[WRIST].shape == (4, 3, 3, 32, 32)


# Training ------------------------------------------------------------------------------------------------------
def test_mem_forward_trains_with_pi05s_loss_only(mem_bundle):
    policy, _, _, batch = mem_bundle
    assert policy.model.temporal is None and policy.history_cache is None
    assert not any("temporal" in n for n, _ in policy.named_parameters())
    torch.manual_seed(0)
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and set(info) == {"loss", "action_loss", "loss_per_dim"}
    loss.backward()
    vision = policy.model.paligemma_with_expert.paligemma.model.vision_tower
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in vision.parameters())
    policy.zero_grad()
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (4,)


def test_memory_frames_reach_the_actions_and_padded_frames_do_not(mem_bundle):
    policy, _, _, batch = mem_bundle
    noise = torch.randn(4, 16, 32)
    base = policy.predict_action_chunk(batch, noise=noise)
    past = dict(batch)
    past[HEAD] = batch[HEAD].clone()
    past[HEAD][:, :-1] = torch.rand_like(past[HEAD][:, :-1])  # only the past frames change
    changed = policy.predict_action_chunk(past, noise=noise)
    valid = ~batch[f"{HEAD}_is_pad"][:, :-1].all(-1)  # rows with at least one real past frame
    assert valid.any() and (~valid).any()
    assert ((changed - base).abs().amax(dim=(1, 2)) > 1e-6)[valid].all()
    # a frame before the episode start is masked out of MEM's temporal attention: its pixels are never read
    torch.testing.assert_close(changed[~valid], base[~valid], rtol=0, atol=0)


def test_mem_with_one_frame_is_pi05_bitwise(tiny_dataset):
    """memory_frames=1: MEM's video path with T=1 is SigLIP frame by frame (memory.py: a softmax over one step is
    the identity), so the model is history_mode=none exactly: same parameters, same loss, same actions."""
    one, pre1, _ = make_policy_and_processors(tiny_dataset.meta, seed=4, **{**MEM, "memory_frames": 1})
    none, pre0, _ = make_policy_and_processors(tiny_dataset.meta, seed=4, history_mode="none")
    sd1, sd0 = one.state_dict(), none.state_dict()
    assert sd1.keys() == sd0.keys() and all(torch.equal(sd1[k], sd0[k]) for k in sd0)
    b1, b0 = pre1(training_batch(tiny_dataset, one.config)), pre0(training_batch(tiny_dataset, none.config))
    assert b1[HEAD].shape == (4, 1, 3, 60, 80) and b0[HEAD].shape == (4, 3, 60, 80)
    torch.manual_seed(0)
    l1, _ = one.forward(b1)
    torch.manual_seed(0)
    l0, _ = none.forward(b0)
    assert torch.equal(l1, l0)
    noise = torch.randn(4, 16, 32)
    assert torch.equal(one.predict_action_chunk(b1, noise=noise), none.predict_action_chunk(b0, noise=noise))


def test_mem_training_without_memory_frames_is_an_error(mem_bundle):
    policy, _, _, batch = mem_bundle
    single = {**batch, HEAD: batch[HEAD][:, -1], WRIST: batch[WRIST][:, -1]}
    with pytest.raises(ValueError, match="history_mode='mem' trains on 3 frames per camera"):
        policy.forward(single)


# Inference -----------------------------------------------------------------------------------------------------
def test_select_action_reads_the_frames_training_reads(tiny_dataset, mem_bundle, monkeypatch):
    """Step t of a rollout sees each camera at [t-16, t-8, t] with is_pad before the episode start, exactly the
    dataset's sample at t (pi05's MEM queue), and a replan gives the chunk of that sample."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    policy, pre, _, _ = mem_bundle
    single = LeRobotDataset(tiny_dataset.repo_id, root=tiny_dataset.root)
    seen = []
    stack = policy._stack_inference_memory
    monkeypatch.setattr(policy, "_stack_inference_memory", lambda b: seen.append(stack(b)) or seen[-1])
    policy.reset()
    noise = torch.randn(1, 16, 32)
    actions = []
    for t in range(24):  # episode 0
        obs = pre(torch.utils.data.default_collate([single[t]]))
        actions.append(policy.select_action(obs, noise=noise))
    assert policy.history_cache is None and len(seen) == 24
    for t in (0, 5, 8, 15, 16, 23):
        want = pre(training_batch(tiny_dataset, policy.config, indices=(t,)))
        for cam in (HEAD, WRIST):
            assert torch.equal(seen[t][cam], want[cam]), (t, cam)
            assert torch.equal(seen[t][f"{cam}_is_pad"], want[f"{cam}_is_pad"].bool()), (t, cam)
    replan = pre(training_batch(tiny_dataset, policy.config, indices=(16,)))
    chunk = policy.predict_action_chunk(replan, noise=noise)  # brings its memory: the queue is left alone
    assert len(seen) == 24
    torch.testing.assert_close(torch.stack(actions[16:24], 1), chunk[:, :8], rtol=0, atol=0)


def test_mem_refuses_rtc_and_chunk_serving(mem_bundle):
    policy, *_ = mem_bundle
    assert not policy.supports_rtc()
    with pytest.raises(ValueError, match="Chunk inference cannot sample"):  # pi05 MEM's own refusal
        policy.chunk_inference_spec()


def test_mem_checkpoint_round_trip_is_strict_and_exact(mem_bundle, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    policy, pre, post, batch = mem_bundle
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    cfg = PreTrainedConfig.from_pretrained(tmp_path)
    assert (cfg.history_mode, cfg.use_visual_memory, cfg.memory_frames, cfg.memory_stride) == ("mem", True, 3, 8)
    loaded = get_policy_class(cfg.type).from_pretrained(tmp_path, config=cfg)
    sd, lsd = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == lsd.keys() and all(torch.equal(sd[k], lsd[k]) for k in sd)
    pre2, _ = make_pre_post_processors(cfg, pretrained_path=str(tmp_path))
    step = next(s for s in pre2.steps if type(s).__name__ == "SelectCurrentFrameStep")
    assert step.keep_images
    noise = torch.randn(4, 16, 32)
    torch.testing.assert_close(loaded.predict_action_chunk(batch, noise=noise),
                               policy.predict_action_chunk(batch, noise=noise), rtol=0, atol=0)


# The real console scripts ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_lerobot_train_then_eval_history_mode_mem(tiny_dataset, tmp_path):
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled",
               OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    out_dir = tmp_path / "run"
    cmd = [
        str(VENV_BIN / "lerobot-train"), "--policy.type=temporalflow", "--policy.model_size=tiny",
        "--policy.history_mode=mem", "--policy.use_visual_memory=true", "--policy.memory_frames=3",
        "--policy.memory_stride=8", "--policy.memory_temporal_attention_every=1",
        f"--dataset.repo_id={tiny_dataset.repo_id}", f"--dataset.root={tiny_dataset.root}", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--policy.chunk_size=16", "--policy.tokenizer_max_length=64",
        "--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2", "--log_freq=1", "--env_eval_freq=0",
        f"--output_dir={out_dir}",
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd="/", timeout=600)
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]
    ckpt = out_dir / "checkpoints" / "000002" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert (cfg["type"], cfg["history_mode"], cfg["use_visual_memory"], cfg["memory_stride"]) == \
        ("temporalflow", "mem", True, 8)

    out = tmp_path / "eval"
    cmd = [str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=temporalflow_toy",
           "--env.episode_length=20", "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=false",
           "--policy.device=cpu", f"--output_dir={out}"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    assert json.loads((out / "eval_info.json").read_text())["overall"]["n_episodes"] == 2


# The ablation rows ---------------------------------------------------------------------------------------------
def _ablation_rows() -> dict[str, list[str]]:
    import re

    text = (Path(__file__).resolve().parents[2] / "configs" / "train" / "ablations.md").read_text()
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[1].startswith("`--policy"):
            rows[cells[0]] = re.sub(r"<fps>", "10", cells[1].strip("`")).split()
    return rows


def test_every_ablation_row_parses_on_the_libero_recipe():
    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    rows = _ablation_rows()
    assert {"pi0.5", "Ours", "pi0.5 + MEM, same window", "pi0.5 + MEM, MEM default"} <= set(rows)
    recipe = Path(__file__).resolve().parents[2] / "configs" / "train" / "libero.yaml"
    for name, flags in rows.items():
        cfg = draccus.parse(TrainPipelineConfig, config_path=str(recipe), args=flags).policy
        assert cfg.model_size == "full", name  # every row at the recipe's backbone size
        if "MEM" in name:
            assert cfg.uses_memory and cfg.use_visual_memory and not cfg.uses_history
    same = draccus.parse(TrainPipelineConfig, config_path=str(recipe), args=rows["pi0.5 + MEM, same window"]).policy
    default = draccus.parse(TrainPipelineConfig, config_path=str(recipe), args=rows["pi0.5 + MEM, MEM default"]).policy
    assert same.image_observation_delta_indices == [-16, -8, 0]
    assert default.image_observation_delta_indices == [-50, -40, -30, -20, -10, 0]  # six frames 1 s apart at 10 fps


def test_so101_rows_train_mem_through_the_same_runner():
    import draccus

    from lerobot_temporalflow import TemporalFlowConfig
    from lerobot_temporalflow.experiments.so101_runs import history_flags

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples"))
    try:
        from so101_experiment import MODELS
    finally:
        sys.path.pop(0)
    mem_rows = {name: spec for name, spec in MODELS.items() if spec[0] == "mem"}
    assert [spec[1] for spec in mem_rows.values()] == [(3, 8), (6, 10)]
    for mode, memory in MODELS.values():
        flags = [f.removeprefix("--policy.") for f in history_flags(mode, memory)]
        cfg = draccus.parse(TemporalFlowConfig, args=["--model_size=tiny", "--device=cpu", "--push_to_hub=false",
                                                      *(f"--{f}" for f in flags)])
        assert cfg.history_mode == mode and cfg.uses_memory == (memory is not None)
    with pytest.raises(ValueError, match="mem rows need"):
        history_flags("mem")
