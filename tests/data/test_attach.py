import os
import pickle

import numpy as np
import pytest
import torch
import yaml
from lerobot_temporalflow.data.synthetic import LIBERO_YAML
from data_fixtures import load_dataset, rewrite_column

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


def test_only_the_asked_intervals_join_and_a_missing_one_is_refused(labelled_reference):
    base = load_dataset(labelled_reference[0])
    item = FlowLabelDataset(base, intervals=(8,))[45]
    assert flow_key(8) in item and flow_mask_key(8) in item and flow_key(15) not in item
    with pytest.raises(ValueError, match=r"temporal_flow: labels for intervals \(8, 15\), the policy needs \[4\]"):
        FlowLabelDataset(base, intervals=(8, 4))


class _Probe(FlowLabelDataset):
    """Each item also says which process read it and which process mapped the label files it was read from."""

    def __getitem__(self, idx):
        item = super().__getitem__(idx)
        item["pid"], item["mapped_in"] = torch.tensor(os.getpid()), torch.tensor(self._arrays_pid)
        return item


@pytest.mark.parametrize("num_workers", [0, 2])
def test_dataloader_workers_join_the_sidecar_rows_of_their_frames(labelled_reference, num_workers):
    """The labels a DataLoader batch carries are the sidecar's rows at the batch's global indices, value for value,
    with and without worker processes; each worker maps the files itself (here after the parent mapped them: a forked
    worker inherits the parent's map and must not read through it), and the dataset pickles without them."""
    root, _ = labelled_reference
    ds = _Probe(load_dataset(root))
    ds[0]  # the parent maps the files
    assert ds._arrays is not None and ds._arrays_pid == os.getpid()
    clone = pickle.loads(pickle.dumps(ds))  # what a spawned worker gets (lerobot-train's default context)
    assert clone._arrays is None and clone._arrays_pid is None
    assert len(pickle.dumps(ds)) < 100_000  # no label array travels (flow_15 alone is 78 x 16 x 16 x 2 x 4 bytes)
    indices = [5, 19, 30, 37, 44, 52, 60, 77]
    loader = torch.utils.data.DataLoader(ds, batch_size=2, sampler=indices, num_workers=num_workers,
                                         multiprocessing_context="fork" if num_workers else None)
    arrays = LabelStore.open(root).arrays()
    seen, pids = [], set()
    for batch in loader:
        idx = batch["index"].numpy()
        seen += idx.tolist()
        for r in (8, 15):
            assert np.array_equal(batch[flow_key(r)].numpy(), arrays[f"flow_{r}"][idx])
            assert np.array_equal(batch[flow_mask_key(r)].numpy(), arrays[f"mask_{r}"][idx].astype(np.float32))
        assert torch.equal(batch["pid"], batch["mapped_in"])
        pids |= set(batch["pid"].tolist())
    assert seen == indices
    assert pids == {os.getpid()} if num_workers == 0 else (len(pids) == 2 and os.getpid() not in pids)


def test_an_iterable_dataset_gets_the_labels_of_each_item_it_yields(labelled_reference):
    """As LeRobot's StreamingLeRobotDataset would be wrapped (a stand-in here: an iterable over the dataset's items)."""
    from lerobot_temporalflow.data import FlowLabelIterableDataset

    base = load_dataset(labelled_reference[0])

    class Stream(torch.utils.data.IterableDataset):
        root, meta = base.root, base.meta

        def __iter__(self):
            return (base[i] for i in (3, 40, 41))

    ds = FlowLabelIterableDataset(Stream(), intervals=(15,))
    assert isinstance(ds, torch.utils.data.IterableDataset)
    arrays = LabelStore.open(labelled_reference[0]).arrays()
    items = list(torch.utils.data.DataLoader(ds, batch_size=None))
    assert [int(i["index"]) for i in items] == [3, 40, 41]
    for i in items:
        assert torch.equal(i[flow_key(15)], torch.from_numpy(np.array(arrays["flow_15"][int(i["index"])])))
        assert flow_key(8) not in i
