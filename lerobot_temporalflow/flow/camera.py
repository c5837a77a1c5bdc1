"""Calibrated camera: intrinsics for its native image, base->camera extrinsics (OpenCV axes), policy-plane mapping."""

from __future__ import annotations

import numpy as np

from lerobot_temporalflow.flow.policy_plane import ImageTransform, PlaneMapping, policy_plane_mapping

_ORTHO_TOL = 1e-5  # calibration files carry ~7 significant digits


def check_rigid(T: np.ndarray, what: str) -> np.ndarray:
    """Validate (..., 4, 4) rigid transforms; the error names `what` and the first bad frame."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{what}: expected shape (4, 4) or (N, 4, 4), got {T.shape}")
    flat = T.reshape(-1, 4, 4)
    finite = np.isfinite(flat).all(axis=(1, 2))
    if not finite.all():
        raise ValueError(f"{what}: non-finite values at frame {int(np.argmin(finite))}")
    R = flat[:, :3, :3]
    ortho = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (ortho > _ORTHO_TOL) | (np.abs(det - 1) > _ORTHO_TOL)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"{what}: rotation at frame {i} is not a proper rotation (max |R R^T - I| = {ortho[i]:.2e}, "
            f"det = {det[i]:.6f}; expected orthonormal with det = +1 — a reflection or a scaled matrix?)"
        )
    if np.abs(flat[:, 3] - np.array([0, 0, 0, 1.0])).max() > 0:
        raise ValueError(f"{what}: last row must be [0, 0, 0, 1]")
    return T


def check_intrinsics(K: np.ndarray, what: str = "K") -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{what}: expected a (3, 3) matrix, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError(f"{what}: non-finite entries")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{what}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"{what}: expected an upper-triangular pinhole matrix with K[2] = [0, 0, 1], got {K.tolist()}")
    return K


def fovy_intrinsics(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """MuJoCo/robosuite pinhole: f = (H/2) / tan(fovy/2), principal point at the image centre (W/2, H/2)."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])


class Camera:
    """K (3,3) for the native width x height image; T_cam_from_base (4,4) static or (N,4,4) per frame, OpenCV axes
    (x right, y down, z forward); `transform` the image ops + pi05 resize-with-pad onto the policy plane."""

    def __init__(
        self,
        K,
        width: int,
        height: int,
        T_cam_from_base,
        transform: ImageTransform | None = None,
        znear: float = 1e-3,
    ):
        self.K = check_intrinsics(K)
        if int(width) != width or int(height) != height or width <= 0 or height <= 0:
            raise ValueError(f"Camera width/height must be positive integers, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.T_cam_from_base = check_rigid(T_cam_from_base, "Camera.T_cam_from_base")
        self.transform = transform or ImageTransform()
        self.znear = float(znear)

    @property
    def per_frame(self) -> bool:
        return self.T_cam_from_base.ndim == 3

    @property
    def mapping(self) -> PlaneMapping:
        return policy_plane_mapping(self.width, self.height, self.transform)

    @property
    def plane_size(self) -> int:
        return self.transform.size

    def plane_intrinsics(self) -> np.ndarray:
        """(3, 3) intrinsics of the policy plane: rendering with it at 224 equals render-then-transform (exact for a
        pinhole: the map is affine in pixel coords). Off-diagonal / negative entries encode rotations and flips."""
        return self.mapping.A @ self.K

    def projections(self, n: int | None = None) -> np.ndarray:
        """(N, 3, 4) base-frame -> policy-plane projection matrices P = K' [R | t]."""
        T = self.T_cam_from_base if self.per_frame else self.T_cam_from_base[None]
        if n is not None and not self.per_frame:
            T = np.broadcast_to(T, (n, 4, 4))
        if n is not None and self.per_frame and len(T) != n:
            raise ValueError(f"Camera has {len(T)} per-frame extrinsics but {n} frames were requested")
        return np.einsum("ij,njk->nik", self.plane_intrinsics(), T[:, :3, :])

    def subset(self, idx) -> "Camera":
        """The camera at the given frames (per-frame extrinsics indexed; a static camera is returned as is)."""
        if not self.per_frame:
            return self
        return Camera(self.K, self.width, self.height, self.T_cam_from_base[idx], self.transform, self.znear)


def mujoco_camera_calibration(model, camera: str, width: int, height: int, base_body: str | None = None) -> dict:
    """``fovy_deg``, ``K`` (fovy_intrinsics at width x height), ``T_cam_from_base`` (OpenCV axes), ``width`` and
    ``height`` of the MuJoCo camera ``camera`` of a compiled model, at its initial qpos: what an embodiment file's
    ``camera:`` block holds for a simulator's camera.

    MuJoCo's camera looks down its -z with +y up; OpenCV's looks down +z with y down: R_cv = R_mj diag(1, -1, -1).
    The poses are read after mj_kinematics and mj_camlight (cam_xpos/xmat, and a targetbody camera's orientation,
    exist only after camlight). ``base_body``: the body whose frame the robot's model is posed in; None when that is
    the world (the camera pose's inverse is then returned as is, not multiplied by an identity).
    """
    import mujoco

    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    mujoco.mj_camlight(model, d)
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam < 0:
        raise ValueError(f"model has no camera {camera!r}")
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = d.cam_xmat[cam].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    T_world_cam[:3, 3] = d.cam_xpos[cam]
    T_cam_from_base = np.linalg.inv(T_world_cam)
    if base_body is not None:
        base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base_body)
        if base < 0:
            raise ValueError(f"model has no body {base_body!r}")
        T_world_base = np.eye(4)
        T_world_base[:3, :3] = d.xmat[base].reshape(3, 3)
        T_world_base[:3, 3] = d.xpos[base]
        T_cam_from_base = T_cam_from_base @ T_world_base
    fovy = float(model.cam_fovy[cam])
    return {"fovy_deg": fovy, "K": fovy_intrinsics(fovy, width, height), "T_cam_from_base": T_cam_from_base,
            "width": width, "height": height}
