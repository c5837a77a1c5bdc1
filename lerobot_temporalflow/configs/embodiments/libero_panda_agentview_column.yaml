# Variant of libero_panda_agentview.yaml with extrinsics from a dataset column.
# LIBERO Panda, agentview camera, as the LeRobot LIBERO datasets store it (256x256, raw render rotated 180°).
name: libero_panda_agentview_column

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
  # per-frame base->agentview (16 floats, row-major, OpenCV axes), for datasets mixing LIBERO scene classes (libero_10
  # mixes kitchen, living-room and study scenes, each with its own agentview/base pose); the recorder writes it
  # outside observation.* so no policy reads it as an input
  extrinsics_key: labels.T_agentview_from_base
  # LeRobot LIBERO frames = raw[::-1, ::-1]; the pinhole image is raw[::-1], so the stored frame is its mirror
  image_ops: [flip_h]

labels:
  max_residual_m: 0.005
  min_coverage: 0.1
