"""How a temporalflow config shapes the training dataset in LeRobot 0.7.

Three hooks on ``lerobot.datasets.factory`` (``resolve_delta_timestamps`` and ``make_dataset`` are called through that
module's globals by ``make_dataset`` and ``make_train_eval_datasets``; ``lerobot-train`` calls the latter):

- ``resolve_delta_timestamps``: in LeRobot's own, 0.7's per-modality ``image_observation_delta_indices`` apply to
  *every* image key, so they cannot say "the history camera only at [-15, -8, 0]": every camera would decode three
  video frames per sample. For a TemporalFlowConfig only the history camera gets its offsets; everything else stays
  single-frame. The history camera is named in the policy's feature names, i.e. after ``--rename_map``.
  ``history_mode=mem`` (pi05 + MEM) keeps LeRobot's own rule: the memory indices on every camera.
- ``make_dataset``: geometric image augmentation moves pixels but not the flow labels computed on the un-augmented
  policy plane, so it is refused before any data is read (photometric jitter is fine). Once the dataset is open,
  every one of its tasks, with pi0.5's longest state string, must fit ``tokenizer_max_length``
  (``tokenization.check_prompt_budget``): LeRobot's tokenizer would cut the state out of the prompt silently; and
  every task's characters must be in the tokenizer's vocabulary (``tokenization.check_task_vocabulary``), or they
  become <unk>. With a flow term (``trains_flow``: queries and lambda > 0) the flow labels join the dataset's items
  (``data.training_labels.join_training_labels``: copied label columns are checked, a label sidecar is read by
  frame index in the DataLoader workers), so the policy finds them in the batch; labels of another camera, of
  another dataset or missing are refused here, before the policy is built. lambda = 0 asks for no labels, and
  lerobot-eval and serving make no dataset.
- ``make_train_eval_datasets``: with ``--dataset.eval_split`` > 0 LeRobot builds the train and eval splits as new
  LeRobotDatasets (not through ``make_dataset``); the labels join both, as they joined the full dataset.

Other configs pass through untouched. Installed once, when the plugin is imported (rows of lerobot_glue's table).
"""

from __future__ import annotations

import functools
import json


# torchvision / LeRobot transform types that leave pixel positions where they were.
PHOTOMETRIC_TRANSFORMS = frozenset(
    {"ColorJitter", "SharpnessJitter", "RandomAdjustSharpness", "GaussianBlur", "RandomGrayscale", "Grayscale",
     "RandomAutocontrast", "RandomEqualize", "RandomPosterize", "RandomSolarize", "RandomInvert", "Normalize"}
)


def _is_temporalflow(cfg) -> bool:
    from .configuration_temporalflow import TemporalFlowConfig

    return isinstance(cfg, TemporalFlowConfig)


def history_delta_timestamps(cfg, ds_meta, rename_map: dict[str, str] | None = None) -> dict[str, list[float]] | None:
    """delta_timestamps for a TemporalFlowConfig: actions as pi05, the history camera at its offsets, nothing else.

    Keys are the dataset's own names; the history camera is resolved among the cameras as the policy sees them
    (after ``rename_map``, as LeRobot's own resolve_delta_timestamps matches policy keys)."""
    rename_map = rename_map or {}
    delta = {}
    for key in ds_meta.features:
        if rename_map.get(key, key) == "action" and cfg.action_delta_indices is not None:
            delta[key] = [i / ds_meta.fps for i in cfg.action_delta_indices]
    if cfg.uses_history:
        policy_names = {rename_map.get(key, key): key for key in ds_meta.camera_keys}
        source = f"dataset {ds_meta.repo_id}" + (f" after --rename_map {rename_map}" if rename_map else "")
        camera = cfg.resolve_history_camera(list(policy_names), source)
        delta[policy_names[camera]] = [i / ds_meta.fps for i in cfg.image_observation_delta_indices]
    return delta or None


def photometric_tfs_flag(tfs: dict) -> str | None:
    """The `lerobot-train` flag that keeps only the photometric transforms of ``tfs`` (name -> ImageTransformConfig),
    or None when none is photometric.

    LeRobot 0.7's CLI (draccus) takes ``--dataset.image_transforms.tfs`` only as a whole value (a JSON object that
    replaces the default set); a flag into one entry (``tfs.<name>.weight``) is not an argument it knows."""
    keep = {}
    for name, t in tfs.items():
        if t.type in PHOTOMETRIC_TRANSFORMS:
            entry = {"type": t.type, "kwargs": {k: list(v) if isinstance(v, tuple) else v for k, v in t.kwargs.items()}}
            if t.weight != 1.0:
                entry = {"weight": t.weight, **entry}
            keep[name] = entry
    if not keep:
        return None
    return f"--dataset.image_transforms.tfs='{json.dumps(keep, separators=(',', ':'))}'"


