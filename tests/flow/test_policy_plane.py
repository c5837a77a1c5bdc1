"""The policy-plane mapping is the one LeRobot's pi05 preprocessing applies (issue #3: "a test projects known 3-D
points and finds them where they appear in the preprocessed image")."""

import numpy as np
import pytest
import torch

from lerobot_temporalflow.flow import Camera, ImageTransform, map_points, policy_plane_mapping, transform_image
from lerobot_temporalflow.flow.camera import check_rigid
from lerobot_temporalflow.flow.robot import make_T, rpy_matrix

SIZES = [(320, 240), (640, 480), (480, 640), (256, 256), (1280, 720)]
OPS = [(), ("flip_h",), ("rot180",), ("rot90",), ("rot270",), ("flip_v", "rot90")]


def _blobs(W, H, uv, sigma):
    yy, xx = np.mgrid[0:H, 0:W] + 0.5  # pixel centres at +0.5
    img = np.zeros((H, W))
    for u, v in uv:
        img += np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma**2))
    return img


def _centroids(img, guesses, radius):
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]] + 0.5
    out = []
    for u, v in guesses:
        w = img * (((xx - u) ** 2 + (yy - v) ** 2) < radius**2)
        out.append([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])
    return np.array(out)


@pytest.mark.parametrize("W,H", SIZES)
@pytest.mark.parametrize("ops", OPS)
def test_projected_points_land_where_pi05_preprocessing_puts_them(W, H, ops):
    K = np.array([[0.9 * W, 0, W / 2 + 3.3], [0, 0.9 * W, H / 2 - 2.1], [0, 0, 1]])
    T = make_T(rpy_matrix([0.1, -0.2, 0.3]), [0.05, -0.02, 0.1])
    cam = Camera(K, W, H, T, ImageTransform(ops))
    # known 3-D points (base frame), chosen inside the view: back-projected from image fractions at given depths
    frac = np.array([[0.5, 0.5], [0.3, 0.35], [0.7, 0.6], [0.62, 0.3]])
    z = np.array([1.0, 1.2, 0.9, 1.1])
    Xc = z[:, None] * (np.c_[frac * [W, H], np.ones(4)] @ np.linalg.inv(K).T)
    X = (Xc - T[:3, 3]) @ T[:3, :3]
    Xc = X @ T[:3, :3].T + T[:3, 3]
    uv = (Xc @ K.T)[:, :2] / Xc[:, 2:]  # native pinhole pixels
    sigma = max(W, H) / 224 * 2.5  # ~2.5 px on the plane: the blob survives the (non-antialiased) downscale
    img = torch.from_numpy(_blobs(W, H, uv, sigma)).float()[None, None]  # (1, 1, H, W)
    img = torch.cat([img] * 3, 1).clamp(0, 1)  # pi05 sees 3 channels in [0, 1]
    out = transform_image(img, cam.transform)[0, 0].numpy()
    # where the labels put the points: through the plane projection used by the renderer
    P = cam.projections()[0]
    h = np.c_[X, np.ones(len(X))] @ P.T
    expected = h[:, :2] / h[:, 2:]
    np.testing.assert_allclose(expected, map_points(uv, cam.mapping), atol=1e-9)  # K' = A K is the same map
    found = _centroids(out, expected, radius=3 * 2.5)
    np.testing.assert_allclose(found, expected, atol=0.08)  # bilinear resampling of a Gaussian: centroid bias << 0.1 px


def test_resize_with_pad_geometry_matches_pi05_resize_with_pad_formula():
    # lerobot/policies/common/vla_utils.py resize_with_pad_torch:
    # u' = u * rW / W + (224 - rW) // 2 with rW = int(W / max(W / 224, H / 224))
    m = policy_plane_mapping(320, 240)
    np.testing.assert_array_equal(m.A, [[0.7, 0, 0], [0, 0.7, 28], [0, 0, 1]])
    assert m.valid == (0, 28, 224, 196)
    m = policy_plane_mapping(480, 640, ImageTransform(("rot90",)))  # rotated to 640x480 before the resize
    assert m.valid == (0, 28, 224, 196)
    assert policy_plane_mapping(224, 224).A.tolist() == np.eye(3).tolist()


def test_image_ops_mirror_handedness():
    assert policy_plane_mapping(256, 256, ImageTransform(("flip_h",))).mirrored
    assert not policy_plane_mapping(256, 256, ImageTransform(("rot180",))).mirrored
    assert not policy_plane_mapping(256, 256, ImageTransform(("flip_h", "flip_v"))).mirrored


def test_unknown_image_op_is_refused():
    with pytest.raises(ValueError, match=r"ImageTransform.ops: unknown op 'rotate'"):
        ImageTransform(("rotate",))


def test_camera_validation_names_the_problem():
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    with pytest.raises(ValueError, match="focal lengths must be positive"):
        Camera(np.diag([-100.0, 100, 1]), 100, 100, np.eye(4))
    with pytest.raises(ValueError, match=r"det = -1.000000"):
        Camera(K, 100, 100, np.diag([1.0, 1, -1, 1]))
    with pytest.raises(ValueError, match="not a proper rotation"):
        Camera(K, 100, 100, np.diag([1.1, 1, 1, 1]))
    Ts = np.tile(np.eye(4), (5, 1, 1))
    Ts[3, :3, :3] *= 2
    with pytest.raises(ValueError, match="rotation at frame 3"):
        check_rigid(Ts, "extrinsics column labels.T_agentview_from_base")
