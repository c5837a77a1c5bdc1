# Paper recipe, LIBERO (§IV-A): joint training on Spatial/Object/Goal/Long for 30k steps from pi05_base,
# batch 32 per GPU x 8 GPUs, lambda_temp = 1. Launch (8 GPUs):
#   accelerate launch --multi_gpu --num_processes=8 $(which lerobot-train) --config_path=configs/train/libero.yaml
# Label the dataset first: lerobot-temporalflow-label <dataset root> configs/embodiments/libero_panda_agentview.yaml
dataset:
  repo_id: physical-intelligence/libero
  image_transforms:
    enable: false          # geometric augmentation would misalign the flow labels (photometric only if enabled)
policy:
  type: temporalflow
  init_from_pi05: lerobot/pi05_base   # backbone from pi05; temporal modules start fresh
  model_size: full
  history_mode: queries
  history_offsets: [15, 8]
  history_camera: observation.images.image   # LIBERO's agentview (head) camera in LeRobot's naming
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
