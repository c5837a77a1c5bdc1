"""SO-101 pick-and-place, where history decides: pi05 (history_mode=none) vs multi_frame vs pi05 + LeRobot's MEM
visual memory (history_mode=mem, our 15-tick window and MEM's default 6 frames x 1 s) vs TemporalFlow (queries).

Same scripted demonstrations, same training budget (steps, batch, lr, seed) and the same lerobot-eval seeds for all
tiny models; reports success with a 95 % Wilson interval and the offline action loss on held-out episodes.

    python examples/so101_experiment.py                       # defaults: 50 demos, 2000 steps, 50 eval episodes
    python examples/so101_experiment.py --train-episodes 20 --steps 80 --eval-episodes 10   # ~40 min on 2 CPU cores (3 rows)
    python examples/so101_experiment.py --models 'pi05 (none)' 'pi05+MEM 3x8 (t-16, t-8, t)' 'TemporalFlow (queries)'

Writes outputs/so101_experiment/report.md (the markdown table, also printed) and results.json. A run that was
stopped goes on with --resume: the labelled datasets are kept, and each row whose runs/<row>/row.json was measured
with the same settings is read back instead of trained again (a row killed mid-training starts again).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from lerobot_temporalflow.sim.so101 import (RECORDING_META, label_so101_dataset, record_so101_dataset,
                                            recorded_spawn_jitter)
from lerobot_temporalflow.sim.so101_env import FPS
from lerobot_temporalflow.experiments.cli_runs import finished_result
from lerobot_temporalflow.experiments.so101_runs import evaluate, offline_action_loss, train
from lerobot_temporalflow.video_backend import announce_video_backend

MODELS = {  # row name -> (history_mode, MEM (memory_frames, memory_stride) or None); tiny preset for all
    "pi05 (none)": ("none", None),
    "multi_frame": ("multi_frame", None),
    "pi05+MEM 3x8 (t-16, t-8, t)": ("mem", (3, 8)),  # our window on every camera
    "pi05+MEM 6x1s (MEM default)": ("mem", (6, FPS)),  # six observations one second apart (configs/train/ablations.md)
    "TemporalFlow (queries)": ("queries", None),
}


def run_name(mode: str, memory) -> str:
    return mode if memory is None else f"mem{memory[0]}x{memory[1]}"


def row_settings(a, name: str) -> dict:
    """What a finished row was measured with: --resume reads it back only when all of this matches."""
    return {"model": name, "steps": a.steps, "batch_size": a.batch_size, "lr": a.lr, "seed": a.seed,
            "eval_episodes": a.eval_episodes, "episode_length": a.episode_length, "eval_seed": a.eval_seed,
            "spawn_jitter": a.spawn_jitter}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("outputs/so101_experiment"))
    p.add_argument("--train-episodes", type=int, default=50)
    p.add_argument("--heldout-episodes", type=int, default=5)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=5e-4, help="from scratch, the tiny backbone needs more than pi05's 2.5e-5")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--episode-length", type=int, default=100, help="eval step limit (the demos take 44-55 steps)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-seed", type=int, default=100_000)
    p.add_argument("--models", nargs="*", default=list(MODELS), choices=list(MODELS))
    p.add_argument("--reuse-data", action="store_true", help="keep recorded/labelled datasets from a previous run")
    p.add_argument("--resume", action="store_true",
                   help="go on with a stopped run: --reuse-data, and rows finished with the same settings are kept")
    p.add_argument("--spawn-jitter", type=float, default=None,
                   help="scene difficulty: block and goal within this many metres of the fixed scene (0: fixed) for "
                        "the demos and lerobot-eval; default: anywhere in the package's sampling box")
    a = p.parse_args(argv)
    a.reuse_data = a.reuse_data or a.resume
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    announce_video_backend()
    t_start = time.perf_counter()

    train_root, held_root = out / "data" / "so101_train", out / "data" / "so101_heldout"
    rec = {}
    for root, n, seed in ((train_root, a.train_episodes, a.seed), (held_root, a.heldout_episodes, a.seed + 1)):
        if a.reuse_data and (root / "temporal_flow" / "manifest.json").is_file():
            recorded = recorded_spawn_jitter(root)
            if recorded != a.spawn_jitter:  # demos and eval must share the scene distribution
                raise SystemExit(f"--reuse-data: {root} was recorded with spawn_jitter={recorded} "
                                 f"({RECORDING_META}), but this run evaluates --spawn-jitter {a.spawn_jitter}")
            continue
        t = time.perf_counter()
        r = record_so101_dataset(root, n, seed, overwrite=True,  # different seeds: held-out scenes are new
                                 spawn_jitter=a.spawn_jitter)
        label_so101_dataset(root, num_workers=2)
        rec[root.name] = {"report": str(r), "seconds": time.perf_counter() - t, "success_rate": r.success_rate}
        print(r)

    rows = []
    for name in a.models:
        mode, memory = MODELS[name]
        run = out / "runs" / run_name(mode, memory)
        done = run / "row.json"
        if a.resume and (kept := finished_result(done, row_settings(a, name), name)) is not None:
            rows.append(kept)
            continue
        shutil.rmtree(run, ignore_errors=True)
        shutil.rmtree(out / "eval" / run_name(mode, memory), ignore_errors=True)
        tr = train(train_root, run, history_mode=mode, memory=memory, steps=a.steps, batch_size=a.batch_size,
                   seed=a.seed, lr=a.lr, extra=["--policy.scheduler_decay_lr=1e-5"])
        loss = offline_action_loss(tr["checkpoint"], held_root, seed=a.seed)
        ev = evaluate(tr["checkpoint"], out / "eval" / run_name(mode, memory), n_episodes=a.eval_episodes,
                      seed=a.eval_seed, episode_length=a.episode_length, spawn_jitter=a.spawn_jitter)
        last = tr["losses"][-1] if tr["losses"] else {}
        rows.append({"model": name, "history_mode": mode, "memory": memory, **ev, "heldout_action_loss": loss,
                     "train_loss_last": last.get("loss"), "train_s": tr["train_s"], "checkpoint": tr["checkpoint"],
                     "settings": row_settings(a, name)})
        done.write_text(json.dumps(rows[-1], indent=1, default=str))  # written last: a killed row has none
        print(rows[-1])
        (out / "results.json").write_text(json.dumps({"args": vars(a) | {"out": str(out)}, "recording": rec,
                                                      "rows": rows}, indent=1, default=str))

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    # Count what was used, not what was asked for: --reuse-data keeps the datasets of an earlier run.
    n_train, n_held = (LeRobotDatasetMetadata(f"local/{r.name}", root=r).total_episodes for r in (train_root, held_root))
    lines = [
        "# SO-101 pick-and-place: does history help?", "",
        f"Tiny presets, {n_train} scripted training demos + {n_held} held out, {a.steps} steps x batch "
        f"{a.batch_size}, lr {a.lr}, seed {a.seed}; lerobot-eval --env.type=so101_pickplace, {a.eval_episodes} "
        f"episodes (seeds from {a.eval_seed}), {a.episode_length}-step limit, spawn_jitter {a.spawn_jitter}. "
        f"Total wall {(time.perf_counter() - t_start) / 60:.1f} min.", "",
        "| model | success | 95 % Wilson | held-out action loss | last train loss | train s |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["wilson95"]
        lines.append(f"| {r['model']} | {r['successes']}/{r['n']} ({100 * r['success_rate']:.0f} %) | "
                     f"[{100 * lo:.0f}, {100 * hi:.0f}] % | {r['heldout_action_loss']:.4f} | "
                     f"{r['train_loss_last'] if r['train_loss_last'] is not None else float('nan'):.4f} | "
                     f"{r['train_s']:.0f} |")
    text = "\n".join(lines) + "\n"
    (out / "report.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
