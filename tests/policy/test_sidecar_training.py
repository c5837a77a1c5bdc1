"""Training reads flow labels from the dataset's sidecar by global frame index (no dataset copy): they join the
dataset's items on the dataset side (the plugin's make_dataset hook, data/training_labels.py), read in the DataLoader
workers, and stale or foreign labels are refused when the dataset is made, before any policy is built."""

import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_temporalflow.constants import flow_key, flow_mask_key
from lerobot_temporalflow.data.attach import FlowLabelDataset
from lerobot_temporalflow.modeling_temporalflow import to_siglip_input
from tests.policy.tiny import HEAD, make_policy_and_processors, tiny_config, training_batch

LABELLED, OTHER = "observation.images.image", "observation.images.wrist"
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def labelled_root(tmp_path_factory):
    from lerobot_temporalflow.data.labelling import label_dataset
    from lerobot_temporalflow.data.synthetic import LIBERO_YAML, make_libero_like_dataset

    root = make_libero_like_dataset(tmp_path_factory.mktemp("side") / "libero_tiny", lengths=(20, 18))
    label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    return root


def _dataset(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/libero_tiny", root=root)


def train_config(root, repo_id="local/libero_tiny", rename_map=None, eval_split=0.0, **policy):
    """What lerobot-train parses: the dataset flags and a tiny temporalflow policy."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    return TrainPipelineConfig(dataset=DatasetConfig(repo_id=repo_id, root=str(root), eval_split=eval_split),
                               policy=tiny_config(**policy), rename_map=rename_map or {})


def make_dataset(cfg):
    """LeRobot's own make_dataset, which the plugin's hook wraps (lerobot-train calls it)."""
    from lerobot.datasets.factory import make_dataset

    return make_dataset(cfg)


@pytest.mark.parametrize("num_workers", [0, 2])
def test_the_hooks_dataset_joins_the_sidecar_rows_of_each_batchs_frames(labelled_root, num_workers):
    """A DataLoader batch of the dataset make_dataset returns carries, for the sampled frames, exactly the sidecar's
    rows at their global indices (values, not just shapes), with and without worker processes (spawned, as
    lerobot-train's default context); the policy trains on it."""
    from lerobot_temporalflow.data.label_store import LabelStore

    cfg = train_config(labelled_root, history_camera=LABELLED)
    ds = make_dataset(cfg)
    assert isinstance(ds, FlowLabelDataset) and ds.intervals == (8, 15)
    indices = [5, 19, 30, 37]
    loader = torch.utils.data.DataLoader(ds, batch_size=4, sampler=indices, num_workers=num_workers,
                                         multiprocessing_context="spawn" if num_workers else None)
    batch = next(iter(loader))
    arrays = LabelStore.open(labelled_root).arrays()
    idx = batch["index"].numpy()
    assert idx.tolist() == indices
    for rho in (8, 15):
        assert np.array_equal(batch[flow_key(rho)].numpy(), arrays[f"flow_{rho}"][idx])
        assert np.array_equal(batch[flow_mask_key(rho)].numpy(), arrays[f"mask_{rho}"][idx].astype(np.float32))
    if num_workers:
        return
    policy, pre, _ = make_policy_and_processors(ds.meta, history_camera=LABELLED)
    loss, info = policy.forward(pre(batch))
    assert torch.isfinite(loss) and info["flow_valid_fraction"] > 0


def test_the_eval_split_joins_the_labels_of_both_splits(labelled_root):
    """--dataset.eval_split > 0: LeRobot's make_train_eval_datasets builds both splits itself; both carry labels,
    and lerobot-train's own name for the function is the hooked one."""
    import lerobot.datasets.factory as dataset_factory
    import lerobot.scripts.lerobot_train as lerobot_train

    assert lerobot_train.make_train_eval_datasets is dataset_factory.make_train_eval_datasets
    train, evaluation = dataset_factory.make_train_eval_datasets(
        train_config(labelled_root, eval_split=0.5, history_camera=LABELLED))
    assert isinstance(train, FlowLabelDataset) and isinstance(evaluation, FlowLabelDataset)
    assert set(train.episodes) | set(evaluation.episodes) == {0, 1} and not set(train.episodes) & set(evaluation.episodes)
    for split in (train, evaluation):
        item = split[0]
        assert torch.equal(item[flow_key(8)], FlowLabelDataset(_dataset(labelled_root)).labels(int(item["index"]))[
            flow_key(8)])


def test_without_a_flow_term_no_labels_are_asked_for(tmp_path):
    """lambda = 0 (and history modes without queries) trains on an unlabelled dataset: make_dataset joins nothing."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tests.policy.tiny import make_dataset as make_tiny

    ds = make_tiny(tmp_path / "nolabels", episodes=1, length=20, with_labels=False)
    for policy in (dict(flow_loss_weight=0.0), dict(history_mode="none")):
        assert type(make_dataset(train_config(ds.root, "local/tiny", **policy))) is LeRobotDataset
    with pytest.raises(ValueError, match=r"flow_loss_weight=1.0 with history_mode='queries' needs temporal-flow labels, "
                                         r"but dataset local/tiny .* has neither 'observation.temporal_flow.8' features "
                                         r"nor a label sidecar. .*--policy.flow_loss_weight=0"):
        make_dataset(train_config(ds.root, "local/tiny"))


def test_stale_sidecar_is_refused_when_the_dataset_is_made(labelled_root, tmp_path):
    import shutil

    from lerobot_temporalflow.data.label_store import StaleLabelsError
    from tests.data.data_fixtures import rewrite_column

    root = tmp_path / "copy"
    shutil.copytree(labelled_root, root)
    rewrite_column(root, "observation.joint_pos", lambda q: q + 0.1)  # the robot moved differently: labels stale
    with pytest.raises(StaleLabelsError, match=rf"stale flow labels: they belong to another dataset, or to the "
                                               rf"dataset at {root} before it changed"):
        make_dataset(train_config(root, history_camera=LABELLED))


def test_history_frames_get_exactly_pi05s_image_preprocessing(tiny_dataset):
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta)
    batch = pre(training_batch(tiny_dataset, policy.config, indices=(20,)))
    current, _ = policy._split_history_camera(batch)
    images, _ = policy._preprocess_images(current)  # pi05's own path for V0
    head = list(policy.config.image_features).index(HEAD)
    assert torch.equal(to_siglip_input(batch[HEAD][:, -1], policy.config.image_resolution), images[head])


@pytest.fixture(scope="module")
def two_camera_root(tmp_path_factory):
    """Cameras [wrist, image]; labels for `image` (the LIBERO embodiment's camera.key): the first camera is not it."""
    from lerobot_temporalflow.data.labelling import label_dataset
    from lerobot_temporalflow.data.synthetic import LIBERO_YAML, make_libero_like_dataset

    root = make_libero_like_dataset(tmp_path_factory.mktemp("cams") / "libero_tiny", lengths=(20, 18),
                                    cameras_before=(OTHER,))
    label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    return root


def test_labels_of_another_camera_are_refused(two_camera_root):
    msg = (rf"the flow labels were made for camera '{LABELLED}' \(embodiment 'libero_panda_agentview', camera.key\), "
           rf"but the policy's history camera is '{OTHER}' .*--policy.history_camera={LABELLED}")
    with pytest.raises(ValueError, match=msg):
        make_dataset(train_config(two_camera_root, history_camera=OTHER))
    with pytest.raises(ValueError, match=msg):  # unset: the first camera, which is not the labelled one
        make_dataset(train_config(two_camera_root, history_camera=None))
    assert isinstance(make_dataset(train_config(two_camera_root, history_camera=LABELLED)), FlowLabelDataset)


def test_label_camera_is_compared_in_the_policys_names(two_camera_root):
    """The sidecar records dataset keys; --rename_map renames them to the policy's (here a swap onto `image`)."""
    rename = {LABELLED: "observation.images.front", OTHER: LABELLED}
    ds = make_dataset(train_config(two_camera_root, rename_map=rename, history_camera="observation.images.front"))
    assert isinstance(ds, FlowLabelDataset)
    with pytest.raises(ValueError, match=rf"made for camera 'observation.images.front' \(dataset key '{LABELLED}', "
                                         rf"renamed by --rename_map; .*history camera is '{LABELLED}' \(dataset key "
                                         rf"'{OTHER}', renamed by --rename_map; "):
        # the policy's `image` is the dataset's wrist camera
        make_dataset(train_config(two_camera_root, rename_map=rename, history_camera=LABELLED))


def test_manifest_without_camera_key_is_refused(labelled_root, tmp_path):
    import json
    import shutil

    from lerobot_temporalflow.data.label_store import StaleLabelsError

    root = tmp_path / "copy"
    shutil.copytree(labelled_root, root)
    p = root / "temporal_flow" / "manifest.json"
    m = json.loads(p.read_text())
    m["embodiment"].pop("camera_key")
    m["embodiment"]["config"].pop("camera_key")
    p.write_text(json.dumps(m))
    with pytest.raises(StaleLabelsError, match=r"manifest.json records no camera \(embodiment.camera_key\)"):
        make_dataset(train_config(root, history_camera=LABELLED))


def test_lerobot_train_refuses_each_label_problem_naming_both_sides(labelled_root, two_camera_root, tmp_path):
    """Through the console script (one interpreter, tests/console_script.py): a stale sidecar names the labels and
    the dataset, a sidecar of another camera names both cameras, no labels names the flag that trains without."""
    import shutil

    from tests.console_script import run_many
    from tests.data.data_fixtures import rewrite_column

    stale = tmp_path / "stale"
    shutil.copytree(labelled_root, stale)
    rewrite_column(stale, "observation.joint_pos", lambda q: q + 0.1)
    unlabelled = tmp_path / "unlabelled"
    shutil.copytree(labelled_root, unlabelled, ignore=shutil.ignore_patterns("temporal_flow"))

    def argv(root, camera):
        return ["--policy.type=temporalflow", "--policy.model_size=tiny", "--dataset.repo_id=local/libero_tiny",
                f"--dataset.root={root}", f"--policy.history_camera={camera}", "--policy.device=cpu",
                "--policy.push_to_hub=false", "--policy.tokenizer_max_length=64", "--steps=1", "--batch_size=2",
                "--num_workers=0", "--env_eval_freq=0", "--trackio.enable=false",
                f"--output_dir={tmp_path / 'out' / root.name}"]

    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled")
    env.pop("PYTHONPATH", None)  # the plugin as LeRobot finds it: an installed distribution
    results = run_many(VENV_BIN / "lerobot-train", [argv(stale, LABELLED), argv(two_camera_root, OTHER),
                                                    argv(unlabelled, LABELLED)], env=env, cwd=tmp_path)
    expected = [f"{stale}/temporal_flow: stale flow labels: they belong to another dataset, or to the dataset at "
                f"{stale} before it changed",
                f"the flow labels were made for camera '{LABELLED}' (embodiment 'libero_panda_agentview', camera.key), "
                f"but the policy's history camera is '{OTHER}'",
                f"has neither 'observation.temporal_flow.8' features nor a label sidecar"]
    for (code, output), text in zip(results, expected, strict=True):
        assert code != 0 and text in output, output[-3000:]
        assert "Creating policy" not in output, output[-3000:]  # refused when the dataset was made


@pytest.mark.slow
def test_labels_copied_into_the_dataset_keep_their_camera_and_it_is_checked(two_camera_root, tmp_path):
    """materialize_flow_labels copies the labels as features and records their camera next to them; training on the
    copy checks it as it checks a sidecar's, and a copy without the record is refused."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.data import materialize_flow_labels
    from lerobot_temporalflow.data.attach import LABEL_PROVENANCE, read_label_provenance
    from lerobot_temporalflow.data.label_store import StaleLabelsError

    out = materialize_flow_labels(_dataset(two_camera_root), tmp_path / "copied", "local/copied")
    assert read_label_provenance(out.root)["camera_key"] == LABELLED
    ds = make_dataset(train_config(out.root, "local/copied", history_camera=LABELLED))
    assert type(ds) is LeRobotDataset and flow_key(8) in ds[30]  # the labels arrive as the dataset's own columns
    with pytest.raises(ValueError, match=rf"{LABEL_PROVENANCE}: the flow labels were made for camera '{LABELLED}' "
                                         rf".*history camera is '{OTHER}'"):
        make_dataset(train_config(out.root, "local/copied", history_camera=OTHER))
    (out.root / LABEL_PROVENANCE).unlink()
    with pytest.raises(StaleLabelsError, match=rf"carries flow labels as features but records no camera for them "
                                               rf"\({LABEL_PROVENANCE} is missing\)"):
        make_dataset(train_config(out.root, "local/copied", history_camera=LABELLED))
