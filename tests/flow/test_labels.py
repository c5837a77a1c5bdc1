import numpy as np
import pytest
from flow_fixtures import BOX, PANDA_HOME, toy_camera

from lerobot_temporalflow.flow import Camera, ImageTransform, RobotModel, compute_flow_labels, fovy_intrinsics
from lerobot_temporalflow.flow.labels import label_sequence
from lerobot_temporalflow.flow.render import Renderer
from lerobot_temporalflow.flow.robot import make_T, rpy_matrix

F = 600.0  # toy camera focal: the 0.1 m box front face (z = 1.45 m) spans ~41 px


def _panda_cam(transform=None):
    # a 3/4 view of the arm from 1.5 m
    eye = np.array([1.2, -0.8, 1.0])
    fwd = np.array([0.3, 0.0, 0.45]) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    Twc = make_T(np.stack([right, down, fwd], 1), eye)
    return Camera(fovy_intrinsics(45, 256, 256), 256, 256, np.linalg.inv(Twc), transform)


def test_same_configuration_gives_exactly_zero_flow(toy_urdf, panda):
    robot = RobotModel.from_urdf(toy_urdf)
    q = np.array([[-0.2], [0.1]])
    out = compute_flow_labels(robot, toy_camera(f=F), q, q)
    assert out.mask.any()
    assert np.all(out.flow == 0.0)  # bitwise: identical link->plane matrices move no point
    qp = np.stack([PANDA_HOME, PANDA_HOME + 0.1])
    out = compute_flow_labels(panda, _panda_cam(ImageTransform(("flip_h",))), qp, qp)
    assert out.mask.sum() > 20 and np.all(out.flow == 0.0)


def test_pure_translation_gives_the_analytic_flow(toy_urdf):
    robot = RobotModel.from_urdf(toy_urdf)
    out = compute_flow_labels(robot, toy_camera(f=F), [[-0.2]], [[-0.15]])
    # patches (rows 7-8, cols 1-2) lie inside the box's front face (z = 1.5 - BOX/2) at the source: each pixel moves
    # by f * dx / z, and nothing vertically
    expect = F * 0.05 / (1.5 - BOX / 2) / 224
    inner = out.flow[0, 7:9, 1:3]
    np.testing.assert_allclose(inner[..., 0], expect, rtol=1e-6)  # float32 labels; pk parses URDF origins in float32
    np.testing.assert_allclose(inner[..., 1], 0.0, atol=1e-9)
    assert out.mask[0, 7:9, 1:3].all() and (out.count[0, 7:9, 1:3] == 196).all()
    assert out.coverage[0, 7, 1] == 1.0


def test_link_moving_behind_another_is_invalid(toy_urdf):
    robot = RobotModel.from_urdf(toy_urdf)
    cam = toy_camera(f=F)
    hidden = compute_flow_labels(robot, cam, [[-0.2]], [[0.35]])  # the box ends fully behind the wall
    visible = compute_flow_labels(robot, cam, [[-0.2]], [[-0.15]])
    box_patches = visible.mask[0].copy()
    box_patches[:, 8:] = False  # right half: the static wall
    assert box_patches.sum() >= 6
    assert not hidden.mask[0][box_patches].any()
    assert hidden.count[0][box_patches].sum() == 0
    wall = hidden.mask[0][:, 9:15]  # the wall itself is visible in both renders and static
    assert wall.mean() > 0.9 and np.all(hidden.flow[0][:, 9:15][wall] == 0.0)


def test_robot_out_of_view_is_all_masked(toy_urdf, panda):
    robot = RobotModel.from_urdf(toy_urdf)
    away = make_T(rpy_matrix([0, np.pi, 0]))  # camera turned around
    cam = Camera(toy_camera().K, 224, 224, away)
    out = compute_flow_labels(robot, cam, [[-0.2]], [[-0.1]])
    assert not out.mask.any() and out.count.sum() == 0 and np.all(out.flow == 0)
    cam = _panda_cam()
    cam_far = Camera(cam.K, 256, 256, make_T(np.eye(3), [5.0, 0, 0]) @ cam.T_cam_from_base)  # robot left of the FOV
    out = compute_flow_labels(panda, cam_far, PANDA_HOME[None], PANDA_HOME[None] + 0.05)
    assert not out.mask.any()


def test_pad_region_never_holds_labels(toy_urdf):
    robot = RobotModel.from_urdf(toy_urdf)
    K = np.array([[F * 320 / 224, 0, 160], [0, F * 320 / 224, 120], [0, 0, 1]])
    out = compute_flow_labels(robot, Camera(K, 320, 240, np.eye(4)), [[-0.2]], [[-0.15]])
    assert out.count[0, :2].sum() == 0 and out.count[0, 14:].sum() == 0  # rows [0, 28) and [196, 224) are padding


def test_sequence_equals_independent_pairs_and_masks_episode_start(panda):
    rng = np.random.default_rng(0)
    q = PANDA_HOME + np.cumsum(rng.normal(0, 0.03, (24, 9)), 0)
    q[:, 7:] = [0.02, -0.02]
    q[20, 3] = np.nan  # a corrupt joint reading
    cam = _panda_cam(ImageTransform(("flip_h",)))
    seq = label_sequence(panda, cam, q, (8, 15))
    for rho in (8, 15):
        assert not seq[rho].mask[:rho].any()
        t = np.arange(rho, 24)
        ref = compute_flow_labels(panda, cam, q[t - rho], q[t])
        assert np.array_equal(seq[rho].flow[rho:], ref.flow)  # ring-buffer renders == fresh renders, bitwise
        assert np.array_equal(seq[rho].mask[rho:], ref.mask)
        assert not seq[rho].mask[20].any()  # pairs touching the NaN frame are invalid
        assert seq[rho].mask[rho:20].any(axis=(1, 2)).all()


def test_backface_culling_does_not_change_the_render(panda):
    cam = _panda_cam()
    T = panda.fk(PANDA_HOME[None] + 0.2)[0]
    a = Renderer(panda, 224, cull=True).render_camera(cam, T)
    b = Renderer(panda, 224, cull=False).render_camera(cam, T)
    robot_px = (b.link >= 0).sum()
    assert robot_px > 2000
    assert (a.link != b.link).sum() <= 0.001 * robot_px


def test_mirrored_plane_renders_the_mirror_image(panda):
    T = panda.fk(PANDA_HOME[None])[0]
    a = Renderer(panda, 224).render_camera(_panda_cam(), T)
    b = Renderer(panda, 224).render_camera(_panda_cam(ImageTransform(("flip_h",))), T)
    assert (a.link[:, ::-1] != b.link).sum() <= 0.002 * (a.link >= 0).sum()  # culling must follow the handedness


def test_bad_joint_shape_is_refused(panda):
    with pytest.raises(ValueError, match=r"q_src: expected shape \(N, 9\)"):
        compute_flow_labels(panda, _panda_cam(), np.zeros((2, 7)), np.zeros((2, 9)))
