"""Per-replan latency of pi05, temporalflow ``naive`` and temporalflow ``async`` (paper §III-D eq. latency, §IV-D,
plus our background VLM pass of the history frames), and of pi05 + LeRobot's MEM visual memory (history_mode=mem:
3 frames x stride 8, our window, and MEM's default 6 frames x stride 30), all at the same size in the same run.

One run, one model size, random weights (latency does not depend on them). Components, each the median of
``--reps`` timed calls at batch 1 with the history features already at hand:

  T_vision  SigLIP+projector encodes of the current frames (every camera; P_std's images)
  T_frame   one history-frame encode (what naive adds twice per replan)
  T_pass    one history frame's background VLM pass in its role (prepare_history_frame; async's worker, per frame)
  T_joint   the prefix/KV pass of the full temporalflow prefix, without its image encodes (naive)
  T_joint_cached  the prefix pass over P_std + queries on top of the frames' cached K/V, without image encodes (async)
  T_joint_pi05    pi05's prefix pass (P_std only), without image encodes
  T_action  the denoising loop (num_inference_steps expert passes)
  T_mem3 / T_mem6  MEM's video encodes of every camera at 3 / 6 frames (what MEM pays instead of T_vision, every
            replan: its space-time SigLIP layers mix the frames, so no per-frame cache can stand in for them)

Then each policy runs an episode through ``select_action`` every control step (so frames flow through the cache)
with a sleep of ``--control-dt`` seconds after each step standing in for the robot executing the action: the async
worker's encodes overlap it. The replanning calls after ``--warmup`` replans are timed (15 by default).

Targets (issue 16): async / pi05 <= 1.10 and async / (T_vision + T_joint_cached + T_action) <= 1.05. The worker's
work per replan is 2 (T_frame + T_pass); the table at the end sets it against a 16-step chunk's execution time at
10 / 20 / 30 Hz. A frame read as V8 arrives 8 ticks before its replan, so the background work fits while
T_frame + T_pass <= 8 / rate.

  python benchmarks/inference_latency.py --model-size tiny
  python benchmarks/inference_latency.py --model-size small
  python benchmarks/inference_latency.py --model-size full --device cuda --dtype bfloat16   # GPU
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import torch

HEAD, WRIST, STATE_DIM = "observation.images.head", "observation.images.wrist", 6


MEM_EVERY = {"tiny": 1, "small": 4, "full": 4}  # MEM's space-time cadence: pi05's 4 where the tower is that deep
MEM = {"pi05+MEM 3x8": (3, 8), "pi05+MEM 6x30": (6, 30)}  # row -> (memory_frames, memory_stride)


def build(model_size: str, history_mode: str, history_cache: str, device: str, dtype: str, seed: int = 0,
          memory: tuple[int, int] | None = None):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_temporalflow import TemporalFlowConfig, TemporalFlowPolicy, make_temporalflow_pre_post_processors
    from lerobot_temporalflow.tokenization import prompt_budget

    mem = {} if memory is None else dict(use_visual_memory=True, memory_frames=memory[0], memory_stride=memory[1],
                                         memory_temporal_attention_every=MEM_EVERY[model_size])
    cfg = TemporalFlowConfig(
        model_size=model_size, history_mode=history_mode, history_cache=history_cache, device=device,
        dtype=getattr(torch, dtype), **mem,
        push_to_hub=False, chunk_size=16, n_action_steps=16, history_camera=HEAD, num_inference_steps=10,
        tokenizer_max_length=prompt_budget(["push the square"], STATE_DIM),  # the task and any state fit (64)
        input_features={HEAD: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
                        WRIST: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (STATE_DIM,))},
    )
    torch.manual_seed(seed)
    policy = TemporalFlowPolicy(cfg).to(device).eval()
    pre, _ = make_temporalflow_pre_post_processors(cfg, dataset_stats=None)
    return policy, pre


def observations(pre, steps: int, device: str):
    """Preprocessed single-env observations (preprocessing is not part of the replan latency)."""
    out = []
    for s in range(steps):
        g = torch.Generator().manual_seed(s)
        raw = {HEAD: torch.rand(1, 3, 224, 224, generator=g), WRIST: torch.rand(1, 3, 224, 224, generator=g),
               "observation.state": torch.rand(1, STATE_DIM, generator=g), "task": ["push the square"]}
        out.append({k: v.to(device) if torch.is_tensor(v) else v for k, v in pre(raw).items()})
    return out


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed(fn, reps: int, device: str) -> float:
    """Median seconds of fn() over reps calls (after one untimed call)."""
    fn()
    times = []
    for _ in range(reps):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


@torch.no_grad()
def components(policy, batch, reps: int, device: str) -> dict[str, float]:
    from lerobot_temporalflow.modeling_temporalflow import to_siglip_input
    from lerobot_temporalflow.temporal_model import History

    model, cfg = policy.model, policy.config
    frame = to_siglip_input(batch[HEAD], cfg.image_resolution)
    feats = model.embed_history_frame(frame)
    # every history frame is the current one: (1, N, D) -> (1, H, N, D), all valid
    history = History(torch.stack([feats] * len(cfg.history_frame_offsets), 1),
                      torch.zeros(1, len(cfg.history_frame_offsets), dtype=torch.bool, device=device))
    inputs = replace(policy.model_inputs(batch), history=history)  # a single frame: the history is ours
    t_frame = timed(lambda: model.embed_history_frame(frame), reps, device)
    t_vision = timed(lambda: [model.paligemma_with_expert.embed_image(img) for img in inputs.images], reps, device)
    t_prefix = timed(lambda: model.encode_prefix(inputs), reps, device)
    prepared = [model.prepare_history_frame(feats, rho) for rho in cfg.history_frame_offsets]
    t_pass = timed(lambda: model.prepare_history_frame(feats, cfg.history_frame_offsets[0]), reps, device)
    t_cached = timed(lambda: model.encode_prefix_cached(inputs, prepared), reps, device)
    t_std = timed(lambda: pi05_prefix_pass(model, inputs), reps, device)
    noise = model.sample_noise((1, cfg.chunk_size, cfg.max_action_dim), inputs.tokens.device)
    t_sample = timed(lambda: model.sample_actions(inputs, noise=noise), reps, device)
    return {"T_vision": t_vision, "T_frame": t_frame, "T_pass": t_pass, "T_joint": t_prefix - t_vision,
            "T_joint_cached": t_cached - t_vision, "T_joint_pi05": t_std - t_vision, "T_action": t_sample - t_prefix}


def pi05_prefix_pass(model, inputs):
    """pi05's prefix/KV pass over P_std alone (modeling_pi05.py sample_actions), on the temporal model's weights."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

    embs, pads, att = model.embed_prefix(inputs.images, inputs.image_masks, inputs.tokens, inputs.token_masks)
    model.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"  # noqa: SLF001
    return model.paligemma_with_expert.forward(
        attention_mask=prepare_attention_masks_4d(make_att_2d_masks(pads, att)),
        position_ids=torch.cumsum(pads, dim=1) - 1, past_key_values=None, inputs_embeds=[embs, None], use_cache=True,
    )