def check_image_transforms(cfg) -> None:
    tf_cfg = cfg.dataset.image_transforms
    if not tf_cfg.enable:
        return
    geometric = {name: t.type for name, t in tf_cfg.tfs.items() if t.weight > 0 and t.type not in PHOTOMETRIC_TRANSFORMS}
    if geometric:
        name, kind = next(iter(geometric.items()))
        flag = photometric_tfs_flag(tf_cfg.tfs)
        photometric = [n for n, t in tf_cfg.tfs.items() if t.type in PHOTOMETRIC_TRANSFORMS]
        keep = (f"Keep only the photometric ones ({', '.join(photometric)}) with "
                f"{flag} (the JSON value replaces the whole set), or train without augmentation "
                f"(--dataset.image_transforms.enable=false)" if flag else
                "None of the configured transforms is photometric: train without augmentation "
                "(--dataset.image_transforms.enable=false) or pass photometric ones as a JSON object "
                "(--dataset.image_transforms.tfs='{\"brightness\":{\"type\":\"ColorJitter\",\"kwargs\":"
                "{\"brightness\":[0.8,1.2]}}}')")
        raise ValueError(
            f"--dataset.image_transforms.tfs.{name} ({kind}) is a geometric augmentation: it would move pixels away "
            f"from the temporal-flow labels computed on the un-augmented image. Geometric: {sorted(geometric)}. "
            f"{keep}. Photometric types: {', '.join(sorted(PHOTOMETRIC_TRANSFORMS))}."
        )


def check_dataset_prompts(policy_cfg, ds_meta, rename_map: dict[str, str] | None = None) -> None:
    """Every task of the dataset is in the tokenizer's vocabulary and, with its longest discretised state, fits the
    policy's prompt budget."""
    from lerobot.utils.constants import OBS_STATE

    from .tokenization import check_prompt_budget, check_task_vocabulary

    rename_map = rename_map or {}
    state_keys = [k for k in ds_meta.features if rename_map.get(k, k) == OBS_STATE]
    tasks = list(ds_meta.tasks.index) if ds_meta.tasks is not None else []
    if tasks:
        check_task_vocabulary(policy_cfg, tasks, f"dataset {ds_meta.repo_id} ({ds_meta.root})")
    if not state_keys or not tasks:
        return  # pi0.5's state step refuses a dataset without state at the first batch
    state_dim = int(ds_meta.features[state_keys[0]]["shape"][0])
    check_prompt_budget(policy_cfg, tasks, state_dim, f"dataset {ds_meta.repo_id} ({ds_meta.root})")


def join_labels(cfg, dataset):
    """The dataset lerobot-train will train ``cfg`` (a TrainPipelineConfig) on: with its flow labels when the policy
    trains a flow term, else as it is."""
    if not cfg.policy.trains_flow:
        return dataset
    from .data.training_labels import join_training_labels

    return join_training_labels(dataset, cfg.policy, cfg.rename_map)


def training_delta_timestamps(cfg, ds_meta, rename_map: dict[str, str] | None = None) -> dict[str, list[float]] | None:
    """The delta_timestamps lerobot-train gives ``cfg``'s dataset with the hooks installed (_history_offsets), for
    the plugin's own readers of a dataset (diagnostics, the held-out measures): the history camera alone at its
    offsets, every other camera its current frame only."""
    from lerobot.datasets.factory import resolve_delta_timestamps

    return _history_offsets(resolve_delta_timestamps)(cfg, ds_meta, rename_map)


def install() -> None:
    """lerobot-train's dataset construction, through lerobot_glue's table (the package re-exports and lerobot_train's
    own ``from lerobot.datasets import make_train_eval_datasets`` binding included)."""
    from . import lerobot_glue

    lerobot_glue.substitute("lerobot.datasets.factory", "resolve_delta_timestamps", _history_offsets)
    lerobot_glue.substitute("lerobot.datasets.factory", "make_dataset", _checked_and_labelled)
    lerobot_glue.substitute("lerobot.datasets.factory", "make_train_eval_datasets", _labelled_splits)


def _history_offsets(original_resolve):
    @functools.wraps(original_resolve)
    def resolve_delta_timestamps(cfg, ds_meta, rename_map=None):
        if _is_temporalflow(cfg) and not cfg.uses_memory:
            return history_delta_timestamps(cfg, ds_meta, rename_map)
        return original_resolve(cfg, ds_meta, rename_map)

    return resolve_delta_timestamps


def _checked_and_labelled(original_make_dataset):
    @functools.wraps(original_make_dataset)
    def make_dataset(cfg):
        if not _is_temporalflow(getattr(cfg, "policy", None)):
            return original_make_dataset(cfg)
        check_image_transforms(cfg)
        dataset = original_make_dataset(cfg)
        check_dataset_prompts(cfg.policy, dataset.meta, cfg.rename_map)
        return join_labels(cfg, dataset)

    return make_dataset


def _labelled_splits(original_train_eval):
    @functools.wraps(original_train_eval)
    def make_train_eval_datasets(cfg):
        train, evaluation = original_train_eval(cfg)  # its make_dataset is the hook above
        if not _is_temporalflow(getattr(cfg, "policy", None)) or cfg.dataset.eval_split == 0.0:
            return train, evaluation  # no split: `train` is make_dataset's, labels joined
        return join_labels(cfg, train), (None if evaluation is None else join_labels(cfg, evaluation))

    return make_train_eval_datasets
