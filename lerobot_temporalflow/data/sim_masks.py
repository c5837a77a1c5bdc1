"""The simulator's own robot segmentation, recorded next to a simulated dataset: the reference the calibration check
compares its rendered silhouette with (in simulation, the IoU against the simulator's segmentation).

A simulation recorder knows, for every frame it writes, which pixels of the camera image show the robot (MuJoCo's
segmentation render of the robot's visual geoms). It stores them at the dataset's image resolution and orientation
(exactly as the frame is stored) under ``meta/sim_robot_masks/<camera key>.npz``: ``index`` (N,) global frame indices,
``packed`` (N, H, ceil(W / 8)) uint8 bit-packed rows, ``shape`` (H, W). Real datasets have none; the check then
reports no IoU.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MASK_DIR = Path("meta") / "sim_robot_masks"


def masks_path(root, camera_key: str) -> Path:
    return Path(root) / MASK_DIR / f"{camera_key}.npz"


def write_robot_masks(root, camera_key: str, index: np.ndarray, masks: np.ndarray) -> Path:
    """index (N,) global frame indices, masks (N, H, W) bool in the stored image's orientation."""
    from lerobot_temporalflow.data.label_store import atomic_save_npz

    index, masks = np.asarray(index, dtype=np.int64), np.asarray(masks, dtype=bool)
    if masks.ndim != 3 or len(index) != len(masks):
        raise ValueError(f"robot masks for {camera_key!r}: expected (N, H, W) masks for N indices, got "
                         f"{masks.shape} for {index.shape}")
    path = masks_path(root, camera_key)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save_npz(path, index=index, packed=np.packbits(masks, axis=-1), shape=np.array(masks.shape[1:]))
    return path


def read_robot_masks(root, camera_key: str) -> dict[int, np.ndarray] | None:
    """{global frame index: (H, W) bool} of the simulator's robot segmentation, or None where none was recorded."""
    path = masks_path(root, camera_key)
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        h, w = (int(v) for v in z["shape"])
        masks = np.unpackbits(z["packed"], axis=-1, count=w).astype(bool)  # (N, H, W)
        if masks.shape[1] != h:
            raise ValueError(f"{path}: masks of {masks.shape[1]} rows, shape says {h}")
        return {int(i): m for i, m in zip(z["index"], masks)}


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
