"""lerobot-temporalflow-diagnose (issue 12): matched history perturbations, flow EPE and the picture, on the tiny
preset; the pieces' maths exactly, the whole through the console script."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_temporalflow.diagnostics import (
    CONDITIONS,
    diagnose,
    evaluate_batch,
    flow_epe,
    history_keys,
    matched_noise_time,
    paired_relative_change,
    perturb_history,
    pick_frames,
)
from tests.policy.tiny import HEAD, make_policy_and_processors, training_batch

VENV_BIN = Path(sys.executable).parent


def _save(policy, pre, post, path):
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def checkpoints(tiny_dataset, tmp_path_factory):
    """Untrained tiny checkpoints of three history modes (same seed): the diagnostics' maths does not need training."""
    root = tmp_path_factory.mktemp("ckpt")
    out = {}
    for mode in ("queries", "multi_frame", "none"):
        policy, pre, post = make_policy_and_processors(tiny_dataset.meta, history_mode=mode)
        out[mode] = _save(policy, pre, post, root / mode)
    return out


def test_flow_epe_of_zero_flow_is_the_mean_label_magnitude_on_valid_patches():
    target = torch.tensor([[[3.0, 4.0], [6.0, 8.0], [100.0, 0.0]]]) / 224  # (1, 3, 2): 5 px, 10 px, masked
    mask = torch.tensor([[1.0, 1.0, 0.0]])
    epe, n = flow_epe(torch.zeros_like(target), target, mask)
    assert n.tolist() == [2.0]
    assert epe.item() == pytest.approx(7.5, rel=1e-6)  # (5 + 10) / 2, the masked patch left out
    assert flow_epe(target, target, mask)[0].item() == 0.0
    assert torch.isnan(flow_epe(target, target, torch.zeros_like(mask))[0]).all()  # no valid patch: no verdict


def test_paired_relative_change_is_the_mean_difference_over_the_reference_mean():
    ref, val = np.array([1.0, 2.0, 3.0]), np.array([1.5, 2.0, 4.0])
    r = paired_relative_change(val, ref)
    assert r["rel"] == pytest.approx(0.5 / 2.0)
    assert r["ci95"] == pytest.approx(1.959964 * np.std(val - ref, ddof=1) / np.sqrt(3) / 2.0)


def test_perturbations_change_only_the_past_frames(tiny_dataset):
    from tests.policy.tiny import tiny_config

    cfg = tiny_config()
    raw = training_batch(tiny_dataset, cfg, indices=(20, 22))
    partner = training_batch(tiny_dataset, cfg, indices=(44, 46))
    keys = history_keys(raw, tiny_dataset.meta.camera_keys)
    assert keys == [HEAD]
    f = raw[HEAD]  # (B, 3, C, H, W): t-15, t-8, t
    removed = perturb_history(raw, "removed", keys)
    assert torch.equal(removed[HEAD][:, 0], f[:, 2]) and torch.equal(removed[HEAD][:, 1], f[:, 2])
    assert removed[f"{HEAD}_is_pad"].tolist() == [[True, True, False]] * 2
    swapped = perturb_history(raw, "swapped", keys)
    assert torch.equal(swapped[HEAD][:, 0], f[:, 1]) and torch.equal(swapped[HEAD][:, 1], f[:, 0])
    other = perturb_history(raw, "other_episode", keys, partner)
    assert torch.equal(other[HEAD][:, :2], partner[HEAD][:, :2]) and not torch.equal(other[HEAD][:, :2], f[:, :2])
    for b in (removed, swapped, other):
        assert torch.equal(b[HEAD][:, 2], f[:, 2])
        assert all(torch.equal(b[k], raw[k]) for k in raw if k not in (HEAD, f"{HEAD}_is_pad") and
                   isinstance(raw[k], torch.Tensor))
    assert torch.equal(raw[HEAD], f)  # the input batch is not modified


