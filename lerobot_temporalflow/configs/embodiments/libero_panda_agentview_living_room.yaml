# Variant of libero_panda_agentview.yaml for libero_10 living-room tasks (Libero_Living_Room_Tabletop_Manipulation: robot0_base at [-0.51, 0, 0.42]):
# the agentview pose and the robot base differ per LIBERO scene class, so T_cam_from_base does too.
# LIBERO Panda, agentview camera, as the LeRobot LIBERO datasets store it (256x256, raw render rotated 180°).
name: libero_panda_agentview_living_room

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
    - [-1.72339050136e-06, 0.999999999999, -1.51940455229e-07, 2.00634668222e-06]
    - [0.528769743553, 7.82314965185e-07, -0.848765314031, -0.132079060905]
    - [-0.84876531403, -1.54309559561e-06, -0.528769743554, 1.23324780503]
    - [0, 0, 0, 1]
  # LeRobot LIBERO frames = raw[::-1, ::-1]; the pinhole image is raw[::-1], so the stored frame is its mirror
  image_ops: [flip_h]

labels:
  max_residual_m: 0.005
  min_coverage: 0.1
