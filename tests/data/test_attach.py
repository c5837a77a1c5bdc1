import pickle

import numpy as np
import pytest
import torch
import yaml
from data_fixtures import LIBERO_YAML, load_dataset, rewrite_column

from lerobot_temporalflow.constants import flow_key, flow_mask_key
from lerobot_temporalflow.data import (
    FlowLabelDataset,
    StaleLabelsError,
    attach_flow_labels,
    find_label_store,
    materialize_flow_labels,
)
from lerobot_temporalflow.data.label_store import LabelStore
from lerobot_temporalflow.data.labelling import label_dataset


def test_items_carry_labels_by_global_index(labelled_reference):
    root, _ = labelled_reference
    ds = attach_flow_labels(load_dataset(root))
    arr = LabelStore.open(root).arrays()
    for i in (0, 7, 8, 29, 30, 45, 77):
        item = ds[i]
        assert int(item["index"]) == i
        for r in (8, 15):
            f, m = item[flow_key(r)], item[flow_mask_key(r)]
            assert f.shape == (16, 16, 2) and f.dtype == torch.float32
            assert m.shape == (16, 16) and m.dtype == torch.float32
            assert torch.equal(f, torch.from_numpy(np.array(arr[f"flow_{r}"][i])))
            assert torch.equal(m, torch.from_numpy(arr[f"mask_{r}"][i].astype(np.float32)))
    assert ds[7][flow_mask_key(8)].sum() == 0 and ds[45][flow_mask_key(8)].sum() > 0


def test_wrapper_delegates_to_the_dataset(labelled_reference):
    base = load_dataset(labelled_reference[0])
    ds = FlowLabelDataset(base)
    assert ds.num_frames == base.num_frames == 78 and ds.num_episodes == 3 and ds.fps == 10
    assert ds.meta is base.meta and ds.features == base.features and len(ds) == len(base)
    clone = pickle.loads(pickle.dumps(ds))  # DataLoader workers (spawn) re-open the memory maps themselves
    assert torch.equal(clone[50][flow_key(15)], ds[50][flow_key(15)])
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch[flow_key(8)].shape == (4, 16, 16, 2) and batch[flow_mask_key(8)].shape == (4, 16, 16)


def test_labels_follow_history_items(labelled_reference):
    """With delta_timestamps (the policy's t-15, t-8, t), labels are those of the item's own frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    base = LeRobotDataset("local/libero_tiny", root=labelled_reference[0],
                          delta_timestamps={"observation.state": [-1.5, -0.8, 0.0]})
    item = attach_flow_labels(base)[40]
    assert item["observation.state"].shape == (3, 8)
    assert torch.equal(item[flow_key(8)], attach_flow_labels(load_dataset(labelled_reference[0]))[40][flow_key(8)])


def test_no_sidecar_is_a_clear_error(dataset_copy):
    assert find_label_store(dataset_copy) is None
    with pytest.raises(FileNotFoundError, match=r"has no flow-label sidecar .*lerobot-temporalflow-label"):
        attach_flow_labels(load_dataset(dataset_copy))


def test_stale_labels_are_refused(dataset_copy, tmp_path):
    label_dataset(dataset_copy, LIBERO_YAML, num_workers=1, progress=False)
    attach_flow_labels(load_dataset(dataset_copy), embodiment=LIBERO_YAML)  # fresh: fine
    raw = yaml.safe_load(LIBERO_YAML.read_text())
    raw["camera"]["fovy_deg"] = 46.0
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(raw))
    with pytest.raises(StaleLabelsError, match=r"stale flow labels: labelled with embodiment 'libero_panda_agentview'"):
        attach_flow_labels(load_dataset(dataset_copy), embodiment=other)

    def nudge(c):
        c[3, 0] += 0.01
        return c

    rewrite_column(dataset_copy, "observation.joint_pos", nudge)
    with pytest.raises(StaleLabelsError, match=r"belong to another dataset, or to the dataset at .* before it changed"):
        attach_flow_labels(load_dataset(dataset_copy))


@pytest.mark.slow
def test_materialize_with_add_features(labelled_reference, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = materialize_flow_labels(load_dataset(labelled_reference[0]), tmp_path / "with_labels", "local/with_labels")
    ds = LeRobotDataset("local/with_labels", root=out.root)
    item = ds[45]
    ref = attach_flow_labels(load_dataset(labelled_reference[0]))[45]
    assert torch.equal(item[flow_key(8)], ref[flow_key(8)])
    assert torch.equal(item[flow_mask_key(15)], ref[flow_mask_key(15)])