def test_frames_have_full_history_and_partners_at_the_same_phase(tiny_dataset):
    frames = pick_frames(tiny_dataset, 15, 100)
    fi = tiny_dataset.hf_dataset["frame_index"]
    ep = tiny_dataset.hf_dataset["episode_index"]
    assert len(frames.index) == 2 * (24 - 15)
    for i, j in zip(frames.index, frames.partner, strict=True):
        assert int(fi[i]) >= 15 and int(fi[j]) >= 15
        assert int(ep[i]) != int(ep[j]) and int(fi[j]) == int(fi[i])  # equal lengths: same phase = same frame


def test_matched_conditions_give_equal_losses_and_swap_changes_the_queries_loss(checkpoints, tiny_dataset):
    from lerobot_temporalflow.diagnostics import load

    policy, pre, ds, _, _ = load(checkpoints["queries"], tiny_dataset.root)
    idx = [20, 22, 44]
    raw = torch.utils.data.default_collate([ds[i] for i in idx])
    # At random init the actions read the two queries among ~350 prefix tokens, so the order of two near-identical
    # frames (a small square that moved) shifts the loss by ~1 ulp; a t-15 frame of noise makes the order matter
    # well above rounding (measured: ~1e-5 relative).
    raw[HEAD][:, 0] = torch.rand(raw[HEAD][:, 0].shape, generator=torch.Generator().manual_seed(0))
    keys = history_keys(raw, ds.meta.camera_keys)
    noise, time = matched_noise_time(policy.model, idx, 0, (16, policy.config.max_action_dim), "cpu")
    noise2, _ = matched_noise_time(policy.model, idx[:1], 0, (16, policy.config.max_action_dim), "cpu")
    assert torch.equal(noise[:1], noise2)  # a frame's draw does not depend on its batch
    correct = [evaluate_batch(policy, pre(dict(raw)), noise, time) for _ in range(2)]
    assert torch.equal(correct[0][0], correct[1][0])
    swapped = evaluate_batch(policy, pre(dict(perturb_history(raw, "swapped", keys))), noise, time)
    removed = evaluate_batch(policy, pre(dict(perturb_history(raw, "removed", keys))), noise, time)
    # the model saw the two frames' encodings in the other order
    assert torch.equal(swapped[2].features, correct[0][2].features.flip(1))
    assert ((swapped[0] - correct[0][0]).abs() > 1e-6).all() and ((removed[0] - correct[0][0]).abs() > 1e-6).all()


def test_removal_changes_nothing_for_pi05(checkpoints, tiny_dataset):
    from lerobot_temporalflow.diagnostics import load
    from tests.policy.tiny import tiny_config

    report = diagnose(checkpoints["none"], tiny_dataset.root, max_frames=6, batch_size=3, pictures=0)
    assert list(report["loss"]) == ["correct"] and report["flow"] == {}  # pi05 has no history to perturb
    # The perturbations touch nothing pi05 reads: a history batch, perturbed, then cut to pi05's current frame
    # gives bit-equal losses to the unperturbed one.
    policy, pre, _, _, _ = load(checkpoints["none"], tiny_dataset.root)
    idx = (20, 44)
    raw = training_batch(tiny_dataset, tiny_config(), indices=idx)
    partner = training_batch(tiny_dataset, tiny_config(), indices=(44, 20))
    noise, time = matched_noise_time(policy.model, list(idx), 0, (16, policy.config.max_action_dim), "cpu")

    def pi05_loss(batch):
        current = {k: v for k, v in batch.items() if k != f"{HEAD}_is_pad"} | {HEAD: batch[HEAD][:, -1]}
        return evaluate_batch(policy, pre(current), noise, time)[0]

    correct = pi05_loss(raw)
    for c in ("removed", "swapped", "other_episode"):
        assert torch.equal(pi05_loss(perturb_history(raw, c, [HEAD], partner)), correct), c


