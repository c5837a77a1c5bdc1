"""The full-size (pi0.5: PaliGemma gemma_2b + SigLIP So400m + gemma_300m expert) code path, run once on CPU with random
weights; not in CI. Per stage it prints wall time, the process's peak RSS in that stage (VmHWM, reset between
stages through /proc/self/clear_refs) and what the machine had available before it.

  1. LeRobot's own PI05Policy at full size, random weights -> PI05Policy.save_pretrained (a pi0.5 checkpoint)
  2. TemporalFlowPolicy(model_size=full, init_from_pi05=<that checkpoint>): every backbone tensor equal to the
     checkpoint's afterwards, the temporal ones fresh and listed
  3. one select_action through the processor with a short prompt (built-in char tokenizer: PaliGemma's is gated)
  4. one forward + backward at batch 1 with gradient checkpointing, if the machine has room (else the estimate)

    python benchmarks/full_size_smoke.py --dtype bfloat16 [--dtype float32] [--skip-backward] [--model-size tiny]

A stage that needs more than MemAvailable (minus a margin for the machine's other users) is skipped with its
estimate instead of being attempted.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

HEAD = "observation.images.head"
STATE_DIM = ACTION_DIM = 7
GiB = 2**30


def _status(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1]) * 1024
    raise KeyError(field)


def mem_available() -> int:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable"):
                return int(line.split()[1]) * 1024
    raise KeyError("MemAvailable")


@contextmanager
def stage(name: str, rows: list):
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # resets VmHWM to the current RSS (Linux >= 4.0)
    avail, rss0 = mem_available(), _status("VmRSS")
    t0 = time.perf_counter()
    yield
    dt, peak = time.perf_counter() - t0, _status("VmHWM")
    rows.append((name, dt, peak, rss0, avail))
    print(f"[{name}] {dt:7.1f} s  peak RSS {peak / GiB:6.2f} GiB (started at {rss0 / GiB:.2f}; machine had "
          f"{avail / GiB:.1f} GiB available)", flush=True)


def features():
    from lerobot.configs.types import FeatureType, PolicyFeature

    return ({HEAD: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
             "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
            {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))})


@contextmanager
def default_dtype(dtype: str):
    """Build the modules directly in `dtype`. PI05Pytorch builds in float32 and then casts (to_bfloat16_for_selected_
    params): 15.4 GiB at full size (--estimate), against 8.7 GiB for the bf16 result. pi05's cast still runs
    afterwards and puts the vision tower and norms back in float32, so the layout is LeRobot's. (On the shared 24 GB
    development machine neither fitted next to the other jobs: stopped inside PI05Policy(...) at RSS 13 GiB the
    float32 way and 12.1 GiB this way, with 1.5 GiB left.)"""
    before = torch.get_default_dtype()
    torch.set_default_dtype(getattr(torch, dtype))
    try:
        yield
    finally:
        torch.set_default_dtype(before)


def lerobot_layout(policy):
    """After a build under default_dtype: what pi05 leaves in float32 outside the cast backbone (action/time
    projections, our temporal modules) back in float32, as a float32 build + pi05's cast would have them."""
    for name, module in policy.model.named_children():
        if name != "paligemma_with_expert":
            module.float()
    return policy


def build_pi05(size: str, dtype: str):
    """LeRobot's PI05Policy, built at `size` (sized_pi05 makes PI05Pytorch build the preset; full is pi05 itself)."""
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from lerobot_temporalflow.backbone import sized_pi05

    inp, out = features()
    cfg = PI05Config(device="cpu", dtype=getattr(torch, dtype), push_to_hub=False, chunk_size=16, n_action_steps=16,
                     input_features=inp, output_features=out)
    with sized_pi05(size, cfg.paligemma_variant, cfg.action_expert_variant), default_dtype(dtype):
        return lerobot_layout(PI05Policy(cfg))


def build_temporalflow(size: str, dtype: str, init_from, **kw):
    from lerobot_temporalflow import TemporalFlowConfig, TemporalFlowPolicy
    from lerobot_temporalflow.configuration_temporalflow import CHAR_TOKENIZER
    from lerobot_temporalflow.tokenization import prompt_budget

    inp, out = features()
    cfg = TemporalFlowConfig(model_size=size, dtype=getattr(torch, dtype), device="cpu", push_to_hub=False,
                             chunk_size=16, history_camera=HEAD, tokenizer_name=CHAR_TOKENIZER,
                             tokenizer_max_length=prompt_budget(["pick up the cube"], STATE_DIM),
                             num_inference_steps=2, input_features=inp,
                             output_features=out, **kw)
    with default_dtype(dtype):
        policy = lerobot_layout(TemporalFlowPolicy(cfg))
    # the warm start TemporalFlowPolicy.__init__ runs for init_from_pi05 (modeling_temporalflow.py), called after the
    # layout so that the float32 projections load from the checkpoint at full precision
    new_keys = policy.load_pi05_backbone(init_from) if init_from is not None else []
    policy.config.init_from_pi05 = None if init_from is None else str(init_from)
    return policy, new_keys


