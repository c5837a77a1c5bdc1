"""Training reads flow labels from the dataset's sidecar by global frame index (no dataset copy), and refuses
stale ones at start-up."""

import numpy as np
import pytest
import torch

from lerobot_temporalflow.modeling_temporalflow import SidecarLabels, to_siglip_input
from tests.policy.tiny import HEAD, make_policy_and_processors, training_batch


@pytest.fixture(scope="module")
def labelled_root(tmp_path_factory):
    from lerobot_temporalflow.data.labelling import label_dataset
    from tests.data.data_fixtures import LIBERO_YAML, make_libero_like_dataset

    root = make_libero_like_dataset(tmp_path_factory.mktemp("side") / "libero_tiny", lengths=(20, 18))
    label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    return root


def _dataset(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/libero_tiny", root=root)


def test_training_reads_sidecar_labels_by_index(labelled_root):
    from lerobot_temporalflow.data.label_store import LabelStore

    ds = _dataset(labelled_root)
    policy, pre, _ = make_policy_and_processors(ds.meta, history_camera="observation.images.image")
    assert isinstance(policy.label_lookup, SidecarLabels)
    batch = pre(training_batch(ds, policy.config, indices=(5, 19, 30, 37)))
    assert "observation.temporal_flow.8" not in batch
    arrays = LabelStore.open(labelled_root).arrays()
    for rho in (8, 15):
        flow, mask = policy.label_lookup(batch["index"], rho)
        idx = batch["index"].numpy()
        assert np.array_equal(flow.numpy(), arrays[f"flow_{rho}"][idx])
        assert np.array_equal(mask.numpy(), arrays[f"mask_{rho}"][idx].astype(np.float32))
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and info["flow_valid_fraction"] > 0


def test_stale_sidecar_is_refused_at_startup(labelled_root, tmp_path):
    import shutil

    from tests.data.data_fixtures import rewrite_column

    root = tmp_path / "copy"
    shutil.copytree(labelled_root, root)
    rewrite_column(root, "observation.joint_pos", lambda q: q + 0.1)  # the robot moved differently: labels stale
    with pytest.raises(Exception, match="stale flow labels"):
        make_policy_and_processors(_dataset(root).meta, history_camera="observation.images.image")


def test_history_frames_get_exactly_pi05s_image_preprocessing(tiny_dataset):
    policy, pre, _ = make_policy_and_processors(tiny_dataset.meta)
    batch = pre(training_batch(tiny_dataset, policy.config, indices=(20,)))
    current, _ = policy._split_history_camera(batch)
    images, _ = policy._preprocess_images(current)  # pi05's own path for V0
    head = list(policy.config.image_features).index(HEAD)
    assert torch.equal(to_siglip_input(batch[HEAD][:, -1], policy.config.image_resolution), images[head])


LABELLED, OTHER = "observation.images.image", "observation.images.wrist"


@pytest.fixture(scope="module")
def two_camera_root(tmp_path_factory):
    """Cameras [wrist, image]; labels for `image` (the LIBERO embodiment's camera.key): the first camera is not it."""
    from lerobot_temporalflow.data.labelling import label_dataset
    from tests.data.data_fixtures import LIBERO_YAML, make_libero_like_dataset

    root = make_libero_like_dataset(tmp_path_factory.mktemp("cams") / "libero_tiny", lengths=(20, 18),
                                    cameras_before=(OTHER,))
    label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    return root


def test_labels_of_another_camera_are_refused(two_camera_root):
    meta = _dataset(two_camera_root).meta
    msg = (rf"the flow labels were made for camera '{LABELLED}' \(embodiment 'libero_panda_agentview', camera.key\), "
           rf"but the policy's history camera is '{OTHER}' .*--policy.history_camera={LABELLED}")
    with pytest.raises(ValueError, match=msg):
        make_policy_and_processors(meta, history_camera=OTHER)
    with pytest.raises(ValueError, match=msg):  # unset: the first camera, which is not the labelled one
        make_policy_and_processors(meta, history_camera=None)
    policy, _, _ = make_policy_and_processors(meta, history_camera=LABELLED)
    assert isinstance(policy.label_lookup, SidecarLabels)


def test_label_camera_is_compared_in_the_policys_names(two_camera_root):
    """The sidecar records dataset keys; --rename_map renames them to the policy's (here a swap onto `image`)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_policy

    from tests.policy.tiny import tiny_config

    meta = _dataset(two_camera_root).meta
    rename = {LABELLED: "observation.images.front", OTHER: LABELLED}
    cfg = tiny_config(history_camera="observation.images.front")
    resolve_delta_timestamps(cfg, meta, rename)
    assert isinstance(make_policy(cfg, ds_meta=meta, rename_map=rename).label_lookup, SidecarLabels)
    cfg = tiny_config(history_camera=LABELLED)  # the policy's `image` is the dataset's wrist camera
    with pytest.raises(ValueError, match=rf"made for camera 'observation.images.front' \(dataset key '{LABELLED}', "
                                         rf"renamed by --rename_map; .*history camera is '{LABELLED}' \(dataset key "
                                         rf"'{OTHER}', renamed by --rename_map; "):
        make_policy(cfg, ds_meta=meta, rename_map=rename)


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
        make_policy_and_processors(_dataset(root).meta, history_camera=LABELLED)


@pytest.mark.slow
def test_labels_copied_into_the_dataset_keep_their_camera_and_it_is_checked(two_camera_root, tmp_path):
    """materialize_flow_labels copies the labels as features and records their camera next to them; training on the
    copy checks it as it checks a sidecar's, and a copy without the record is refused."""
    from lerobot_temporalflow.data import materialize_flow_labels
    from lerobot_temporalflow.data.attach import LABEL_PROVENANCE, read_label_provenance
    from lerobot_temporalflow.data.label_store import StaleLabelsError

    out = materialize_flow_labels(_dataset(two_camera_root), tmp_path / "copied", "local/copied")
    assert read_label_provenance(out.root)["camera_key"] == LABELLED
    meta = _dataset(out.root).meta
    policy, _, _ = make_policy_and_processors(meta, history_camera=LABELLED)
    assert policy.label_lookup is None  # the labels arrive in the batch
    with pytest.raises(ValueError, match=rf"{LABEL_PROVENANCE}: the flow labels were made for camera '{LABELLED}' "
                                         rf".*history camera is '{OTHER}'"):
        make_policy_and_processors(meta, history_camera=OTHER)
    (out.root / LABEL_PROVENANCE).unlink()
    with pytest.raises(StaleLabelsError, match=rf"carries flow labels as features but records no camera for them "
                                               rf"\({LABEL_PROVENANCE} is missing\)"):
        make_policy_and_processors(_dataset(out.root).meta, history_camera=LABELLED)
