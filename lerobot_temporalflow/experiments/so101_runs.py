"""Train / evaluate on SO-101 through LeRobot's own CLIs (`lerobot-train`, `lerobot-eval`), offline action loss on
held-out episodes, and the quickstart (record -> label -> train -> eval -> flow picture -> report).

    python -m lerobot_temporalflow.experiments.so101_runs quickstart --out DIR   # record, label, train, eval, picture, report
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from lerobot_temporalflow.experiments.cli_runs import (
    VENV_BIN,
    parse_train_losses,
    run_logged,
    subprocess_env,
    tiny_train_argv,
)
from lerobot_temporalflow.experiments.statistics import wilson_interval
from lerobot_temporalflow.sim.so101_env import ENV_TYPE
from lerobot_temporalflow.temporal.history_modes import history_mode as _history_mode
from lerobot_temporalflow.video_backend import announce_video_backend, choose_video_backend

# `lerobot-eval` resolves --env.type while parsing, after importing lerobot_policy_* plugins. If the installed
# plugin does not import lerobot_temporalflow.sim.so101_env yet, run LeRobot's eval main after importing it.
_EVAL_SHIM = ("import sys, lerobot_temporalflow.sim.so101_env; from lerobot.scripts.lerobot_eval import main; "
              "sys.argv[0] = 'lerobot-eval'; main()")


def history_flags(history_mode: str, memory: tuple[int, int] | None = None) -> list[str]:
    """The `--policy.*` flags of an ablation row (configs/train/ablations.md) at the tiny preset. ``memory``:
    (memory_frames, memory_stride) of the pi05 + MEM rows (history_mode=mem); the tiny SigLIP has one layer, so
    MEM's space-time cadence is every layer."""
    flags = [f"--policy.history_mode={history_mode}"]
    if _history_mode(history_mode).memory != (memory is not None):
        raise ValueError(f"history_mode={history_mode!r} with memory={memory!r}: mem rows need (frames, stride)")
    if memory is not None:
        frames, stride = memory
        flags += ["--policy.use_visual_memory=true", f"--policy.memory_frames={frames}",
                  f"--policy.memory_stride={stride}", "--policy.memory_temporal_attention_every=1"]
    return flags


def train(dataset_root: Path, out_dir: Path, *, history_mode: str = "queries", steps: int = 300, batch_size: int = 8,
          seed: int = 0, lr: float | None = None, extra: list[str] = (), log: Path | None = None,
          memory: tuple[int, int] | None = None) -> dict:
    """`lerobot-train` the tiny temporalflow preset; returns the checkpoint dir, wall time and the last logged losses.
    ``memory`` = (frames, stride) with history_mode="mem": the pi05 + MEM baseline (see history_flags)."""
    dataset_root = Path(dataset_root).resolve()
    out_dir = Path(out_dir).resolve()
    cmd = tiny_train_argv(dataset_root, out_dir, steps=steps, batch_size=batch_size, seed=seed,
                          extra=[*history_flags(history_mode, memory), *extra])
    if lr is not None:
        cmd += [f"--policy.optimizer_lr={lr}"]
    log = log or out_dir.parent / f"{out_dir.name}.train.log"
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists (lerobot-train refuses to overwrite a run); remove it first")
    wall = run_logged(cmd, log)
    ckpt = out_dir / "checkpoints" / "last" / "pretrained_model"
    if not (ckpt / "model.safetensors").is_file():
        raise RuntimeError(f"lerobot-train finished but wrote no checkpoint at {ckpt}; see {log}")
    return {"checkpoint": str(ckpt), "train_s": wall, "log": str(log), "losses": parse_train_losses(log)}


def evaluate(checkpoint: Path, out_dir: Path, *, n_episodes: int = 50, seed: int = 100_000, episode_length: int = 100,
             batch_size: int = 1, log: Path | None = None, spawn_jitter: float | None = None) -> dict:
    """`lerobot-eval --env.type=so101_pickplace`; success rate with its 95 % Wilson interval. ``spawn_jitter``:
    `--env.spawn_jitter`, the scene distribution (None: the package's random scene)."""
    out_dir = Path(out_dir).resolve()
    args = [
        f"--policy.path={Path(checkpoint).resolve()}", "--policy.device=cpu", f"--env.type={ENV_TYPE}",
        f"--env.episode_length={episode_length}", f"--eval.n_episodes={n_episodes}", f"--eval.batch_size={batch_size}",
        "--eval.use_async_envs=false", f"--seed={seed}", f"--output_dir={out_dir}",
        *([f"--env.spawn_jitter={spawn_jitter}"] if spawn_jitter is not None else []),
    ]
    cmd = [str(VENV_BIN / "lerobot-eval"), *args] if _plugin_registers_env() else [sys.executable, "-c", _EVAL_SHIM,
                                                                                     *args]
    wall = run_logged(cmd, log or out_dir.parent / f"{out_dir.name}.eval.log")
    info = json.loads((out_dir / "eval_info.json").read_text())
    succ = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]  # lerobot 0.6.1 layout
    if len(succ) != n_episodes:
        raise RuntimeError(f"{out_dir}/eval_info.json lists {len(succ)} episodes, {n_episodes} were requested")
    k, n = sum(succ), len(succ)
    lo, hi = wilson_interval(k, n)
    return {"successes": k, "n": n, "success_rate": k / n, "wilson95": (lo, hi), "eval_s": wall,
            "video_dir": str(out_dir / "videos")}


