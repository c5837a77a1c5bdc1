"""The one mapping from a camera's native image to the 224x224 policy plane.

The policy (pi05) sees each camera image after the dataset's orientation convention (flips/rotations, e.g. LeRobot's
LIBERO frames are the raw MuJoCo render rotated 180°, i.e. the pinhole image mirrored left-right) and LeRobot's
`resize_with_pad_torch`. The flow labels live on that same plane (paper §III-B: "expressed on the 224x224 policy image
plane"). Both sides call this module: `transform_image` for pixels, `policy_plane_mapping` for coordinates, so they
cannot drift apart.

Pixel coordinates are continuous with pixel centres at +0.5 (pixel i covers [i, i+1)); this is the convention under
which bilinear `align_corners=False` resizing is an exact scaling, and the one robosuite/MuJoCo intrinsics use
(principal point W/2 for a centred camera).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from lerobot_temporalflow.constants import POLICY_IMAGE_SIZE

IMAGE_OPS = ("flip_h", "flip_v", "rot90", "rot180", "rot270")


@dataclass(frozen=True)
class ImageTransform:
    """Image-plane operations between the native pinhole image and the policy input.

    ops: applied in order to the native image (the one K and the extrinsics describe, OpenCV axes) before the
        resize-with-pad. "rot90" is counter-clockwise like `np.rot90(img)`, "rot270" clockwise; "flip_h" mirrors
        left-right. LeRobot's LIBERO frames are `("flip_h",)` relative to the pinhole image: MuJoCo renders bottom-up
        (raw = pinhole[::-1]) and LeRobot's `LiberoProcessorStep` (lerobot/processor/env_processor.py) flips H and W;
        tests/sim/test_libero.py checks the silhouette in that orientation.
    size: side of the square policy plane (pi05: 224).
    """

    ops: tuple[str, ...] = ()
    size: int = POLICY_IMAGE_SIZE

    def __post_init__(self):
        object.__setattr__(self, "ops", tuple(self.ops))
        for op in self.ops:
            if op not in IMAGE_OPS:
                raise ValueError(f"ImageTransform.ops: unknown op {op!r}; allowed: {', '.join(IMAGE_OPS)}")
        if int(self.size) != self.size or self.size <= 0:
            raise ValueError(f"ImageTransform.size must be a positive integer, got {self.size!r}")


@dataclass(frozen=True)
class PlaneMapping:
    """Affine map native pixel coords -> policy-plane pixel coords, and where the image content lands.

    A: (3, 3) with last row (0, 0, 1): [u', v', 1]^T = A [u, v, 1]^T.
    valid: (x0, y0, x1, y1) integer pixel rectangle [x0, x1) x [y0, y1) on the policy plane covered by the resized
        image; the rest is pi05's black padding and can hold no label.
    """

    A: np.ndarray
    valid: tuple[int, int, int, int]
    size: int

    @property
    def mirrored(self) -> bool:
        """True when the map flips handedness (an odd number of flips): triangle winding reverses."""
        return float(np.linalg.det(self.A[:2, :2])) < 0


def _op_matrix(op: str, w: int, h: int) -> tuple[np.ndarray, int, int]:
    """Continuous-coordinate matrix of one op on a w x h image, and the size after it."""
    if op == "flip_h":  # u -> w - u
        return np.array([[-1.0, 0, w], [0, 1, 0], [0, 0, 1]]), w, h
    if op == "flip_v":
        return np.array([[1.0, 0, 0], [0, -1, h], [0, 0, 1]]), w, h
    if op == "rot180":
        return np.array([[-1.0, 0, w], [0, -1, h], [0, 0, 1]]), w, h
    if op == "rot90":  # np.rot90: element (r, c) -> (w-1-c, r), i.e. u' = v, v' = w - u
        return np.array([[0.0, 1, 0], [-1, 0, w], [0, 0, 1]]), h, w
    if op == "rot270":  # np.rot90(k=-1): element (r, c) -> (c, h-1-r), i.e. u' = h - v, v' = u
        return np.array([[0.0, -1, h], [1, 0, 0], [0, 0, 1]]), h, w
    raise ValueError(f"unknown image op {op!r}")


def resize_with_pad_geometry(width: int, height: int, size: int) -> tuple[int, int, int, int]:
    """(resized_w, resized_h, pad_left, pad_top) of LeRobot's `resize_with_pad_torch` (policies/common/vla_utils.py)."""
    ratio = max(width / size, height / size)
    rw, rh = int(width / ratio), int(height / ratio)
    return rw, rh, (size - rw) // 2, (size - rh) // 2


def policy_plane_mapping(width: int, height: int, transform: ImageTransform | None = None) -> PlaneMapping:
    """Native W x H pixel coords -> policy plane: the ops, then resize-with-pad (u' = u*rW/W + (S-rW)//2)."""
    transform = transform or ImageTransform()
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    A = np.eye(3)
    w, h = int(width), int(height)
    for op in transform.ops:
        M, w, h = _op_matrix(op, w, h)
        A = M @ A
    rw, rh, px, py = resize_with_pad_geometry(w, h, transform.size)
    S = np.array([[rw / w, 0, px], [0, rh / h, py], [0, 0, 1.0]])
    return PlaneMapping(A=S @ A, valid=(px, py, px + rw, py + rh), size=transform.size)


def map_points(uv: np.ndarray, mapping: PlaneMapping) -> np.ndarray:
    """(..., 2) native pixel coords -> (..., 2) policy-plane coords."""
    uv = np.asarray(uv, dtype=np.float64)
    return uv @ mapping.A[:2, :2].T + mapping.A[:2, 2]


def transform_image(images: torch.Tensor, transform: ImageTransform | None = None) -> torch.Tensor:
    """Apply the ops and pi05's resize-with-pad to images (..., C, H, W) -> (..., C, size, size).

    The resize is LeRobot's own `resize_with_pad_torch`, so this is what the policy computes, bit for bit. uint8 or
    float32 in [0, 1], as that function requires.
    """
    from lerobot.policies.common.vla_utils import resize_with_pad_torch

    transform = transform or ImageTransform()
    if images.ndim < 3:
        raise ValueError(f"transform_image expects (..., C, H, W), got shape {tuple(images.shape)}")
    x = images
    for op in transform.ops:
        if op == "flip_h":
            x = x.flip(-1)
        elif op == "flip_v":
            x = x.flip(-2)
        elif op == "rot180":
            x = x.flip(-1).flip(-2)
        elif op == "rot90":
            x = torch.rot90(x, 1, dims=(-2, -1))
        elif op == "rot270":
            x = torch.rot90(x, -1, dims=(-2, -1))
    lead = x.shape[:-3]
    c, h, w = x.shape[-3:]
    if (h, w) == (transform.size, transform.size):
        return x  # pi05 skips the resize when the image already has the policy resolution
    flat = x.reshape(-1, c, h, w)  # (..., C, H, W) -> (B', C, H, W)
    if w <= 4:
        raise ValueError(f"image width {w} <= 4 is ambiguous for resize_with_pad_torch's layout detection")
    out = resize_with_pad_torch(flat, transform.size, transform.size)
    return out.reshape(*lead, c, transform.size, transform.size)
