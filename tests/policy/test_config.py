"""TemporalFlowConfig validation, dataset history loading and the augmentation guard."""

import inspect
import logging
import os
import sys
from pathlib import Path

import pytest
import torch

from tests.console_script import run_many
from tests.policy.tiny import HEAD, WRIST, tiny_config, training_batch

VENV_BIN = Path(sys.executable).parent


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(history_mode="three_queries"), "history_mode='three_queries'"),
        (dict(history_offsets=(8, 15)), "history_offsets"),
        (dict(history_offsets=(15, 0)), "history_offsets"),
        (dict(history_offsets=(12, 6, 6)), r"history_offsets=\(12, 6, 6\): repeated; expected one or more distinct"),
        (dict(history_offsets=(12, -6, 3)), r"history_offsets=\(12, -6, 3\): not positive"),
        (dict(history_offsets=()), r"history_offsets=\(\): no offset"),
        (dict(model_size="huge"), "model_size='huge'"),
        (dict(history_cache="sometimes"), "history_cache='sometimes'"),
        (dict(flow_loss_weight=-1.0), "flow_loss_weight"),
        (dict(history_offsets=(15.7, 8.2)), r"history_offsets=\(15.7, 8.2\): not whole frame counts; expected one or "
                                            "more distinct positive whole frame offsets, strictly decreasing"),
        (dict(history_offsets=(8, 15)), r"history_offsets=\(8, 15\): not longest first"),
    ],
)
def test_invalid_config_names_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        tiny_config(**kw)


def test_whole_float_offsets_are_frames():
    """A YAML/JSON 15.0 is frame 15; only a fractional offset (silently truncated before) is refused."""
    assert tiny_config(history_offsets=(15.0, 8)).history_offsets == (15, 8)


@pytest.mark.parametrize("offsets, frames, queries", [((15,), (15,), (15,)), ((12, 6, 3), (12, 6, 3), (3, 6, 12)),
                                                      ([20, 10, 5, 1], (20, 10, 5, 1), (1, 5, 10, 20))])
def test_any_number_of_offsets_has_a_frame_and_a_query_each(offsets, frames, queries):
    cfg = tiny_config(history_offsets=offsets)
    assert cfg.history_offsets == frames and cfg.history_frame_offsets == frames and cfg.query_offsets == queries
    assert cfg.image_observation_delta_indices == [-o for o in frames] + [0]


# Every check TemporalFlowConfig.__post_init__ runs (pi05's own included, through super()), as a lerobot CLI flag and
# as the Python field that gives the same value after draccus decodes the flag.
CONFIG_CHECKS = {
    "history_mode": ("--policy.history_mode=bogus", dict(history_mode="bogus")),
    "attention_kernel": ("--policy.attention_kernel=flash", dict(attention_kernel="flash")),
    "model_size": ("--policy.model_size=huge", dict(model_size="huge")),
    "mem_needs_visual_memory": ("--policy.history_mode=mem", dict(history_mode="mem")),
    "visual_memory_needs_mem": ("--policy.use_visual_memory=true", dict(use_visual_memory=True)),
    "proprioceptive_memory": ("--policy.use_proprioceptive_memory=true", dict(use_proprioceptive_memory=True)),
    "history_cache": ("--policy.history_cache=sometimes", dict(history_cache="sometimes")),
    "history_offsets_equal": ("--policy.history_offsets=[8,8]", dict(history_offsets=(8, 8))),
    "history_offsets_zero": ("--policy.history_offsets=[15,0]", dict(history_offsets=(15, 0))),
    "history_offsets_order": ("--policy.history_offsets=[3,6,12]", dict(history_offsets=(3, 6, 12))),
    "flow_loss_weight": ("--policy.flow_loss_weight=-1", dict(flow_loss_weight=-1.0)),
    "flow_huber_delta": ("--policy.flow_huber_delta=0", dict(flow_huber_delta=0.0)),
    "grad_share_freq": ("--policy.grad_share_freq=-1", dict(grad_share_freq=-1)),
    "history_fps": ("--policy.history_fps=0", dict(history_fps=0.0)),
    "pi05_memory_stride": ("--policy.memory_stride=0", dict(memory_stride=0)),
}


def _expected_line(kw) -> str:
    from lerobot_temporalflow.configuration_temporalflow import TemporalFlowConfigError

    with pytest.raises(TemporalFlowConfigError) as err:
        tiny_config(**kw)
    assert "\n" not in str(err.value)
    return f"error: {err.value}"