def _plugin_registers_env() -> bool:
    code = ("from lerobot.utils.import_utils import register_third_party_plugins; register_third_party_plugins(); "
            "from lerobot.envs.configs import EnvConfig; "
            f"print('{ENV_TYPE}' in EnvConfig.get_known_choices())")
    out = subprocess.run([sys.executable, "-c", code], env=subprocess_env(), capture_output=True, text=True,
                         cwd="/")
    return out.stdout.strip().endswith("True")


def offline_action_loss(checkpoint: Path, dataset_root: Path, *, max_frames: int = 256, seed: int = 0,
                        batch_size: int = 16) -> float:
    """Mean flow-matching action loss (the training objective's action term) on a held-out dataset, with fixed noise
    and time draws so models are compared on identical samples."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    import lerobot_policy_temporalflow  # noqa: F401  registers the policy type

    from lerobot_temporalflow.dataset_hooks import training_delta_timestamps

    dataset_root = Path(dataset_root).resolve()
    cfg = PreTrainedConfig.from_pretrained(str(checkpoint))
    cfg.flow_loss_weight = 0.0  # the held-out set's action term only; flow labels are not needed
    meta_ds = LeRobotDataset(f"local/{dataset_root.name}", root=dataset_root, video_backend=choose_video_backend())
    ds = LeRobotDataset(f"local/{dataset_root.name}", root=dataset_root, video_backend=choose_video_backend(),
                        delta_timestamps=training_delta_timestamps(cfg, meta_ds.meta))
    policy = get_policy_class(cfg.type).from_pretrained(str(checkpoint), config=cfg)
    policy.eval()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    idx = np.linspace(0, len(ds) - 1, min(max_frames, len(ds))).astype(int)
    losses = []
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for a in range(0, len(idx), batch_size):
            batch = pre(torch.utils.data.default_collate([ds[int(i)] for i in idx[a: a + batch_size]]))
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=g)))  # same noise/time per batch
            per_sample, info = policy.forward(batch, reduction="none")
            losses.append(info["action_loss"] * len(per_sample))
    return float(sum(losses) / len(idx))


# ----------------------------------------------------------------------------------------------- quickstart
def quickstart(out="outputs/quickstart_so101", *, episodes: int = 12, steps: int = 100, eval_episodes: int = 1,
               seed: int = 0, lr: float = 5e-4, batch_size: int = 8) -> dict:
    """Record `episodes` demos, label them, train the tiny full model `steps` steps, lerobot-eval `eval_episodes`,
    draw observation.temporal_flow.8 over a frame, write report.md. Every stage is timed."""
    from lerobot_temporalflow.sim.so101 import label_so101_dataset, record_so101_dataset

    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    announce_video_backend()  # one line; LeRobot's torchcodec fallback warning is folded into it
    times, result = {}, {}
    t = time.perf_counter()
    rec = record_so101_dataset(out / "dataset", episodes, seed, overwrite=True)
    times["record"] = time.perf_counter() - t
    t = time.perf_counter()
    lab = label_so101_dataset(out / "dataset", num_workers=min(2, os.cpu_count() or 1))
    times["label"] = time.perf_counter() - t
    t = time.perf_counter()
    run_dir = out / "train"
    if run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    tr = train(out / "dataset", run_dir, history_mode="queries", steps=steps, seed=seed, lr=lr, batch_size=batch_size,
               extra=["--policy.scheduler_decay_lr=1e-5"])
    times["train"] = time.perf_counter() - t
    t = time.perf_counter()
    ev = evaluate(tr["checkpoint"], out / "eval", n_episodes=eval_episodes)
    times["eval"] = time.perf_counter() - t
    t = time.perf_counter()
    from lerobot_temporalflow.viz.flow_field import draw_dataset_flow

    picture = draw_dataset_flow(out / "dataset", out / "flow_field.png")
    times["picture"] = time.perf_counter() - t
    losses = tr["losses"]
    first, last = (losses[0], losses[-1]) if losses else ({}, {})
    lo, hi = ev["wilson95"]
    lines = [
        "# SO-101 quickstart", "",
        f"- dataset: `{out / 'dataset'}` ({rec.num_episodes} episodes, {rec.mean_length:.1f} frames each; scripted "
        f"controller {rec.successes}/{rec.attempts} successful)",
        f"- labels: sidecar `{lab.store}` (valid patches: see its manifest)",
        f"- checkpoint: `{tr['checkpoint']}` ({steps} steps, log `{tr['log']}`)",
        f"- loss: first logged {first.get('loss', float('nan')):.4f} -> last {last.get('loss', float('nan')):.4f}",
        f"- lerobot-eval: {ev['successes']}/{ev['n']} successes (95 % Wilson [{lo:.2f}, {hi:.2f}]), videos "
        f"`{ev['video_dir']}`",
        f"- flow picture: `{picture}`", "", "| stage | seconds |", "|---|---|",
        *(f"| {k} | {v:.1f} |" for k, v in times.items()), f"| total | {sum(times.values()):.1f} |", "",
    ]
    (out / "report.md").write_text("\n".join(lines))
    print("\n".join(lines))
    result.update(times=times, recording=rec, train=tr, eval=ev, picture=str(picture), report=str(out / "report.md"))
    return result


# ----------------------------------------------------------------------------------------------- CLI
def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m lerobot_temporalflow.experiments.so101_runs",
                                description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("quickstart", help="record, label, train, eval, draw (see quickstart())")
    q.add_argument("--out", type=Path, default=Path("outputs/quickstart_so101"))
    q.add_argument("--episodes", type=int, default=12)
    q.add_argument("--steps", type=int, default=100)
    q.add_argument("--eval-episodes", type=int, default=1)
    a = p.parse_args(argv)
    quickstart(a.out, episodes=a.episodes, steps=a.steps, eval_episodes=a.eval_episodes)


if __name__ == "__main__":
    main()
