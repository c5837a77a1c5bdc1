"""Scene sets (data/scenes.py), issue 15 §2: a dataset in LeRobot's public LIBERO layout (no joints, no camera pose)
that mixes suites is labelled in one run, each episode with its scene's camera and base, picked from its task."""

import shutil
import subprocess
import sys

import numpy as np
import pytest
import yaml
from data_fixtures import REPO

EMB_DIR = REPO / "configs" / "embodiments"
SCENES_YAML = EMB_DIR / "libero_panda_agentview_eef_scenes.yaml"
LABEL_CLI = REPO / ".venv" / "bin" / "lerobot-temporalflow-label"
# one task of each of three scene classes, as LeRobot's LIBERO datasets spell them (LIBERO's Task.language)
EPISODES = (
    ("pick up the black bowl between the plate and the ramekin and place it on the plate",  # libero_spatial
     "LIBERO_Tabletop_Manipulation", "libero_panda_agentview_eef.yaml"),
    ("pick up the alphabet soup and place it in the basket",  # libero_object
     "LIBERO_Floor_Manipulation", "libero_panda_agentview_floor_eef.yaml"),
    ("put both the alphabet soup and the tomato sauce in the basket",  # libero_10, living room
     "LIBERO_Living_Room_Tabletop_Manipulation", "libero_panda_agentview_living_room_eef.yaml"),
)
LENGTH = 17  # > the longest interval (15): every episode gets labels at both


def _cli(*args):
    exe = [str(LABEL_CLI)] if LABEL_CLI.exists() else [sys.executable, "-m", "lerobot_temporalflow.data.label_cli"]
    return subprocess.run([*exe, *map(str, args)], capture_output=True, text=True, timeout=600)


def _world_poses(q, T_world_base):
    """q (N, 9) -> LeRobot LIBERO observation.state[:6] in the scene's world frame, as LIBERO + LeRobot compute it
    (MuJoCo grip-site position, hand-body quaternion -> LeRobot's own axis-angle). The scenes' base rotations are
    identity, so the world quaternion is the base-frame one."""
    import mujoco
    from lerobot.sim.integrations.libero import _quat_to_axisangle

    from lerobot_temporalflow.flow.robot import robosuite_robot_xml

    assert np.allclose(T_world_base[:3, :3], np.eye(3))
    m = mujoco.MjModel.from_xml_string(robosuite_robot_xml())
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripper0_grip_site")
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "robot0_right_hand")
    out = np.empty((len(q), 6), np.float32)
    for i, qi in enumerate(q):
        d.qpos[:9] = qi
        mujoco.mj_kinematics(m, d)
        out[i, :3] = d.site_xpos[site] + T_world_base[:3, 3]
        out[i, 3:] = _quat_to_axisangle(np.r_[d.xquat[hand][1:], d.xquat[hand][0]])
    return out


