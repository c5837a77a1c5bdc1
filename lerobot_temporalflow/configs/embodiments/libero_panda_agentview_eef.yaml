# LIBERO Panda, agentview camera, for LeRobot's public LIBERO datasets, which store no arm joint angles:
# `observation.state` = eef pos (3) + axis-angle (3) + gripper qpos (2) (LeRobot 0.7.1
# lerobot/sim/integrations/libero.py canonical_observation: cat(robot0_eef_pos, _quat_to_axisangle(robot0_eef_quat),
# robot0_gripper_qpos)). The arm joints are solved from that pose (data/pose_joints.py; docs/labelling.md).
# Scene class: libero_spatial / libero_goal / libero_10 kitchen+tabletop (Libero_Tabletop_Manipulation); camera and base as in libero_panda_agentview.yaml.
name: libero_panda_agentview_eef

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
  T_world_base:              # robot0_base in this scene class: world pos [-0.66, 0, 0.912], identity rotation
    - [1, 0, 0, -0.66]
    - [0, 1, 0, 0]
    - [0, 0, 1, 0.912]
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
  # base (robot0_base, world pos [-0.66, 0, 0.912], identity rotation) -> agentview camera, OpenCV axes.
  # agentview pose from libero/envs/problems/libero_tabletop_manipulation.py::_setup_camera
  # (pos [0.65861, 0, 1.61035], quat wxyz [0.63802, 0.30485, 0.30485, 0.63802]), MuJoCo camera -> OpenCV by
  # diag(1, -1, -1); matches the running env's get_camera_extrinsic_matrix
  # (`python -m lerobot_temporalflow.sim.libero calibrate --check`, tests/sim/test_libero.py).
  T_cam_from_base:
    - [-7.2681845033e-08, 1, -1.52115265972e-07, 2.02068938069e-07]
    - [0.628266450411, -7.2681845033e-08, -0.777998243757, -0.285125326495]
    - [-0.777998243757, -1.52115265972e-07, -0.628266450411, 1.46462862484]
    - [0, 0, 0, 1]
  # LeRobot LIBERO frames = raw[::-1, ::-1]; the pinhole image is raw[::-1], so the stored frame is its mirror
  image_ops: [flip_h]

labels:
  max_residual_m: 0.005
  min_coverage: 0.1
