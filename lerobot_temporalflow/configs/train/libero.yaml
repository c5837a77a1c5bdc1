# Paper recipe, LIBERO (§IV-A): joint training on Spatial/Object/Goal/Long for 30k steps from pi05_base,
# batch 32 per GPU x 8 GPUs, lambda_temp = 1. Launch (8 GPUs):
#   accelerate launch --multi_gpu --num_processes=8 $(which lerobot-train) --config_path=configs/train/libero.yaml
# Dataset: HuggingFaceVLA/libero, what LeRobot's docs fine-tune pi0.5 on (docs/source/libero.mdx, "Reproducing
# published results"): the four suites mixed, 1,693 episodes / 273,465 frames / 40 tasks, cameras
# observation.images.image (agentview) + observation.images.image2 (wrist), 256x256, observation.state = eef pose +
# gripper (8), action 7, no arm joints. lerobot/libero holds the same data as video (1.9 GB instead of 69.9 GB):
# set repo_id to it with a video backend. Label it first, one run for all four suites (joints solved from the eef
# pose; each episode's camera and base from its task's LIBERO scene class):
#   lerobot-temporalflow-label HuggingFaceVLA/libero configs/embodiments/libero_panda_agentview_eef_scenes.yaml
dataset:
  repo_id: HuggingFaceVLA/libero
  image_transforms:
    enable: false          # geometric augmentation would misalign the flow labels (photometric only if enabled)
policy:
  type: temporalflow
  init_from_pi05: lerobot/pi05_base   # backbone from pi05; temporal modules start fresh
  model_size: full
  history_mode: queries
  history_offsets: [15, 8]
  history_camera: observation.images.image   # LIBERO's agentview (head) camera in LeRobot's naming
  # The frames' real rate, not the dataset card's 10 fps: every frame is one 20 Hz control step. openvla's
  # regenerate_libero_dataset.py replays LIBERO's demos one env.step (robosuite control_freq 20) per frame, dropping
  # no-op steps (1,693 successful episodes, this dataset's count); openpi's convert_libero_data_to_lerobot.py copies
  # those frames one for one and declares fps=10. LeRobot's LiberoEnvConfig steps at fps=20 ("Must match robosuite's
  # default control_freq", lerobot/envs/configs.py) and lerobot-eval sends one dataset-style action per step. So t-15
  # is 0.75 s back, and lerobot-eval --env.type=libero (20 Hz) accepts the checkpoint.
  history_fps: 20
  flow_loss_weight: 1.0
  chunk_size: 50
  n_action_steps: 16
  dtype: bfloat16
  gradient_checkpointing: true
  scheduler_decay_steps: 30000
  push_to_hub: false
steps: 30000
batch_size: 32
save_freq: 5000
env_eval_freq: 0
