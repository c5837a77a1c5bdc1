"""Attach the sidecar's labels to a LeRobotDataset's frames by global `index` (memory-mapped, no dataset copy), under
the keys the policy consumes (constants.flow_key / flow_mask_key).

``FlowLabelDataset`` is the one reader of a sidecar's labels: training joins them to its items through it (the
plugin's make_dataset hook, data/training_labels.py), as do the diagnostics and any script that attaches labels."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from lerobot_temporalflow.constants import flow_key, flow_label_features, flow_mask_key
from lerobot_temporalflow.data.label_store import LabelStore, StaleLabelsError, find_label_store

__all__ = ["FlowLabelDataset", "FlowLabelIterableDataset", "StaleLabelsError", "attach_flow_labels",
           "find_label_store", "materialize_flow_labels", "read_label_provenance", "write_label_provenance"]

# Labels copied into a dataset are plain columns: this file next to them says which camera (and embodiment) they were
# computed for, as the sidecar's manifest does, so training can refuse labels of another camera.
LABEL_PROVENANCE = "meta/temporal_flow_labels.json"

class FlowLabelDataset(torch.utils.data.Dataset):
    """A LeRobotDataset whose items also carry observation.temporal_flow.{rho} (16,16,2) float32 and
    observation.temporal_flow.{rho}_mask (16,16) float32 (1.0 = valid), for each rho of ``intervals`` (default: every
    interval of the sidecar). Every other attribute is the dataset's (``meta``, ``episodes``, what LeRobot's
    EpisodeAwareSampler and lerobot-train read), so it stands where the LeRobotDataset stood.

    The label files are memory-mapped on first use in each process: a DataLoader worker (forked or spawned) maps them
    itself, and pickling the dataset carries no map or file handle."""

    def __init__(self, dataset, store: LabelStore | None = None, embodiment=None, check: bool = True,
                 intervals: tuple[int, ...] | None = None):
        self.dataset = dataset
        root = Path(dataset.root)
        self.store = store or find_label_store(root)
        if self.store is None:
            raise FileNotFoundError(
                f"dataset {getattr(dataset, 'repo_id', root)} at {root} has no flow-label sidecar "
                f"({root}/temporal_flow/manifest.json); run `lerobot-temporalflow-label {root} <embodiment.yaml>`"
            )
        if check:
            ehash = None
            if embodiment is not None:
                from lerobot_temporalflow.data.embodiment import Embodiment
                from lerobot_temporalflow.data.scenes import load_embodiment

                emb = embodiment if isinstance(embodiment, Embodiment) else load_embodiment(embodiment)
                ehash = emb.hash()
            self.store.check_fresh(root, ehash)  # refuses labels of another dataset, or of this one before it changed
        self.intervals = self.store.intervals if intervals is None else tuple(intervals)
        missing = [rho for rho in self.intervals if rho not in self.store.intervals]
        if missing:
            raise ValueError(f"{self.store.dir}: labels for intervals {self.store.intervals}, the policy needs {missing}")
        n = getattr(dataset.meta, "total_frames", None)
        if n is not None and n != self.store.num_frames:
            raise StaleLabelsError(f"{self.store.dir}: labels for {self.store.num_frames} frames, dataset has {n}")
        self.label_features = flow_label_features(self.intervals)
        self._arrays = None  # mapped lazily, in the process that reads (see labels)
        self._arrays_pid = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_arrays"] = state["_arrays_pid"] = None
        return state

    def __getattr__(self, name):
        if name.startswith("__") or name in ("dataset", "store", "_arrays", "_arrays_pid"):
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def __len__(self):
        return len(self.dataset)

    def _label_arrays(self) -> dict[str, np.ndarray]:
        # A forked worker inherits the parent's attributes, a spawned one unpickles them without the maps: either
        # way a process maps the files once, itself.
        if self._arrays is None or self._arrays_pid != os.getpid():
            self._arrays, self._arrays_pid = self.store.arrays(mmap=True), os.getpid()
        return self._arrays

    def labels(self, index: int) -> dict[str, torch.Tensor]:
        """The labels of the frame whose global `index` is ``index``."""
        a = self._label_arrays()
        out = {}
        for r in self.intervals:
            out[flow_key(r)] = torch.from_numpy(np.array(a[f"flow_{r}"][index], dtype=np.float32))
            out[flow_mask_key(r)] = torch.from_numpy(a[f"mask_{r}"][index].astype(np.float32))
        return out

    def join(self, item: dict) -> dict:
        """``item`` (a dataset item) with the labels of its own frame, looked up by its global `index`."""
        if "index" not in item:
            raise KeyError(f"flow labels are looked up by the item's global 'index', which {self.dataset!r}'s items "
                           f"lack (keys: {sorted(item)})")
        item.update(self.labels(int(item["index"])))
        return item

    def __getitem__(self, idx):
        return self.join(self.dataset[idx])

    def __repr__(self):
        return f"{type(self).__name__}(intervals={self.intervals}, dataset={self.dataset!r})"


class FlowLabelIterableDataset(FlowLabelDataset, torch.utils.data.IterableDataset):
    """FlowLabelDataset of an iterable dataset (LeRobot's StreamingLeRobotDataset): each item it yields carries its
    frame's labels. The wrapped dataset still shards itself per DataLoader worker (its own __iter__ runs there)."""

    def __iter__(self):
        for item in self.dataset:
            yield self.join(item)


def attach_flow_labels(dataset, embodiment=None) -> FlowLabelDataset:
    """Wrap a LeRobotDataset with its sidecar labels; raises FileNotFoundError if it has none, StaleLabelsError if
    the dataset (or the given embodiment) changed since labelling."""
    return FlowLabelDataset(dataset, embodiment=embodiment)


def materialize_flow_labels(dataset, output_dir, repo_id: str | None = None):
    """Write the labels into a new dataset as ordinary features with LeRobot's `add_features` (copies the dataset,
    videos included; stats for the new keys are not computed, so the normalizer leaves them untouched)."""
    from lerobot.datasets.dataset_tools import add_features

    wrapped = dataset if isinstance(dataset, FlowLabelDataset) else FlowLabelDataset(dataset)
    arrays = wrapped.store.arrays(mmap=True)
    feats = {}
    for r in wrapped.intervals:
        spec = wrapped.label_features
        feats[flow_key(r)] = (np.asarray(arrays[f"flow_{r}"], dtype=np.float32), dict(spec[flow_key(r)]))
        feats[flow_mask_key(r)] = (np.asarray(arrays[f"mask_{r}"], dtype=np.float32), dict(spec[flow_mask_key(r)]))
    out = add_features(wrapped.dataset, feats, output_dir=output_dir, repo_id=repo_id)
    write_label_provenance(out.root, wrapped.store.camera_key, wrapped.store.embodiment_name, wrapped.intervals,
                           source=str(wrapped.store.dir))
    return out


def write_label_provenance(root, camera_key: str, embodiment: str | None, intervals, source: str | None = None):
    """Record, in a dataset that carries flow labels as features, the camera they were computed for."""
    if not camera_key:
        raise ValueError(f"labels for {root} need the camera they were computed for (embodiment camera.key)")
    path = Path(root) / LABEL_PROVENANCE
    path.write_text(json.dumps({"camera_key": camera_key, "embodiment": embodiment,
                                "intervals": [int(r) for r in intervals], "source": source}, indent=1))
    return path


def read_label_provenance(root) -> dict | None:
    """The record write_label_provenance left in a dataset, or None."""
    path = Path(root) / LABEL_PROVENANCE
    return json.loads(path.read_text()) if path.is_file() else None