def check_warm_start(policy, ckpt: Path, new_keys: list[str]) -> int:
    """Every tensor of the pi05 checkpoint equals the policy's (one tensor in memory at a time); the rest of the
    policy is exactly the fresh temporal modules."""
    from safetensors import safe_open

    own = policy.state_dict()
    seen = set()
    with safe_open(str(ckpt / "model.safetensors"), framework="pt") as f:
        for k in f.keys():
            key = k if k.startswith("model.") else f"model.{k}"
            if not torch.equal(own[key], f.get_tensor(k).to(own[key].dtype)):
                raise AssertionError(f"backbone tensor {key} differs from the pi05 checkpoint after init_from_pi05")
            seen.add(key)
    fresh = sorted(set(own) - seen)
    assert fresh == sorted(new_keys) and all(k.startswith("model.temporal.") for k in fresh), fresh[:5]
    return len(seen)


def stats():
    z, o = torch.zeros(STATE_DIM), torch.ones(STATE_DIM)
    return {"observation.state": {"mean": z, "std": o, "min": -o, "max": o, "q01": -o, "q99": o},
            "action": {"mean": z, "std": o, "min": -o, "max": o, "q01": -o, "q99": o}}


def rows_select(policy, dtype: str, rows: list):
    """One select_action through our processor (tokenizer included) with a short prompt; returns the processor."""
    from lerobot_temporalflow.processor_temporalflow import make_temporalflow_pre_post_processors

    pre, post = make_temporalflow_pre_post_processors(policy.config, stats())
    g = torch.Generator().manual_seed(0)
    obs = {HEAD: torch.rand(3, 224, 224, generator=g), "observation.state": torch.rand(STATE_DIM, generator=g),
           "task": "pick up the cube"}
    policy.eval()
    with stage(f"{dtype}: select_action (short prompt)", rows):
        with torch.inference_mode():
            action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, ACTION_DIM) and torch.isfinite(action).all(), action
    print(f"    action {tuple(action.shape)}: {[round(float(a), 3) for a in action[0]]}")
    policy.reset()
    return pre


def run(size: str, dtype: str, backward: bool, workdir: Path, margin: float):
    rows = []
    n_params = None
    ckpt = workdir / f"pi05_{size}_{dtype}"
    with stage(f"{dtype}: build PI05Policy ({size})", rows):
        pi05 = build_pi05(size, dtype)
        n_params = sum(p.numel() for p in pi05.parameters())
        n_bytes = sum(p.numel() * p.element_size() for p in pi05.parameters())
    print(f"    {n_params / 1e9:.3f} B parameters, {n_bytes / GiB:.2f} GiB of weights in {dtype} "
          f"(pi05 keeps the vision tower and norms in float32)")
    with stage(f"{dtype}: PI05Policy.save_pretrained", rows):
        pi05.save_pretrained(ckpt)
    del pi05
    gc.collect()
    need = 2 * n_bytes  # the policy + the checkpoint's state dict while it loads (load_pi05_backbone)
    if need > mem_available() - margin:
        print(f"    skipped warm start: needs ~{need / GiB:.1f} GiB (the policy + the checkpoint's state dict), "
              f"{mem_available() / GiB:.1f} GiB available; select_action on random temporalflow weights instead")
        with stage(f"{dtype}: TemporalFlowPolicy (random weights)", rows):
            policy, _ = build_temporalflow(size, dtype, None)
        rows_select(policy, dtype, rows)
        return rows
    with stage(f"{dtype}: TemporalFlowPolicy(init_from_pi05)", rows):
        policy, logged = build_temporalflow(size, dtype, ckpt)
        gc.collect()
    with stage(f"{dtype}: check every backbone tensor", rows):
        n = check_warm_start(policy, ckpt, logged)
    n_new = sum(p.numel() for k, p in policy.named_parameters() if k.startswith("model.temporal."))
    print(f"    {n} backbone tensors equal the checkpoint; {len(logged)} fresh temporal tensors "
          f"({n_new / 1e6:.1f} M parameters): {sorted({k.split('.')[2] + '.' + k.split('.')[3] for k in logged})}")
    dtypes = sorted({str(p.dtype) for k, p in policy.named_parameters() if k.startswith("model.temporal.")})
    print(f"    temporal parameter dtypes: {dtypes}")

    pre = rows_select(policy, dtype, rows)
    g = torch.Generator().manual_seed(1)

    if not backward:
        return rows
    need = 2 * n_bytes + 3 * GiB  # gradients as large as the weights, checkpointed activations at batch 1
    if need > mem_available() + _status("VmRSS") - margin:
        print(f"    skipped forward+backward: needs ~{need / GiB:.1f} GiB in this process (weights + gradients + "
              f"activations), {(mem_available() + _status('VmRSS')) / GiB:.1f} GiB reachable")
        return rows
    policy.train()
    policy.model.gradient_checkpointing_enable()
    batch = {HEAD: torch.rand(1, 3, 3, 224, 224, generator=g), f"{HEAD}_is_pad": torch.zeros(1, 3, dtype=torch.bool),
             "observation.state": torch.rand(1, STATE_DIM, generator=g), "task": ["pick up the cube"],
             "action": torch.rand(1, 16, ACTION_DIM, generator=g), "action_is_pad": torch.zeros(1, 16, dtype=torch.bool)}
    for rho in (8, 15):
        batch[f"observation.temporal_flow.{rho}"] = torch.randn(1, 16, 16, 2, generator=g) * 0.02
        batch[f"observation.temporal_flow.{rho}_mask"] = (torch.rand(1, 16, 16, generator=g) > 0.7).float()
    batch = pre(batch)
    with stage(f"{dtype}: forward + backward, batch 1, gradient checkpointing", rows):
        loss, info = policy.forward(batch)
        loss.backward()
    grads = sum(p.grad is not None for p in policy.parameters())
    assert torch.isfinite(loss), info
    print(f"    loss {float(loss):.4f} (action {info['action_loss']:.4f}, flow {info['flow_loss']:.5f}); "
          f"{grads} parameters got a gradient")
    return rows


