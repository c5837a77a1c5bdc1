# Paper recipe, RoboTwin 2.0 (§IV-A): 12 tasks jointly for 60k steps from 50 clean + 500 randomized demos per
# task, batch 32 per GPU x 8 GPUs, lambda_temp = 1. Label with an embodiment file for your RoboTwin arm + head camera.
#   accelerate launch --multi_gpu --num_processes=8 $(which lerobot-train) --config_path=configs/train/robotwin.yaml
dataset:
  repo_id: your-org/robotwin2-12tasks   # a LeRobotDataset conversion of the 12 tasks (not on the hub by default)
  image_transforms:
    enable: false
policy:
  type: temporalflow
  init_from_pi05: lerobot/pi05_base
  model_size: full
  history_mode: queries
  history_offsets: [15, 8]
  history_camera: observation.images.head_camera
  flow_loss_weight: 1.0
  chunk_size: 50
  n_action_steps: 16
  dtype: bfloat16
  gradient_checkpointing: true
  scheduler_decay_steps: 60000
  push_to_hub: false
steps: 60000
batch_size: 32
save_freq: 10000
env_eval_freq: 0