@torch.no_grad()
def mem_vision(policy, batch, reps: int, device: str) -> float:
    """MEM's per-replan vision cost: every camera's memory_frames through pi05's video path (_embed_one_image)."""
    frames = policy.config.memory_frames
    stacked = {**batch, **{k: batch[k][:, None].expand(-1, frames, *batch[k].shape[1:])
                           for k in policy.config.image_features}}
    images, img_masks = policy._preprocess_images(stacked)
    assert all(img.ndim == 5 for img in images)
    return timed(lambda: [policy.model._embed_one_image(i, m) for i, m in zip(images, img_masks, strict=True)],
                 reps, device)


@torch.no_grad()
def replan_latencies(policies: dict, batches, warmup: int, replans: int, control_dt: float, device: str):
    """Per-replan select_action seconds of each policy. The policies run in lockstep (each control step calls
    every policy once, then sleeps control_dt), so load from other processes on a shared machine hits all alike."""
    for policy in policies.values():
        policy.reset()
    n = 16
    times = {name: [] for name in policies}
    for step, batch in enumerate(batches[: (warmup + replans) * n]):
        for name, policy in policies.items():
            sync(device)
            t0 = time.perf_counter()
            policy.select_action(batch)
            sync(device)
            if step % n == 0 and step // n >= warmup:
                times[name].append(time.perf_counter() - t0)
        time.sleep(control_dt)  # the robot executes this step's action; the async worker encodes meanwhile
    for policy in policies.values():
        cache = policy.history_cache
        if cache is not None and cache.mode == "async":
            # after the episode start, every history frame (and its VLM pass) must have come from the worker
            assert cache.encodes_on_critical_path <= 1 and cache.prepares_on_critical_path == 0, cache.summary()
        policy.close()
    return times


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model-size", default="tiny", choices=["tiny", "small", "full"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--replans", type=int, default=15)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--reps", type=int, default=9, help="timed calls per component")
    p.add_argument("--control-dt", type=float, default=None,
                   help="seconds per executed step (default: (T_frame + T_pass) / 4, so the worker keeps up)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 leaves a core for the worker)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    policies = {
        "pi05 (history_mode=none)": build(args.model_size, "none", "async", args.device, args.dtype),
        "temporalflow naive": build(args.model_size, "queries", "naive", args.device, args.dtype),
        "temporalflow async": build(args.model_size, "queries", "async", args.device, args.dtype),
        **{name: build(args.model_size, "mem", "async", args.device, args.dtype, memory=m) for name, m in MEM.items()},
    }
    tf_policy, pre = policies["temporalflow async"]
    batches = observations(pre, (args.warmup + args.replans) * 16, args.device)
    comp = components(tf_policy, batches[0], args.reps, args.device)
    for name, (frames, _) in MEM.items():
        comp[f"T_mem{frames}"] = mem_vision(policies[name][0], batches[0], args.reps, args.device)
    worker_frame = comp["T_frame"] + comp["T_pass"]  # the worker's work per history frame (async)
    dt = args.control_dt if args.control_dt is not None else max(worker_frame / 4, 0.002)

    runs = replan_latencies({k: v[0] for k, v in policies.items()}, batches, args.warmup, args.replans, dt,
                            args.device)
    lat = {name: statistics.median(t) for name, t in runs.items()}

    ms = lambda s: f"{1000 * s:9.2f} ms"  # noqa: E731
    print(f"\nmodel_size={args.model_size} device={args.device} dtype={args.dtype} threads={args.threads} "
          f"replans={args.replans} (after {args.warmup} warm-up) control_dt={1000 * dt:.1f} ms")
    for k, v in comp.items():
        print(f"  {k:<28}{ms(v)}")
    for k, v in lat.items():
        print(f"  {k:<28}{ms(v)}   (median per-replan select_action)")
    budget = comp["T_vision"] + comp["T_joint_cached"] + comp["T_action"]
    naive, async_, pi05 = lat["temporalflow naive"], lat["temporalflow async"], lat["pi05 (history_mode=none)"]
    print(f"  async / pi05                        = {async_ / pi05:.3f}   (target <= 1.10)")
    print(f"  naive / pi05                        = {naive / pi05:.3f}")
    print(f"  async / (T_vision+T_joint_cached+T_action) = {async_ / budget:.3f}   (target <= 1.05)")
    print(f"  T_joint_cached / T_joint_pi05       = {comp['T_joint_cached'] / comp['T_joint_pi05']:.3f}")
    print("  async worker per replan = 2 (T_frame + T_pass) = "
          f"{ms(2 * worker_frame).strip()} against a 16-step chunk's execution time:")
    for rate in (10, 20, 30):
        chunk = 16 / rate
        fits = worker_frame <= 8 / rate
        print(f"    {rate:>2} Hz: chunk {ms(chunk).strip():>10}  worker/chunk = {2 * worker_frame / chunk:.3f}  "
              f"{'fits' if fits else 'does NOT fit (V8 arrives 8 ticks before its replan)'}")
    print(f"  background work fits up to {8 / worker_frame:.1f} Hz at this size/device")
    for name, (frames, _) in MEM.items():
        extra = (lat[name] - pi05) / (comp[f"T_mem{frames}"] - comp["T_vision"])
        print(f"  {name:<14} / pi05 = {lat[name] / pi05:.3f}   / async = {lat[name] / async_:.3f}   "
              f"(MEM - pi05) / (T_mem{frames} - T_vision) = {extra:.3f}")


if __name__ == "__main__":
    main()
