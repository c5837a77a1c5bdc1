import numpy as np
import pytest

from lerobot_temporalflow.flow import RobotModel


def test_urdf_loads_every_visual_multi_object_obj_dae_and_package_paths(toy_urdf):
    r = RobotModel.from_urdf(toy_urdf)
    assert r.joint_names == ["slide"]  # the mimic joint is derived, not a column of q
    assert r.link_names == ["base", "box", "follower", "tip"]
    faces_per_link = np.bincount(r.face_link, minlength=4)
    assert faces_per_link[0] == 24  # both objects of wall.obj (2 boxes x 12 triangles)
    assert faces_per_link[1] == 12 and faces_per_link[2] == 12  # .stl and .dae boxes
    assert faces_per_link[3] > 12  # box primitive + sphere primitive: two visuals on one link
    V = r.vertices[r.vertex_link == 2]
    assert np.allclose(V.max(0) - V.min(0), 0.05)  # the DAE's scale="0.5 0.5 0.5"


def test_urdf_fk_fixed_and_mimic_joints(toy_urdf):
    r = RobotModel.from_urdf(toy_urdf)
    q = np.array([[0.0], [0.3], [-0.25]])
    T = r.fk(q)  # (3, 4, 4, 4)
    assert T.shape == (3, 4, 4, 4)
    np.testing.assert_allclose(T[:, 1, :3, 3], np.c_[q[:, 0], np.zeros(3), np.full(3, 1.5)], atol=1e-7)
    # mimic: follow = -2 * slide + 0.1 along x, from (0, -0.3, 1.5)
    np.testing.assert_allclose(T[:, 2, 0, 3], -2 * q[:, 0] + 0.1, atol=1e-7)
    np.testing.assert_allclose(T[:, 2, 1:3, 3], np.tile([-0.3, 1.5], (3, 1)), atol=1e-7)
    # fixed joint: tip rides on box, 0.2 m along y
    np.testing.assert_allclose(T[:, 3, :3, 3] - T[:, 1, :3, 3], np.tile([0, 0.2, 0], (3, 1)), atol=1e-7)


def test_mjcf_fk_matches_mujoco_body_poses(panda):
    import mujoco

    from lerobot_temporalflow.flow.robot import robosuite_robot_xml

    m = mujoco.MjModel.from_xml_string(robosuite_robot_xml())
    d = mujoco.MjData(m)
    q = np.random.default_rng(0).uniform(-1, 1, (4, 9)) * np.r_[np.ones(7), 0.04, 0.04]
    T = panda.fk(q)
    base = m.body("robot0_base").id
    for i in range(len(q)):
        d.qpos[:] = q[i]
        mujoco.mj_kinematics(m, d)
        Tb = np.eye(4)
        Tb[:3, :3], Tb[:3, 3] = d.xmat[base].reshape(3, 3), d.xpos[base]
        for l, name in enumerate(panda.link_names):
            b = m.body(name).id
            Tw = np.eye(4)
            Tw[:3, :3], Tw[:3, 3] = d.xmat[b].reshape(3, 3), d.xpos[b]
            np.testing.assert_allclose(np.linalg.inv(Tb) @ Tw, T[i, l], atol=1e-12)


def test_libero_panda_is_arm_plus_gripper_visual_geometry(panda):
    assert panda.joint_names == [f"robot0_joint{i}" for i in range(1, 8)] + [
        "gripper0_finger_joint1",
        "gripper0_finger_joint2",
    ]
    # robosuite's Panda visual meshes + PandaGripper (models/assets/robots/panda/robot.xml, grippers/panda_gripper.xml)
    assert len(panda.faces) == 134924


def test_missing_mesh_names_the_link_and_the_paths_tried(toy_urdf):
    (toy_urdf.parent / "meshes" / "box.stl").unlink()
    with pytest.raises(FileNotFoundError, match=r"link 'box' visual #0: mesh 'meshes/box.stl' not found; tried"):
        RobotModel.from_urdf(toy_urdf)


def test_unsupported_mesh_format_is_refused(toy_urdf):
    text = toy_urdf.read_text().replace("meshes/box.stl", "meshes/box.xyz")
    (toy_urdf.parent / "meshes" / "box.xyz").write_text("0 0 0\n")
    toy_urdf.write_text(text)
    with pytest.raises(ValueError, match=r"link 'box' visual #0: unsupported mesh format '.xyz'"):
        RobotModel.from_urdf(toy_urdf)


def test_dof_mismatch_is_refused(toy_urdf):
    r = RobotModel.from_urdf(toy_urdf)
    with pytest.raises(ValueError, match=r"expected shape \(N, 1\) for joints \['slide'\], got \(2, 3\)"):
        r.fk(np.zeros((2, 3)))


def test_fingerprint_changes_with_geometry(toy_urdf):
    a = RobotModel.from_urdf(toy_urdf).fingerprint()
    assert RobotModel.from_urdf(toy_urdf).fingerprint() == a
    toy_urdf.write_text(toy_urdf.read_text().replace('xyz="0 0.2 0"', 'xyz="0 0.21 0"'))
    assert RobotModel.from_urdf(toy_urdf).fingerprint() != a


def test_mjcf_with_missing_mesh_names_the_file(tmp_path):
    xml = tmp_path / "arm.xml"
    xml.write_text(
        '<mujoco><asset><mesh name="m" file="nowhere.stl"/></asset><worldbody><body name="base">'
        '<geom type="mesh" mesh="m" group="1"/></body></worldbody></mujoco>'
    )
    with pytest.raises(ValueError, match=r"arm.xml: MuJoCo could not compile it: .*nowhere.stl"):
        RobotModel.from_mjcf(xml)