def test_the_cli_table_covers_every_check():
    from lerobot_temporalflow.configuration_temporalflow import TemporalFlowConfig

    source = inspect.getsource(TemporalFlowConfig.__post_init__) + inspect.getsource(
        TemporalFlowConfig._check_memory_fields)
    ours = source.count("raise TemporalFlowConfigError(") - 1  # the re-raise of pi05's checks is one row (pi05_memory_stride)
    assert "raise ValueError" not in source
    # history_offsets has one raise for its rules, three rows here (repeated, not positive, not longest first)
    assert len(CONFIG_CHECKS) == ours + 1 + 2, (ours, sorted(CONFIG_CHECKS))
    messages = [_expected_line(kw) for _, kw in CONFIG_CHECKS.values()]
    assert len(set(messages)) == len(messages)


def _cli_env():
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
            "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"}


def _checkpoint_config(folder: Path) -> Path:
    """A checkpoint folder as far as lerobot-eval's parsing reads it: config.json (the checks fire before weights)."""
    folder.mkdir(parents=True)
    tiny_config(history_fps=10.0)._save_pretrained(folder)
    return folder


def _assert_one_line_errors(results, expected):
    for name, (code, output), line in zip(CONFIG_CHECKS, results, expected, strict=True):
        last = output.strip().splitlines()[-1]
        assert code != 0 and last == line and "Traceback" not in output, (name, code, output[-2000:])


def test_lerobot_train_prints_every_config_check_as_its_last_line(tmp_path):
    """lerobot-train: draccus used to print only "Couldn't instantiate class TemporalFlowConfig"."""
    base = ["--policy.type=temporalflow", "--policy.model_size=tiny", "--dataset.repo_id=local/none",
            f"--output_dir={tmp_path / 'out'}"]
    argvs = [base + [flag] for flag, _ in CONFIG_CHECKS.values()]
    results = run_many(VENV_BIN / "lerobot-train", argvs, env=_cli_env(), cwd=tmp_path)
    _assert_one_line_errors(results, [_expected_line(kw) for _, kw in CONFIG_CHECKS.values()])
    assert not (tmp_path / "out").exists()


def test_lerobot_eval_prints_every_config_check_as_its_last_line(tmp_path):
    """lerobot-eval parses the checkpoint's config with the --policy.* overrides inside EvalPipelineConfig: it used to
    end in two chained tracebacks, draccus's last."""
    ckpt = _checkpoint_config(tmp_path / "ckpt")
    base = [f"--policy.path={ckpt}", "--env.type=temporalflow_toy", f"--output_dir={tmp_path / 'out'}"]
    argvs = [base + [flag] for flag, _ in CONFIG_CHECKS.values()]
    results = run_many(VENV_BIN / "lerobot-eval", argvs, env=_cli_env(), cwd=tmp_path)
    _assert_one_line_errors(results, [_expected_line(kw) for _, kw in CONFIG_CHECKS.values()])
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("script", ["lerobot-train", "lerobot-eval"])
def test_the_console_script_itself_prints_the_config_error_last(script, tmp_path):
    """One check per command as a plain subprocess of the console script (what run_many stands for)."""
    import subprocess

    ckpt = _checkpoint_config(tmp_path / "ckpt")
    args = (["--policy.type=temporalflow", "--dataset.repo_id=local/none"] if script == "lerobot-train" else
            [f"--policy.path={ckpt}", "--env.type=temporalflow_toy"])
    proc = subprocess.run([str(VENV_BIN / script), *args, "--policy.history_fps=0"], capture_output=True, text=True,
                          env=_cli_env(), cwd=tmp_path, timeout=600)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert proc.stderr.strip().splitlines()[-1] == _expected_line(dict(history_fps=0.0)), proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr


def test_warns_when_n_action_steps_not_chunk_aligned(caplog):
    with caplog.at_level(logging.WARNING):
        tiny_config(n_action_steps=10)
    assert "n_action_steps=10" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        tiny_config(n_action_steps=16)
    assert "n_action_steps" not in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):  # the warning names the configured offsets, not the paper's pair
        tiny_config(history_offsets=(12, 6, 3), n_action_steps=16)
    assert "history_offsets=[12, 6, 3] assume 13-step chunks (the longest offset, t-12," in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        tiny_config(history_offsets=(12, 6, 3), n_action_steps=13)
    assert "n_action_steps" not in caplog.text


