"""The kitchen scene class, measured: `libero_panda_agentview_scenes.yaml` labels LIBERO_Kitchen_Tabletop_Manipulation
episodes (libero_10 / libero_90 KITCHEN_SCENE*) with the tabletop file, libero_panda_agentview.yaml, on the strength
of LIBERO's code (same table offset, robot base offset and agentview pose). Here a running kitchen env is compared
with that file: the agentview camera and robot base poses, and the label pipeline's silhouette against MuJoCo's own
segmentation, in LeRobot's orientation, at random arm poses.

One env (libero_10 task 2, KITCHEN_SCENE3 "turn on the stove and put the moka pot on it", ~50 s here to build),
shared by the tests. The helpers are test_libero's (same segmentation, orientation and IoU)."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("libero") is None, reason="lerobot[libero] not installed")

from lerobot_temporalflow.sim import libero as sl  # no LIBERO import at module level
from tests.sim.test_libero import _silhouette_iou, needs_assets

TASK = ("libero_10", 2)  # KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it.bddl
KITCHEN = "LIBERO_Kitchen_Tabletop_Manipulation"
SCENES_YAML = sl.EMBODIMENT_DIR / "libero_panda_agentview_scenes.yaml"
# the tabletop file's robot base in the world (its comment; test_libero asserts it in the libero_spatial env)
TABLETOP_T_WORLD_BASE = np.array([[1, 0, 0, -0.66], [0, 1, 0, 0], [0, 0, 1, 0.912], [0, 0, 0, 1]], dtype=float)


@pytest.fixture(scope="module")
def kitchen_env():
    """(LeRobot LiberoEnv of the kitchen task after reset, its task text)."""
    env = sl.make_lerobot_env(*TASK)
    env.reset(seed=0)
    _, language = sl.task_bddl(*TASK)
    yield env, language
    env.close()


def _pose_diff(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation difference in mm, rotation difference in degrees) of two 4x4 poses."""
    dt = 1000.0 * float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    # ||R_a - R_b||_F = 2*sqrt(2)*sin(theta/2): exact near 0, where arccos((tr - 1)/2) gives ~1e-6 rad of noise
    s = np.linalg.norm(T_a[:3, :3] - T_b[:3, :3]) / (2.0 * np.sqrt(2.0))
    return dt, float(np.degrees(2.0 * np.arcsin(min(s, 1.0))))


def _kitchen_member():
    """The embodiment the labeller gives a kitchen episode: the scene set's member for the kitchen class."""
    from lerobot_temporalflow.data.scenes import load_embodiment

    scenes = load_embodiment(SCENES_YAML)
    return scenes, scenes.member(KITCHEN)


@pytest.mark.slow
@needs_assets
def test_kitchen_task_is_labelled_with_the_tabletop_file_and_it_matches_the_running_env(kitchen_env):
    env, language = kitchen_env
    scenes, emb = _kitchen_member()
    # the task really is a kitchen scene, and the labeller's scene set sends it to the tabletop file
    assert scenes.scene_of(language) == KITCHEN, language
    assert emb.path.resolve() == sl.EMBODIMENT_YAML.resolve()
    assert sl.scene_embodiment(*TASK) == sl.EMBODIMENT_YAML.name
    calib = sl.read_calibration(env)
    cam = calib["cameras"]["agentview"]
    # world-frame poses: the kitchen env's vs the tabletop file's (its base, and the camera that file's
    # T_cam_from_base puts in the world from that base)
    tab_world_cam = TABLETOP_T_WORLD_BASE @ np.linalg.inv(emb.T_cam_from_base)
    diffs = {
        "base_world": _pose_diff(calib["T_world_base"], TABLETOP_T_WORLD_BASE),
        "agentview_world": _pose_diff(cam["T_world_cam"], tab_world_cam),
        "T_cam_from_base": _pose_diff(cam["T_cam_from_base"], emb.T_cam_from_base),
    }
    print(json.dumps({"task": f"{TASK[0]}:{TASK[1]}", "language": language,
                      "diff_mm_deg": {k: [round(v, 6) for v in d] for k, d in diffs.items()},
                      "base_world_pos": calib["T_world_base"][:3, 3].round(6).tolist(),
                      "agentview_world_pos": cam["T_world_cam"][:3, 3].round(6).tolist()}))
    assert all(mm < 1e-3 and deg < 1e-4 for mm, deg in diffs.values()), diffs
    assert sl.calibration_mismatch(emb.path, calib) == []  # K, size, image ops, joint names too (atol 1e-6)


@pytest.mark.slow
@needs_assets
def test_kitchen_silhouette_matches_mujoco_segmentation_at_random_arm_poses(kitchen_env):
    """6 random arm poses (start pose + uniform offsets, random finger opening), set in the sim and forwarded (no
    physics step): IoU of the kitchen-mapped file's silhouette against MuJoCo's robot segmentation as rendered
    (measured: 0.993-0.998; with every non-robot geom hidden the same poses give 0.9998-1.0: the rest is 10-15
    robot pixels behind the robot's mount pedestal, mount0_pedestal, which the labels do not draw)."""
    import mujoco

    env, _ = kitchen_env
    _, emb = _kitchen_member()
    renv = sl.robosuite_env(env)
    m, d = renv.sim.model._model, renv.sim.data._data
    robot = renv.robots[0]
    arm, grip = list(robot._ref_joint_pos_indexes), list(robot._ref_gripper_joint_pos_indexes)
    q0, g_hi = d.qpos[arm].copy(), float(m.jnt_range[m.joint("gripper0_finger_joint1").id, 1])
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(6):
        d.qpos[arm] = q0 + rng.uniform(-0.5, 0.5, 7) * [1.0, 0.6, 1.0, 0.8, 1.5, 1.0, 1.5]
        g = rng.uniform(0.0, g_hi)
        d.qpos[grip] = [g, -g]
        mujoco.mj_forward(m, d)
        iou, n = _silhouette_iou(emb, sl.read_calibration(env), renv, "agentview", emb.T_cam_from_base)
        rows.append({"iou": round(iou, 5), "pixels": n})
    print(json.dumps(rows))
    assert min(r["pixels"] for r in rows) > 1000, rows  # the arm is in view at every pose
    assert min(r["iou"] for r in rows) >= 0.99, rows
