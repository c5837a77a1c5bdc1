#!/usr/bin/env bash
# Full-size pi0.5 vs temporalflow on one CUDA GPU (random weights: latency does not depend on them), bf16:
#   1. replan latency at batch 1: pi0.5, temporalflow naive (the paper's baseline), temporalflow async (the history
#      frames' VLM pass in the background; issue 16). The paper's reference: 68.10 ms -> 62.78 ms (its Table, H100).
#   2. the training step at batch 8: pi0.5 vs temporalflow (queries).
#   3. the joint attention's kernels (--policy.attention_kernel: block_sparse, dense, flex compiled), each as a ratio
#      to block_sparse: training forward + backward at batch 8, the cached replan's prefix pass and one denoising step.
# Needs: this package installed (`make venv`), an NVIDIA GPU with >= 40 GB, no hub access (random weights).
# Prints the three tables; 1 and 2 take ~6 min on an H100 (model builds dominate). 3 holds three full-size models at
# once and has not been run on a GPU yet (neither its time nor its memory is known).
#   bash benchmarks/gpu_replan_and_train.sh [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${1:-.venv/bin/python}"
export HF_HUB_OFFLINE=1
"$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name())"
"$PY" benchmarks/inference_latency.py --model-size full --device cuda --dtype bfloat16 --replans 15 --warmup 2 \
  --reps 9 --threads 4
"$PY" benchmarks/train_step.py --sizes full --device cuda --dtype bfloat16 --batch 8 --variants none queries
"$PY" benchmarks/attention_kernels.py --sizes full --device cuda --dtype bfloat16 --batch 8 --reps 5 --warmup 3
