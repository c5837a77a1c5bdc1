"""The flow labels a TemporalFlowConfig trains on, joined to the dataset's items (the policy reads only
``batch[flow_key(rho)]`` and ``batch[flow_mask_key(rho)]``).

``join_training_labels`` is what the plugin's ``make_dataset`` hook (dataset_hooks.py, around
lerobot.datasets.factory.make_dataset and make_train_eval_datasets) applies to the dataset lerobot-train trains on,
so the labels are read in the DataLoader workers with the frames. The checks run once, when the dataset is made,
before any policy is built:

- labels copied into the dataset (materialize_flow_labels -> add_features) arrive as plain columns; the camera they
  were made for is recorded next to them (attach.LABEL_PROVENANCE) and must be the policy's history camera;
- otherwise the dataset's label sidecar (``<root>/temporal_flow``): fresh for this dataset (its fingerprint), with
  every query offset, one row per frame, made for the history camera; its rows join each item by global `index`
  (attach.FlowLabelDataset, the one reader of a sidecar);
- neither: an error naming the flag that trains without labels.

Camera keys: a sidecar manifest or a provenance record names a dataset key (the embodiment's camera.key); the
history camera is a policy key, after ``--rename_map``, renamed as lerobot.policies.factory.make_policy renames the
dataset's features (lerobot.processor.rename_processor.rename_keys).
"""

from __future__ import annotations

import torch

from lerobot_temporalflow.constants import flow_key
from lerobot_temporalflow.data.attach import (
    LABEL_PROVENANCE,
    FlowLabelDataset,
    FlowLabelIterableDataset,
    read_label_provenance,
)
from lerobot_temporalflow.data.label_store import StaleLabelsError, find_label_store

__all__ = ["check_label_camera", "has_flow_labels", "join_training_labels"]


def has_flow_labels(dataset_meta, offsets) -> bool:
    """The dataset carries labels for every offset, as features or in a label sidecar (nothing is checked)."""
    features = getattr(dataset_meta, "features", {}) or {}
    if offsets and all(flow_key(rho) in features for rho in offsets):
        return True
    root = getattr(dataset_meta, "root", None)
    return bool(offsets) and root is not None and find_label_store(root) is not None


def join_training_labels(dataset, policy_cfg, rename_map: dict[str, str] | None = None):
    """``dataset`` with the labels of ``policy_cfg.query_offsets`` on every item, after the checks of the module
    docstring: the dataset itself when it carries them as features, else a FlowLabelDataset (or, for an iterable
    dataset, a FlowLabelIterableDataset) over its sidecar. A config without queries gets the dataset back.

    Raises ValueError (no labels, labels of another camera, a sidecar without an offset), StaleLabelsError (labels of
    another dataset or of this one before it changed, a record without its camera)."""
    offsets = tuple(policy_cfg.query_offsets)
    if not offsets:
        return dataset
    if isinstance(dataset, FlowLabelDataset):  # attached already: checked again, for this config's offsets
        dataset = dataset.dataset
    meta = dataset.meta
    features = getattr(meta, "features", {}) or {}
    root = getattr(meta, "root", None)
    repo_id = getattr(meta, "repo_id", "?")
    if all(flow_key(rho) in features for rho in offsets):
        # Materialized into the dataset: they arrive in the batch as plain columns. materialize_flow_labels checked
        # the sidecar against the source dataset when it copied them and recorded their camera next to them; the
        # camera is checked here as for a sidecar.
        record = read_label_provenance(root) if root is not None else None
        if record is None:
            raise StaleLabelsError(
                f"dataset {repo_id} (root {root}) carries flow labels as features but records no camera for them "
                f"({LABEL_PROVENANCE} is missing), so training cannot check that they are for the history camera "
                f"{policy_cfg.history_camera!r}. Copy them with materialize_flow_labels, or train on the source "
                "dataset's label sidecar"
            )
        check_label_camera(record.get("camera_key"), record.get("embodiment"), f"{root}/{LABEL_PROVENANCE}",
                           policy_cfg, meta, rename_map)
        return dataset

    store = find_label_store(root) if root is not None else None
    if store is None:
        raise ValueError(
            f"flow_loss_weight={policy_cfg.flow_loss_weight} with history_mode={policy_cfg.history_mode!r} needs "
            f"temporal-flow labels, but dataset {repo_id} (root {root}) has neither {flow_key(offsets[0])!r} features "
            "nor a label sidecar. Run `lerobot-temporalflow-label` on it, or set --policy.flow_loss_weight=0 (the "
            "'2Q w/o flow' ablation)."
        )
    # Freshness first (FlowLabelDataset checks it): a sidecar copied from another dataset names that dataset's camera,
    # and a camera hint would send the user after a camera this dataset may not have.
    wrapper = FlowLabelIterableDataset if isinstance(dataset, torch.utils.data.IterableDataset) else FlowLabelDataset
    joined = wrapper(dataset, store, intervals=offsets)
    check_label_camera(store.camera_key, store.embodiment_name, f"{store.dir}/manifest.json", policy_cfg, meta,
                       rename_map)
    return joined


def check_label_camera(labelled: str | None, embodiment: str | None, record: str, policy_cfg, dataset_meta,
                       rename_map: dict[str, str] | None = None) -> None:
    """Labels describe the motion in one camera's view: refuse labels made for another camera than the policy's
    history camera. ``record`` (a sidecar manifest or the provenance of copied labels) names the embodiment's
    `camera.key`, a dataset key; the history camera is a policy key (after ``rename_map``)."""
    from lerobot.processor.rename_processor import rename_keys

    camera = policy_cfg.history_camera
    if camera is None:
        return
    if not labelled:  # every record the labeller wrote has it; without it nothing tells the camera
        raise StaleLabelsError(
            f"{record} records no camera (embodiment.camera_key), so training cannot check that the labels are for "
            f"the history camera {camera!r}; relabel with `lerobot-temporalflow-label --overwrite`"
        )
    features = getattr(dataset_meta, "features", {}) or {}
    dataset_keys = list(features)
    # dataset key -> policy key, as make_policy renames the features (rename_keys keeps their order)
    to_policy = dict(zip(dataset_keys, rename_keys(features, rename_map), strict=True))
    labelled_as = to_policy.get(labelled, labelled)
    if labelled_as == camera:
        return
    camera_in_dataset = next((d for d, p in to_policy.items() if p == camera), camera)
    if dataset_keys and labelled not in dataset_keys:
        raise ValueError(
            f"{record}: the flow labels were made for camera {labelled!r} (embodiment {embodiment or '?'!r}), which "
            f"is not a key of dataset {getattr(dataset_meta, 'repo_id', '?')}: they belong to another dataset. Label "
            f"this one's {camera_in_dataset!r} (`lerobot-temporalflow-label`)"
        )

    def was(key, ds_key):
        return f"dataset key {ds_key!r}, renamed by --rename_map; " if ds_key != key else ""

    raise ValueError(
        f"{record}: the flow labels were made for camera {labelled_as!r} ({was(labelled_as, labelled)}embodiment "
        f"{embodiment or '?'!r}, camera.key), but the policy's history camera is {camera!r} "
        f"({was(camera, camera_in_dataset)}--policy.history_camera; unset, the first camera). Train with "
        f"--policy.history_camera={labelled_as}, or label {camera_in_dataset!r} (an embodiment with that camera.key, "
        f"--overwrite)."
    )