def test_conditions_follow_the_history_mode():
    from lerobot_temporalflow.diagnostics import conditions_for
    from tests.policy.tiny import tiny_config

    assert conditions_for(tiny_config(history_mode="none")) == ("correct",)
    assert conditions_for(tiny_config(history_mode="q8_only")) == ("correct", "removed", "other_episode")
    assert conditions_for(tiny_config(history_mode="q15_only")) == CONDITIONS
    assert conditions_for(tiny_config(history_mode="mem", use_visual_memory=True, memory_frames=3,
                                      memory_stride=8, memory_temporal_attention_every=1)) == CONDITIONS


def test_diagnose_reports_conditions_epe_and_picture(checkpoints, tiny_dataset, tmp_path):
    report = diagnose(checkpoints["queries"], tiny_dataset.root, out_dir=tmp_path, max_frames=6, batch_size=3,
                      pictures=2)
    assert list(report["loss"]) == ["correct", "removed", "swapped", "other_episode"]
    assert all(r["n"] == 6 and np.isfinite(r["mean"]) for r in report["loss"].values())
    assert report["loss"]["swapped"]["relative_change"]["rel"] != 0.0
    for rho in (8, 15):
        f = report["flow"][rho]
        assert f["valid_frames"] > 0 and f["epe_px"]["mean"] > 0
        # the synthetic labels are |flow| <= 0.02*sqrt(2)*rho/8 in the 224 unit: zero flow's EPE is below that
        assert 0 < f["zero_flow_epe_px"]["mean"] <= 0.02 * np.sqrt(2) * rho / 8 * 224
    assert json.loads((tmp_path / "diagnostics.json").read_text())["history_mode"] == "queries"
    import cv2

    pic = cv2.imread(str(tmp_path / "flow_fields.png"))
    assert pic.shape == (28 + 2 * 448, 4 * 448, 3)  # title band + 2 frames x [label|pred] for t-8 and t-15


def test_multi_frame_has_no_flow_section(checkpoints, tiny_dataset):
    report = diagnose(checkpoints["multi_frame"], tiny_dataset.root, max_frames=3, batch_size=3, pictures=0)
    assert list(report["loss"]) == ["correct", "removed", "swapped", "other_episode"] and report["flow"] == {}


def _env():
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)
    return env


def test_console_script_prints_the_table_and_writes_json(checkpoints, tiny_dataset, tmp_path):
    cmd = [str(VENV_BIN / "lerobot-temporalflow-diagnose"), "--checkpoint", str(checkpoints["queries"]),
           "--dataset-root", str(tiny_dataset.root), "--out", str(tmp_path), "--max-frames", "3", "--batch-size", "3",
           "--pictures", "1"]
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, cwd="/", timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "| swapped |" in res.stdout and "| 8 |" in res.stdout and "EPE px" in res.stdout
    assert (tmp_path / "diagnostics.json").is_file() and (tmp_path / "flow_fields.png").is_file()