def _lerobot_layout_dataset(root, episodes):
    """LeRobot's public LIBERO features exactly (the recorder's layout="lerobot"), one episode per (task, member)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.data.embodiment import Embodiment
    from lerobot_temporalflow.sim.libero_demos import dataset_features

    features = dataset_features(256, video=False, layout="lerobot")
    ds = LeRobotDataset.create(repo_id="local/libero_lerobot_layout", fps=10, features=features, root=root,
                               use_videos=False)
    rng = np.random.default_rng(0)
    blank = np.zeros((256, 256, 3), np.uint8)
    for task, member in episodes:
        emb = Embodiment.load(EMB_DIR / member)
        q0 = np.array([dict(emb.pose.posture)[f"robot0_joint{j}"] for j in range(1, 8)])
        arm = q0 + np.cumsum(rng.normal(0, 0.02, (LENGTH, 7)), 0)
        g = np.clip(0.02 + np.cumsum(rng.normal(0, 0.002, LENGTH)), 0.0, 0.04)
        pose = _world_poses(np.c_[arm, g, -g], np.asarray(emb.pose.T_world_base, float).reshape(4, 4))
        for t in range(LENGTH):
            ds.add_frame({"observation.images.image": blank, "observation.images.image2": blank,
                          "observation.state": np.r_[pose[t], g[t], -g[t]].astype(np.float32),
                          "action": np.zeros(7, np.float32), "task": task})
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def mixed_dataset(tmp_path_factory):
    return _lerobot_layout_dataset(tmp_path_factory.mktemp("scenes") / "libero_mixed",
                                   [(task, member) for task, _, member in EPISODES])


def test_the_recorder_writes_exactly_lerobots_libero_features():
    from lerobot_temporalflow.sim.libero_demos import dataset_features

    f = dataset_features(256, video=True, layout="lerobot")
    assert list(f) == ["observation.images.image", "observation.images.image2", "observation.state", "action"]
    assert [f[k]["shape"] for k in f] == [(256, 256, 3), (256, 256, 3), (8,), (7,)]
    assert f["observation.images.image"]["dtype"] == "video"
    ours = dataset_features(256)
    assert "observation.joint_pos" in ours and {k: ours[k] for k in f} == dataset_features(256, layout="lerobot")


def test_libero_task_text_follows_libero_own_rule_for_every_shipped_task():
    from libero.libero.benchmark import grab_language_from_filename

    from lerobot_temporalflow.data.scenes import libero_language, libero_task_scenes

    files = sorted((REPO / ".venv").glob("lib/python3.*/site-packages/libero/libero/bddl_files/*/*.bddl"))
    if not files:  # another layout of the environment: find them through the package
        import libero

        files = sorted(p for r in libero.__path__ for p in (__import__("pathlib").Path(r) / "libero" /
                                                            "bddl_files").glob("*/*.bddl"))
    assert len(files) == 130  # libero_spatial, _object, _goal, _10 (10 each) and _90
    assert all(libero_language(f.name) == grab_language_from_filename(f.name) for f in files)
    scenes = libero_task_scenes()
    for task, scene, _ in EPISODES:
        assert scenes[task] == {scene}


def test_one_run_labels_each_episode_with_its_scene(mixed_dataset, tmp_path):
    from lerobot_temporalflow.data.labelling import label_dataset

    root = tmp_path / "scenes"
    shutil.copytree(mixed_dataset, root)
    res = _cli(root, SCENES_YAML, "--num-workers", "2", "--no-progress")
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"{3 * LENGTH} frames in 3 episodes (3 labelled now)" in res.stdout and "skipped" not in res.stdout
    got = {r: (np.load(root / "temporal_flow" / f"flow_{r}.npy"), np.load(root / "temporal_flow" / f"mask_{r}.npy"))
           for r in (8, 15)}
    alone = {}
    for e, (_, _, member) in enumerate(EPISODES):  # the same dataset labelled with one scene's file alone
        d = tmp_path / f"alone_{e}"
        shutil.copytree(mixed_dataset, d)
        # another scene's episodes may be out of this base's reach: those are skipped (all masked)
        label_dataset(d, EMB_DIR / member, num_workers=1, progress=False, skip_bad_episodes=True)
        alone[e] = {r: (np.load(d / "temporal_flow" / f"flow_{r}.npy"), np.load(d / "temporal_flow" / f"mask_{r}.npy"))
                    for r in (8, 15)}
    for e in range(len(EPISODES)):
        sl = slice(e * LENGTH, (e + 1) * LENGTH)
        for r in (8, 15):
            flow, mask = alone[e][r]
            assert mask[sl][r:].any()
            # bit for bit what its own scene's file gives it ...
            assert np.array_equal(got[r][1][sl], mask[sl]) and np.array_equal(got[r][0][sl], flow[sl]), (e, r)
            # ... and not what another scene's file would (the scene matters)
            for other in set(range(len(EPISODES))) - {e}:
                f2, m2 = alone[other][r]
                assert not (np.array_equal(got[r][1][sl], m2[sl]) and np.allclose(got[r][0][sl], f2[sl])), (e, other)


def test_a_task_without_a_scene_is_one_error_listing_it_and_scenes_tasks_places_it(tmp_path):
    root = _lerobot_layout_dataset(tmp_path / "unknown", [("make a cup of coffee", EPISODES[1][2]),
                                                          (EPISODES[1][0], EPISODES[1][2])])
    res = _cli(root, SCENES_YAML, "--num-workers", "1", "--no-progress")
    assert res.returncode == 2
    err = [ln for ln in res.stderr.splitlines() if ln.startswith("lerobot-temporalflow-label: error: ")]
    assert len(err) == 1 and "1 task(s) of" in err[0] and "'make a cup of coffee'" in err[0], res.stderr[-2000:]
    assert "no LIBERO task (hf-libero's BDDL files) has this text" in err[0] and "scenes.tasks" in err[0]
    assert not (root / "temporal_flow").exists()  # refused before anything was written

    raw = yaml.safe_load(SCENES_YAML.read_text())
    raw["scenes"]["embodiments"] = {k: str(EMB_DIR / v) for k, v in raw["scenes"]["embodiments"].items()}
    raw["scenes"]["tasks"] = {"Make a cup of coffee.": "LIBERO_Floor_Manipulation"}  # compared case/period-blind
    placed = tmp_path / "placed.yaml"
    placed.write_text(yaml.safe_dump(raw))
    res = _cli(root, placed, "--num-workers", "1", "--no-progress")
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"{2 * LENGTH} frames in 2 episodes (2 labelled now)" in res.stdout and "skipped" not in res.stdout


def _scene_set(tmp_path, members: dict, **scenes):
    p = tmp_path / "set.yaml"
    p.write_text(yaml.safe_dump({"name": "t", "scenes": {"from_task": "libero", "embodiments": members, **scenes}}))
    return p


def test_scene_set_file_is_validated(tmp_path):
    from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError
    from lerobot_temporalflow.data.scenes import load_embodiment

    tab = str(EMB_DIR / "libero_panda_agentview_eef.yaml")
    floor = str(EMB_DIR / "libero_panda_agentview_floor_eef.yaml")
    other = yaml.safe_load((EMB_DIR / "libero_panda_agentview_floor_eef.yaml").read_text())
    other["camera"]["fovy_deg"] = 50.0
    (tmp_path / "wide.yaml").write_text(yaml.safe_dump(other))
    with pytest.raises(EmbodimentError, match=r"field `scenes.embodiments.B`: .*wide.yaml differs from .*"
                                              r"libero_panda_agentview_eef.yaml \(scene A\) in `K`"):
        load_embodiment(_scene_set(tmp_path, {"A": tab, "B": str(tmp_path / "wide.yaml")}))
    with pytest.raises(EmbodimentError, match=r"field `scenes.from_tsk`: unknown field; allowed: from_task, "):
        load_embodiment(_scene_set(tmp_path, {"A": tab}, from_tsk="libero"))
    with pytest.raises(EmbodimentError, match=r"field `scenes.tasks.x`: scene 'C' is not one of"):
        load_embodiment(_scene_set(tmp_path, {"A": tab, "B": floor}, tasks={"x": "C"}))
    with pytest.raises(EmbodimentError, match=r"field `scenes.embodiments.A`: embodiment file .*nope.yaml does not"):
        load_embodiment(_scene_set(tmp_path, {"A": str(tmp_path / "nope.yaml")}))
    s = load_embodiment(_scene_set(tmp_path, {"A": tab, "B": floor}))
    with pytest.raises(EmbodimentError, match=r"set.yaml is a scene set \(`scenes:`\): load it with .*load_embodiment"):
        Embodiment.load(s.path)  # the one-file loader names the loader that reads both kinds
    assert s.source_keys() == ["observation.state", "task_index"]
    with pytest.raises(EmbodimentError, match="is a scene set: the camera depends on the episode's scene"):
        s.camera()
    # the hash covers every member's placement: another floor base is another labelling job
    moved = yaml.safe_load(open(floor))
    moved["joints_from_pose"]["T_world_base"][0][3] = -0.61
    (tmp_path / "moved.yaml").write_text(yaml.safe_dump(moved))
    assert load_embodiment(_scene_set(tmp_path, {"A": tab, "B": str(tmp_path / "moved.yaml")})).hash() != s.hash()
