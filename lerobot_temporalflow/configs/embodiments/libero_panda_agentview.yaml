# LIBERO (tabletop scenes: libero_spatial / libero_goal / libero_10 kitchen+tabletop) Panda, agentview camera, as the
# LeRobot LIBERO datasets store it (256x256, raw MuJoCo render rotated 180°).
# Other scene classes place camera and base differently: *_floor (libero_object), *_living_room and *_study
# (parts of libero_10), or *_column (per-frame extrinsics column, for datasets that mix scene classes).
name: libero_panda_agentview

robot:
  # libero's MountedPanda = robosuite robots/panda/robot.xml + PandaGripper, names robot0_* / gripper0_*;
  # visual geoms (group 1) only, the mount is not drawn
  robosuite: {robot: Panda, gripper: PandaGripper, idn: 0}

# q = scale * column[index] + offset. LeRobot's LIBERO `observation.state` is eef pos(3) + axis-angle(3) +
# gripper qpos(2); arm joint angles are not in it, so they come from a separate 7-d column recorded from
# robot_state.joints.pos (sim/ records it as `observation.joint_pos`; rename here if your recorder differs).
joints:
  robot0_joint1: {key: observation.joint_pos, index: 0}
  robot0_joint2: {key: observation.joint_pos, index: 1}
  robot0_joint3: {key: observation.joint_pos, index: 2}
  robot0_joint4: {key: observation.joint_pos, index: 3}
  robot0_joint5: {key: observation.joint_pos, index: 4}
  robot0_joint6: {key: observation.joint_pos, index: 5}
  robot0_joint7: {key: observation.joint_pos, index: 6}
  gripper0_finger_joint1: {key: observation.state, index: 6}   # gripper qpos: +finger1, -finger2 (robosuite)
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
