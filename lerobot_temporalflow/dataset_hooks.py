"""How a temporalflow config shapes the training dataset in LeRobot 0.6.1.

Two hooks on ``lerobot.datasets.factory`` (both called through that module's globals by ``make_dataset`` and
``make_train_eval_datasets``, which ``lerobot-train`` uses):

- ``resolve_delta_timestamps``: 0.6.1 applies ``observation_delta_indices`` to *every* ``observation.*`` key
  (factory.py:60-61), which would decode three video frames of every camera and give state and labels a time axis.
  For a TemporalFlowConfig only the history camera gets ``[-15, -8, 0]``; everything else stays single-frame.
- ``make_dataset``: geometric image augmentation moves pixels but not the flow labels computed on the un-augmented
  policy plane, so it is refused before any data is read (photometric jitter is fine).

Other configs pass through untouched. Installed once, when the plugin is imported.
"""

from __future__ import annotations

import functools

import lerobot.datasets as lerobot_datasets
import lerobot.datasets.factory as dataset_factory

# torchvision / LeRobot transform types that leave pixel positions where they were.
PHOTOMETRIC_TRANSFORMS = frozenset(
    {"ColorJitter", "SharpnessJitter", "RandomAdjustSharpness", "GaussianBlur", "RandomGrayscale", "Grayscale",
     "RandomAutocontrast", "RandomEqualize", "RandomPosterize", "RandomSolarize", "RandomInvert", "Normalize"}
)


def _is_temporalflow(cfg) -> bool:
    from .configuration_temporalflow import TemporalFlowConfig

    return isinstance(cfg, TemporalFlowConfig)


def history_delta_timestamps(cfg, ds_meta) -> dict[str, list[float]] | None:
    """delta_timestamps for a TemporalFlowConfig: actions as pi05, the history camera at its offsets, nothing else."""
    delta = {}
    if "action" in ds_meta.features and cfg.action_delta_indices is not None:
        delta["action"] = [i / ds_meta.fps for i in cfg.action_delta_indices]
    if cfg.uses_history:
        camera = cfg.resolve_history_camera(list(ds_meta.camera_keys), f"dataset {ds_meta.repo_id}")
        delta[camera] = [i / ds_meta.fps for i in cfg.image_observation_delta_indices]
    return delta or None


def check_image_transforms(cfg) -> None:
    tf_cfg = cfg.dataset.image_transforms
    if not tf_cfg.enable:
        return
    geometric = {name: t.type for name, t in tf_cfg.tfs.items() if t.weight > 0 and t.type not in PHOTOMETRIC_TRANSFORMS}
    if geometric:
        name, kind = next(iter(geometric.items()))
        raise ValueError(
            f"--dataset.image_transforms.tfs.{name} ({kind}) is a geometric augmentation: it would move pixels away "
            f"from the temporal-flow labels computed on the un-augmented image. Disable it "
            f"(--dataset.image_transforms.tfs.{name}.weight=0); photometric transforms "
            f"({', '.join(sorted(PHOTOMETRIC_TRANSFORMS))}) are fine. Geometric: {sorted(geometric)}"
        )


def install() -> None:
    if getattr(dataset_factory, "_temporalflow_hooks", False):
        return
    original_resolve = dataset_factory.resolve_delta_timestamps
    original_make_dataset = dataset_factory.make_dataset

    @functools.wraps(original_resolve)
    def resolve_delta_timestamps(cfg, ds_meta):
        if _is_temporalflow(cfg):
            return history_delta_timestamps(cfg, ds_meta)
        return original_resolve(cfg, ds_meta)

    @functools.wraps(original_make_dataset)
    def make_dataset(cfg):
        if _is_temporalflow(getattr(cfg, "policy", None)):
            check_image_transforms(cfg)
        return original_make_dataset(cfg)

    dataset_factory.resolve_delta_timestamps = resolve_delta_timestamps
    dataset_factory.make_dataset = make_dataset
    # The package re-exports both names; user scripts that import them from `lerobot.datasets` get the same rules.
    lerobot_datasets.resolve_delta_timestamps = resolve_delta_timestamps
    lerobot_datasets.make_dataset = make_dataset
    dataset_factory._temporalflow_hooks = True