def test_the_paper_offsets_are_written_once():
    from lerobot_temporalflow.configuration_temporalflow import TemporalFlowConfig
    from lerobot_temporalflow.constants import FLOW_INTERVALS
    from lerobot_temporalflow.temporal.attention_layout import PAPER_OFFSETS

    assert TemporalFlowConfig.history_offsets is FLOW_INTERVALS is PAPER_OFFSETS == (15, 8)


def test_missing_history_camera_is_an_error(tiny_dataset):
    from lerobot.policies.factory import make_policy

    with pytest.raises(ValueError, match="history_camera='observation.images.front' is not a camera"):
        make_policy(tiny_config(history_camera="observation.images.front"), ds_meta=tiny_dataset.meta)


@pytest.mark.parametrize(
    "mode, indices", [("queries", [-15, -8, 0]), ("q15_only", [-15, -8, 0]), ("q8_only", [-8, 0]),
                      ("multi_frame", [-15, -8, 0]), ("none", None)]
)
def test_delta_indices_per_mode(mode, indices):
    cfg = tiny_config(history_mode=mode)
    # The history offsets are image-only (state stays single-frame); dataset_hooks narrows them to the history camera.
    assert cfg.observation_delta_indices is None and cfg.image_observation_delta_indices == indices


def test_only_the_history_camera_is_loaded_at_offsets(tiny_dataset):
    cfg = tiny_config()
    batch = training_batch(tiny_dataset, cfg, indices=(3, 10, 20, 24 + 16))
    assert batch[HEAD].shape == (4, 3, 3, 60, 80)
    assert batch[WRIST].shape == (4, 3, 32, 32)  # single frame: no unneeded decode
    assert batch["observation.state"].shape == (4, 6)
    assert batch["observation.temporal_flow.8"].shape == (4, 16, 16, 2)
    assert f"{WRIST}_is_pad" not in batch and "observation.state_is_pad" not in batch
    # frame 3: both history frames precede the start; frame 10: only t-15; frame 20 and episode-2 frame 16: none
    expected = torch.tensor([[1, 1, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0]], dtype=torch.bool)
    assert torch.equal(batch[f"{HEAD}_is_pad"], expected)
    # padded frames are the episode's first frame (LeRobot clamps): frame 3's t-15 and t-8 equal frame 0
    first = training_batch(tiny_dataset, tiny_config(history_mode="none"), indices=(0,))[HEAD][0]
    assert torch.equal(batch[HEAD][0, 0], first) and torch.equal(batch[HEAD][0, 1], first)
    # unpadded history is the right frame: frame 20's t-8 is frame 12
    f12 = training_batch(tiny_dataset, tiny_config(history_mode="none"), indices=(12,))[HEAD][0]
    assert torch.equal(batch[HEAD][2, 1], f12)


def test_geometric_augmentation_is_refused(tiny_dataset):
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_dataset

    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id=tiny_dataset.repo_id, root=str(tiny_dataset.root)),
                              policy=tiny_config())
    cfg.dataset.image_transforms.enable = True
    with pytest.raises(ValueError, match=r"image_transforms.tfs.affine \(RandomAffine\) is a geometric"):
        make_dataset(cfg)
    cfg.dataset.image_transforms.tfs["affine"].weight = 0.0  # photometric only: fine
    ds = make_dataset(cfg)
    assert ds[5][HEAD].shape == (3, 3, 60, 80)


def test_lerobot_eval_refuses_a_history_fps_override_of_the_checkpoint(tmp_path):
    """--policy.history_fps=20 at lerobot-eval on a 10 Hz checkpoint used to pass the 20 Hz env's rate check without a
    word (the override is what the check compared against); training's meaning of the flag stays (test_training)."""
    from types import SimpleNamespace

    import lerobot.policies.factory as factory
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_temporalflow.configuration_temporalflow import TemporalFlowConfigError

    ckpt = _checkpoint_config(tmp_path / "ckpt")  # history_fps 10
    env = SimpleNamespace(type="temporalflow_toy", fps=20)
    overridden = PreTrainedConfig.from_pretrained(ckpt, cli_overrides=["--history_fps=20"])  # as lerobot-eval passes it
    assert overridden.history_fps == 20
    with pytest.raises(TemporalFlowConfigError, match=(
            rf"history_fps=20 overrides the rate this checkpoint's history was trained at \(10 Hz, {ckpt}/config.json\)"
            r".*Drop --policy.history_fps and run the env at 10 Hz")):
        factory.make_policy(overridden, env_cfg=env)
    with pytest.raises(ValueError, match=r"runs at 20 Hz but this policy's history was trained at 10 Hz"):
        factory.make_policy(PreTrainedConfig.from_pretrained(ckpt), env_cfg=env)
