"""Training-step cost of temporalflow vs pi05 (history_mode=none) at the same size and batch, in one run.

Prints the ratios (target <= 1.25x; the paper reports ~1.2x wall-clock at full size on H100s). Step times are
measured interleaved (A, B, A, B, ...) so machine noise hits both alike; peak memory is measured per variant in a
fresh subprocess (CPU: peak RSS growth over the step; CUDA: torch.cuda.max_memory_allocated).

    python benchmarks/train_step.py                       # tiny and small on CPU
    python benchmarks/train_step.py --sizes full --device cuda --dtype bfloat16 --batch 8
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

CAMERAS = ("observation.images.head", "observation.images.wrist")  # two cameras, as LIBERO
ACTION_DIM, STATE_DIM, TOKENS = 7, 8, 64


def build(size: str, mode: str, device: str, dtype: str):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_temporalflow import TemporalFlowConfig, TemporalFlowPolicy

    cfg = TemporalFlowConfig(
        model_size=size, history_mode=mode, device=device, dtype=dtype, push_to_hub=False, chunk_size=16,
        history_camera=CAMERAS[0], tokenizer_max_length=TOKENS,
        input_features={**{c: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)) for c in CAMERAS},
                        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    torch.manual_seed(0)
    policy = TemporalFlowPolicy(cfg)
    policy.train()
    return policy, torch.optim.AdamW(policy.parameters(), lr=1e-5)


def synthetic_batch(batch: int, mode: str, device: str) -> dict:
    g = torch.Generator().manual_seed(0)
    b = {
        CAMERAS[1]: torch.rand(batch, 3, 224, 224, generator=g),
        "observation.state": torch.rand(batch, STATE_DIM, generator=g),
        "observation.language.tokens": torch.randint(4, 100, (batch, TOKENS), generator=g),
        "observation.language.attention_mask": torch.ones(batch, TOKENS, dtype=torch.bool),
        "action": torch.rand(batch, 16, ACTION_DIM, generator=g),
    }
    if mode == "none":
        b[CAMERAS[0]] = torch.rand(batch, 3, 224, 224, generator=g)
    else:
        b[CAMERAS[0]] = torch.rand(batch, 3, 3, 224, 224, generator=g)  # frames t-15, t-8, t
        b[f"{CAMERAS[0]}_is_pad"] = torch.zeros(batch, 3, dtype=torch.bool)
        for rho in (8, 15):
            b[f"observation.temporal_flow.{rho}"] = torch.randn(batch, 16, 16, 2, generator=g) * 0.02
            b[f"observation.temporal_flow.{rho}_mask"] = (torch.rand(batch, 16, 16, generator=g) > 0.7).float()
    return {k: v.to(device) for k, v in b.items()}


def step(policy, opt, batch) -> None:
    loss, _ = policy.forward(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_interleaved(size, batch, device, dtype, steps, warmup) -> dict[str, list[float]]:
    runs = {mode: (*build(size, mode, device, dtype), synthetic_batch(batch, mode, device)) for mode in ("none", "queries")}
    times = {mode: [] for mode in runs}
    for i in range(warmup + steps):
        for mode, (policy, opt, b) in runs.items():
            sync(device)
            t0 = time.perf_counter()
            step(policy, opt, b)
            sync(device)
            if i >= warmup:
                times[mode].append(time.perf_counter() - t0)
    return times


def current_rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_memory_child(size, mode, batch, device, dtype) -> float:
    """Runs in a fresh process: peak MiB one training step (activations, gradients, optimizer state) adds on top
    of the built model."""
    policy, opt = build(size, mode, device, dtype)
    b = synthetic_batch(batch, mode, device)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        step(policy, opt, b)
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    # ru_maxrss would include import-time peaks, so sample the resident size while the step runs.
    base, peak, done = current_rss_mib(), [0.0], threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], current_rss_mib())
            time.sleep(0.0005)

    sampler = threading.Thread(target=sample)
    sampler.start()
    step(policy, opt, b)
    done.set()
    sampler.join()
    return max(peak[0], current_rss_mib()) - base


def peak_memory(size, mode, batch, device, dtype) -> float:
    cmd = [sys.executable, __file__, "--_child", json.dumps([size, mode, batch, device, dtype])]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["tiny", "small"])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    ap.add_argument("--_child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        print(peak_memory_child(*json.loads(args._child)))
        return
    if args.threads:
        torch.set_num_threads(args.threads)

    print(f"device={args.device} dtype={args.dtype} batch={args.batch} steps={args.steps} (after {args.warmup} warm-up)")
    print(f"{'size':>6} | {'pi05 step s':>11} | {'tf step s':>9} | {'time ratio':>10} | {'pi05 MiB':>8} | {'tf MiB':>7} | {'mem ratio':>9}")
    for size in args.sizes:
        times = time_interleaved(size, args.batch, args.device, args.dtype, args.steps, args.warmup)
        t_base, t_tf = statistics.median(times["none"]), statistics.median(times["queries"])
        m_base = peak_memory(size, "none", args.batch, args.device, args.dtype)
        m_tf = peak_memory(size, "queries", args.batch, args.device, args.dtype)
        print(f"{size:>6} | {t_base:11.3f} | {t_tf:9.3f} | {t_tf / t_base:9.2f}x | {m_base:8.0f} | {m_tf:7.0f} | "
              f"{m_tf / max(m_base, 1e-9):8.2f}x")


if __name__ == "__main__":
    main()
