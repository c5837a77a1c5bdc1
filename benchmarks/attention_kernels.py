"""The joint attention's kernels against each other (``--policy.attention_kernel``: block_sparse, dense, flex;
temporal/attention_kernels.py), same size, same inputs, one run.

Timed per kernel, each the median of ``--reps`` repetitions measured interleaved (block_sparse, dense, flex,
block_sparse, ...) so that a shared machine's noise hits every kernel alike:

  train    one training forward + backward at ``--batch`` (TemporalFlowPolicy.forward, loss.backward(); no
           optimizer step), history_mode=queries
  prefix   the async replan's prefix pass over P_std + queries on the history frames' cached K/V at batch 1
           (encode_prefix_cached)
  denoise  one denoising step on that cached prefix at batch 1 (denoise_step over the action-readable cache)

Each time is printed with its ratio to block_sparse's in the same run (the default kernel). Random weights: the cost
does not depend on them. On CPU, flex is torch's eager flex operator (temporal/flex_kernel.py: it materialises
the full score matrix); on CUDA it is torch.compile'd (the first warm-up repetitions include the compilation).

    python benchmarks/attention_kernels.py                                  # tiny and small, CPU, fp32
    python benchmarks/attention_kernels.py --sizes full --device cuda --dtype bfloat16 --batch 8
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_step import ACTION_DIM, CAMERAS, STATE_DIM, TOKENS, synthetic_batch, sync  # noqa: E402

KERNELS = ("block_sparse", "dense", "flex")  # block_sparse first: the ratios' denominator
MEASURES = ("train", "prefix", "denoise")


def build(size: str, kernel: str, device: str, dtype: str):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_temporalflow import TemporalFlowConfig, TemporalFlowPolicy

    cfg = TemporalFlowConfig(
        model_size=size, history_mode="queries", attention_kernel=kernel, device=device,
        dtype=getattr(torch, dtype), push_to_hub=False, chunk_size=16, history_camera=CAMERAS[0],
        tokenizer_max_length=TOKENS,
        input_features={**{c: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)) for c in CAMERAS},
                        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    torch.manual_seed(0)
    return TemporalFlowPolicy(cfg).to(device)


class Bench:
    """One kernel's policy and what its three measures run on."""

    def __init__(self, size, kernel, batch, device, dtype):
        self.policy = build(size, kernel, device, dtype)
        self.device = device
        self.batch = synthetic_batch(batch, "queries", device)
        one = {k: v[:1] for k, v in self.batch.items()}
        model = self.policy.model
        self.policy.eval()
        with torch.no_grad():
            self.inputs = self.policy.model_inputs(one)
            self.frames = [model.prepare_history_frame(self.inputs.history.features[:, slot], rho)
                           for slot, rho in enumerate(self.policy.config.history_frame_offsets)]
            _, kv, pads, groups = model.encode_prefix_cached(self.inputs, self.frames)
            self.cache = model.action_readable_cache(kv, pads, groups)
        g = torch.Generator().manual_seed(1)
        shape = (1, self.policy.config.chunk_size, self.policy.config.max_action_dim)
        self.x_t = torch.randn(shape, generator=g).to(device)
        self.t = torch.full((1,), 0.5, device=device)

    def train(self):
        self.policy.train()
        loss, _ = self.policy.forward(self.batch)
        loss.backward()
        self.policy.zero_grad(set_to_none=True)

    @torch.no_grad()
    def prefix(self):
        self.policy.eval()
        self.policy.model.encode_prefix_cached(self.inputs, self.frames)

    @torch.no_grad()
    def denoise(self):
        self.policy.eval()
        kv, pads, groups = self.cache
        self.policy.model.denoise_step(pads, kv, self.x_t, self.t, prefix_groups=groups)


def time_interleaved(benches: dict[str, Bench], measure: str, reps: int, warmup: int, device: str):
    times = {k: [] for k in benches}
    for i in range(warmup + reps):
        for kernel, bench in benches.items():
            sync(device)
            t0 = time.perf_counter()
            getattr(bench, measure)()
            sync(device)
            if i >= warmup:
                times[kernel].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["tiny", "small"])
    ap.add_argument("--batch", type=int, default=2, help="training batch (the replan measures run at batch 1)")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    ap.add_argument("--kernels", nargs="+", default=list(KERNELS), choices=KERNELS,
                    help="block_sparse is always measured (the ratios' denominator)")
    ap.add_argument("--measures", nargs="+", default=list(MEASURES), choices=MEASURES)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    kernels = ["block_sparse"] + [k for k in args.kernels if k != "block_sparse"]
    print(f"device={args.device} dtype={args.dtype} train batch={args.batch} reps={args.reps} "
          f"(after {args.warmup} warm-up), torch {torch.__version__}, {torch.get_num_threads()} thread(s)")
    print(f"{'size':>6} | {'measure':>8} | " + " | ".join(f"{k:>19}" for k in kernels))
    for size in args.sizes:
        benches = {k: Bench(size, k, args.batch, args.device, args.dtype) for k in kernels}
        for measure in args.measures:
            t = time_interleaved(benches, measure, args.reps, args.warmup, args.device)
            cells = [f"{t[k] * 1e3:9.1f} ms {t[k] / t['block_sparse']:5.2f}x" for k in kernels]
            print(f"{size:>6} | {measure:>8} | " + " | ".join(cells), flush=True)
        for bench in benches.values():
            bench.policy.close()
        del benches


if __name__ == "__main__":
    main()