def estimate(size: str, dtype: str):
    """Exact weight bytes by dtype of pi05 and temporalflow at `size`, built on the meta device (no memory), and
    what each stage needs from them."""
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch

    from lerobot_temporalflow import TemporalFlowConfig
    from lerobot_temporalflow.backbone import sized_pi05
    from lerobot_temporalflow.configuration_temporalflow import CHAR_TOKENIZER
    from lerobot_temporalflow.temporal_model import TemporalFlowPytorch

    inp, out = features()
    pcfg = PI05Config(device="cpu", dtype=getattr(torch, dtype), input_features=inp, output_features=out)
    tcfg = TemporalFlowConfig(model_size=size, dtype=getattr(torch, dtype), device="cpu", history_camera=HEAD,
                              tokenizer_name=CHAR_TOKENIZER, input_features=inp, output_features=out)
    with torch.device("meta"):
        with sized_pi05(size, pcfg.paligemma_variant, pcfg.action_expert_variant):
            pi05 = PI05Pytorch(pcfg)
        tf = TemporalFlowPytorch(tcfg)
    for name, m in (("pi05", pi05), ("temporalflow", tf)):
        by = {}
        for p in m.parameters():
            by[str(p.dtype)] = by.get(str(p.dtype), 0) + p.numel()
        total = sum(p.numel() * p.element_size() for p in m.parameters())
        print(f"    {name} {size} {dtype}: " + ", ".join(f"{n / 1e9:.3f} B {d}" for d, n in by.items())
              + f" = {total / GiB:.2f} GiB of weights")
    w = sum(p.numel() * p.element_size() for p in tf.parameters())
    w32 = sum(p.numel() for p in pi05.parameters()) * 4
    print(f"    needs (weights only, + activations): build in LeRobot's way (float32, then pi05's cast) "
          f"{w32 / GiB:.1f} GiB; init_from_pi05 (policy + the checkpoint's state dict) {2 * w / GiB:.1f} GiB; "
          f"forward+backward (weights + gradients) {2 * w / GiB:.1f} GiB; + AdamW (two float32 moments) "
          f"{(2 * w + 8 * sum(p.numel() for p in tf.parameters())) / GiB:.1f} GiB")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model-size", default="full", choices=("full", "small", "tiny"))
    p.add_argument("--dtype", action="append", choices=("bfloat16", "float32"), default=None)
    p.add_argument("--skip-backward", action="store_true")
    p.add_argument("--workdir", type=Path, default=None, help="where the pi05 checkpoint is written (default: a temp dir)")
    p.add_argument("--margin-gib", type=float, default=3.0, help="memory left to the machine's other users")
    p.add_argument("--estimate", action="store_true", help="only the exact weight sizes (meta device) and estimates")
    args = p.parse_args()
    if args.estimate:
        for dtype in args.dtype or ["bfloat16", "float32"]:
            estimate(args.model_size, dtype)
        return
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        for dtype in args.dtype or ["bfloat16"]:
            run(args.model_size, dtype, not args.skip_backward, Path(tmp), args.margin_gib * GiB)
            gc.collect()


if __name__ == "__main__":
    main()
