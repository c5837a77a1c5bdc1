# LeRobot's public LIBERO datasets (lerobot/libero, HuggingFaceVLA/libero: libero_spatial + _object + _goal + _10 in
# one dataset, `observation.state` = eef pose + gripper, no arm joints) in one labelling run:
#   lerobot-temporalflow-label <root> configs/embodiments/libero_panda_agentview_eef_scenes.yaml
# Each episode's task text is looked up in hf-libero's BDDL files; the task's problem class (scene class) picks the
# embodiment file below, whose camera and robot base are that scene's (data/scenes.py). A task no BDDL file has is
# a clear error listing it: place it under scenes.tasks.
name: libero_panda_agentview_eef_scenes
scenes:
  from_task: libero
  embodiments:
    LIBERO_Tabletop_Manipulation: libero_panda_agentview_eef.yaml            # libero_spatial, libero_goal
    LIBERO_Kitchen_Tabletop_Manipulation: libero_panda_agentview_eef.yaml    # libero_10 / _90 kitchen scenes: same table, camera and base (measured in a running kitchen env: tests/sim/test_libero_kitchen_scene.py)
    LIBERO_Floor_Manipulation: libero_panda_agentview_floor_eef.yaml          # libero_object
    LIBERO_Living_Room_Tabletop_Manipulation: libero_panda_agentview_living_room_eef.yaml
    LIBERO_Study_Tabletop_Manipulation: libero_panda_agentview_study_eef.yaml
