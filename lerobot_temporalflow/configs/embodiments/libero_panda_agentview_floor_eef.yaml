# LIBERO Panda, agentview camera, for LeRobot's public LIBERO datasets, which store no arm joint angles:
# `observation.state` = eef pos (3) + axis-angle (3) + gripper qpos (2) (LeRobot 0.7.1
# lerobot/sim/integrations/libero.py canonical_observation: cat(robot0_eef_pos, _quat_to_axisangle(robot0_eef_quat),
# robot0_gripper_qpos)). The arm joints are solved from that pose (data/pose_joints.py; docs/labelling.md).
# Scene class: libero_object (Libero_Floor_Manipulation); camera and base as in libero_panda_agentview_floor.yaml.
name: libero_panda_agentview_floor_eef

robot:
  # libero's MountedPanda = robosuite robots/panda/robot.xml + PandaGripper, names robot0_* / gripper0_*;
  # visual geoms (group 1) only, the mount is not drawn
  robosuite: {robot: Panda, gripper: PandaGripper, idn: 0}

joints_from_pose:
  key: observation.state
  position: [0, 3]           # robot0_eef_pos: the grip site gripper0_grip_site, world frame
  rotation: [3, 6]           # axis-angle of robot0_eef_quat (xyzw): the hand body robot0_right_hand, world frame
  convention: axis_angle
  frame: world
  T_world_base:              # robot0_base in this scene class: world pos [-0.6, 0, 0], identity rotation
    - [1, 0, 0, -0.6]
    - [0, 1, 0, 0]
    - [0, 0, 1, 0]
    - [0, 0, 0, 1]
  position_link: gripper0_grip_site
  rotation_link: robot0_right_hand
  # robosuite's OSC pulls the null space (elbow swivel) towards the controller's initial joints: LIBERO
  # MountedPanda.init_qpos (libero/libero/envs/robots/mounted_panda.py)
  posture: {robot0_joint1: 0.0, robot0_joint2: -0.161037389, robot0_joint3: 0.0, robot0_joint4: -2.44459747,
            robot0_joint5: 0.0, robot0_joint6: 2.2267522, robot0_joint7: 0.785398163}
  posture_weight: inertia    # dynamically consistent null space, as the OSC's (MuJoCo mj_fullM)
  max_position_error_m: 0.001
  max_rotation_error_deg: 0.5

joints:  # the fingers: gripper qpos, +finger1 / -finger2 (robosuite)
  gripper0_finger_joint1: {key: observation.state, index: 6}
  gripper0_finger_joint2: {key: observation.state, index: 7}

camera:
  key: observation.images.image
  width: 256
  height: 256
  # robosuite get_camera_intrinsic_matrix(sim, "agentview", 256, 256): fovy 45° -> f = 309.019, c = (128, 128)
  fovy_deg: 45.0
  T_cam_from_base:  # read from the running env (robosuite camera_utils + robot0_base pose)
    - [-1.72339050136e-06, 0.999999999999, -1.51940455229e-07, 2.15633024947e-06]
    - [0.528769743553, 7.82314965185e-07, -0.848765314031, -0.239647378913]
    - [-0.84876531403, -1.54309559561e-06, -0.528769743554, 1.61394329616]
    - [0, 0, 0, 1]
  # LeRobot LIBERO frames = raw[::-1, ::-1]; the pinhole image is raw[::-1], so the stored frame is its mirror
  image_ops: [flip_h]

labels:
  max_residual_m: 0.005
  min_coverage: 0.1