def test_a_bad_checkpoint_is_one_line_naming_it(tiny_dataset, tmp_path, capsys):
    from lerobot_temporalflow.diagnostics import main

    assert main(["--checkpoint", str(tmp_path / "nope"), "--dataset-root", str(tiny_dataset.root)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"lerobot-temporalflow-diagnose: --checkpoint {tmp_path / 'nope'}: no config.json (expected a "
                   "pretrained_model directory)"]


@pytest.fixture(scope="module")
def sidecar_checkpoint(tmp_path_factory):
    """A LIBERO-like dataset labelled into a sidecar (tests/data/data_fixtures.py) and an untrained tiny checkpoint
    for it, as in tests/policy/test_sidecar_training.py."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.data.labelling import label_dataset
    from lerobot_temporalflow.data.synthetic import LIBERO_YAML, make_libero_like_dataset

    base = tmp_path_factory.mktemp("diag_side")
    root = make_libero_like_dataset(base / "libero_tiny", lengths=(20, 18))
    label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    meta = LeRobotDataset("local/libero_tiny", root=root).meta
    policy, pre, post = make_policy_and_processors(meta, history_camera="observation.images.image")
    return root, _save(policy, pre, post, base / "ckpt")


def _diagnose_cli(*args):
    return subprocess.run([str(VENV_BIN / "lerobot-temporalflow-diagnose"), *map(str, args)], env=_env(),
                          capture_output=True, text=True, cwd="/", timeout=600)


def _copy(root, to):
    import shutil

    shutil.copytree(root, to)
    return to


def test_console_script_stale_sidecar_is_one_line_and_status_2(sidecar_checkpoint, tmp_path):
    from tests.data.data_fixtures import rewrite_column

    root, ckpt = sidecar_checkpoint
    root = _copy(root, tmp_path / "libero_tiny")
    rewrite_column(root, "observation.joint_pos", lambda q: q + 0.1)  # the robot moved differently: labels stale
    res = _diagnose_cli("--checkpoint", ckpt, "--dataset-root", root, "--max-frames", "2", "--pictures", "0")
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-3000:]
    line = [ln for ln in res.stderr.splitlines() if ln.startswith("lerobot-temporalflow-diagnose: ")]
    assert len(line) == 1 and "stale flow labels: they belong to another dataset, or to the dataset at " in line[0]
    assert str(root) in line[0], res.stderr


def test_console_script_refuses_zero_max_frames_up_front(sidecar_checkpoint, tmp_path):
    root, ckpt = sidecar_checkpoint
    res = _diagnose_cli("--checkpoint", ckpt, "--dataset-root", root, "--max-frames", "0", "--out", tmp_path / "o")
    assert res.returncode == 2, res.stderr[-3000:]
    assert res.stderr.strip() == "lerobot-temporalflow-diagnose: --max-frames 0: must be >= 1", res.stderr[-3000:]
    assert not (tmp_path / "o").exists()


def test_console_script_says_the_flow_section_was_skipped_without_labels(sidecar_checkpoint, tmp_path):
    import shutil

    root, ckpt = sidecar_checkpoint
    root = _copy(root, tmp_path / "libero_tiny")
    shutil.rmtree(root / "temporal_flow")
    res = _diagnose_cli("--checkpoint", ckpt, "--dataset-root", root, "--max-frames", "2", "--batch-size", "2",
                        "--pictures", "0", "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr[-3000:]
    why = (f"no flow labels found for the checkpoint's queries (8, 15) at {root} (neither label features nor a label "
           "sidecar)")
    assert [ln for ln in res.stdout.splitlines() if "skipped" in ln] == [f"flow section skipped: {why}"], res.stdout
    report = json.loads((tmp_path / "o" / "diagnostics.json").read_text())
    assert report["flow"] == {"skipped": why} and list(report["loss"]) == ["correct", "removed", "swapped",
                                                                           "other_episode"]


# One line and status 2 where diagnose used to print a table of the wrong thing or a traceback (issue 30 §3-4) ------
def _diagnose_lines(capsys, ckpt, root):
    from lerobot_temporalflow.diagnostics import main

    code = main(["--checkpoint", str(ckpt), "--dataset-root", str(root), "--max-frames", "2", "--pictures", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    return code, [ln for ln in err if ln.startswith("lerobot-temporalflow-diagnose: ")]


def test_copied_labels_of_another_camera_are_refused_as_in_training(checkpoints, tiny_dataset, tmp_path, capsys):
    """The tiny dataset carries its labels as features; its provenance file now names the wrist camera. Training
    refused this dataset; diagnose printed a full end-point-error table."""
    from lerobot_temporalflow.data.attach import LABEL_PROVENANCE
    from tests.policy.tiny import WRIST

    root = _copy(tiny_dataset.root, tmp_path / "tiny")
    record = root / LABEL_PROVENANCE
    record.write_text(json.dumps({**json.loads(record.read_text()), "camera_key": WRIST}))
    code, lines = _diagnose_lines(capsys, checkpoints["queries"], root)
    assert code == 2 and len(lines) == 1, lines
    assert f"the flow labels were made for camera {WRIST!r}" in lines[0] and f"history camera is {HEAD!r}" in lines[0]


def test_a_dataset_of_another_state_size_names_both(checkpoints, tmp_path, capsys):
    from tests.policy.tiny import STATE_DIM, make_dataset

    root = tmp_path / "wider"
    make_dataset(root, episodes=2, length=18, state_dim=STATE_DIM + 2)
    code, lines = _diagnose_lines(capsys, checkpoints["queries"], root)
    assert code == 2 and len(lines) == 1, lines
    assert lines[0] == (f"lerobot-temporalflow-diagnose: --dataset-root {root}: 'observation.state' has shape "
                        f"({STATE_DIM + 2},) (meta/info.json) but checkpoint {checkpoints['queries']} was trained with "
                        f"({STATE_DIM},) (config.json): diagnose needs a dataset of the checkpoint's robot")


def test_a_dataset_without_fps_is_one_line(checkpoints, tiny_dataset, tmp_path, capsys):
    root = _copy(tiny_dataset.root, tmp_path / "tiny")
    info = json.loads((root / "meta" / "info.json").read_text())
    del info["fps"]
    (root / "meta" / "info.json").write_text(json.dumps(info))
    code, lines = _diagnose_lines(capsys, checkpoints["queries"], root)
    assert code == 2 and lines == [f"lerobot-temporalflow-diagnose: --dataset-root {root}: meta/info.json has "
                                   "fps=None, expected the dataset's frame rate in Hz (a positive number, as LeRobot "
                                   "writes it)"], lines


def test_a_sidecar_copied_from_another_dataset_says_so(sidecar_checkpoint, checkpoints, tmp_path, capsys):
    """The LIBERO-like dataset's sidecar (camera observation.images.image) copied into an unlabelled tiny dataset
    (cameras head and wrist): the hint used to be --policy.history_camera=observation.images.image."""
    import shutil

    from tests.policy.tiny import make_dataset

    libero_root, _ = sidecar_checkpoint
    root = tmp_path / "unlabelled"
    make_dataset(root, episodes=2, length=18, with_labels=False)
    shutil.copytree(libero_root / "temporal_flow", root / "temporal_flow")
    code, lines = _diagnose_lines(capsys, checkpoints["queries"], root)
    assert code == 2 and len(lines) == 1, lines
    assert "stale flow labels: they belong to another dataset" in lines[0] and "dataset_fingerprint" in lines[0]
    assert "history_camera" not in lines[0] and f"lerobot-temporalflow-label {root} " in lines[0]



def test_the_diagnostics_dataset_is_trainings_the_history_camera_alone_at_its_offsets(checkpoints, tiny_dataset,
                                                                                      monkeypatch):
    """load() reads items as lerobot-train's hooked dataset does (dataset_hooks.training_delta_timestamps), also in a
    process where the plugin's hooks are not installed (the runner's measure subprocess): the history camera at
    [-15, -8, 0], every other camera its current frame only (no frame decoded that training never sees); pi05 every
    camera at its current frame."""
    import lerobot.datasets.factory as factory

    from lerobot_temporalflow.diagnostics import load
    from tests.policy.tiny import WRIST

    # LeRobot's own resolver, as a process without the hooks has it (functools.wraps keeps it as __wrapped__)
    original = getattr(factory.resolve_delta_timestamps, "__wrapped__", factory.resolve_delta_timestamps)
    monkeypatch.setattr(factory, "resolve_delta_timestamps", original)

    current = tiny_dataset[30]
    for mode in ("queries", "none"):
        _, _, ds, _, _ = load(checkpoints[mode], tiny_dataset.root)
        item = ds[30]
        assert item[WRIST].shape == current[WRIST].shape and item[WRIST].ndim == 3, mode  # (C, H, W)
        if mode == "queries":
            assert item[HEAD].shape == (3, *current[HEAD].shape)  # (T=3, C, H, W): t-15, t-8, t
            assert torch.equal(item[HEAD][-1], current[HEAD])
        else:
            assert item[HEAD].shape == current[HEAD].shape, mode
