# Variant of libero_panda_agentview.yaml for libero_10 study tasks (Libero_Study_Tabletop_Manipulation: robot0_base at [-0.75, 0, 0.912]):
# the agentview pose and the robot base differ per LIBERO scene class, so T_cam_from_base does too.
# LIBERO Panda, agentview camera, as the LeRobot LIBERO datasets store it (256x256, raw render rotated 180°).
name: libero_panda_agentview_study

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
  T_cam_from_base:  # read from the running env (robosuite camera_utils + robot0_base pose)
    - [-7.2681845033e-08, 1, -1.52115265972e-07, 1.94073935115e-07]
    - [0.628266450411, -7.2681845033e-08, -0.777998243757, -0.21601601695]
    - [-0.777998243757, -1.52115265972e-07, -0.628266450411, 1.37904881803]
    - [0, 0, 0, 1]
  # LeRobot LIBERO frames = raw[::-1, ::-1]; the pinhole image is raw[::-1], so the stored frame is its mirror
  image_ops: [flip_h]

labels:
  max_residual_m: 0.005
  min_coverage: 0.1
