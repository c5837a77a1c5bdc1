"""ALOHA (two arms) end to end, offline, on CPU (`make aloha-quickstart`): scripted bimanual demos of gym-aloha's
transfer-cube task as a LeRobotDataset v3 in the public lerobot/aloha_sim_* layout -> flow labels of both arms
(configs/embodiments/aloha_top.yaml) -> `lerobot-train --policy.type=temporalflow` (tiny preset) ->
`lerobot-eval --env.type=aloha --env.task=AlohaTransferCube-v0` -> a flow picture with each arm's arrows in its own
colour -> report.md. Every stage is timed.

    python examples/aloha_quickstart.py --out outputs/aloha_quickstart --episodes 4 --steps 100 --eval-episodes 1

Software rendering is the cost here: gym-aloha's env renders three 640x480 cameras per step, so the evaluation
episode is cut to --eval-length steps (a 200-step demo completes the hand-over after ~160), and the demos are
recorded at --duration steps with --fast-render (see lerobot_temporalflow/sim/aloha.py). Measured here (2-core CPU
shared with another job) at the defaults: 7 min 25 s wall (record 253 s, label 3 s, train 94 s, eval 57 s); 13.5 min
at load average 5. A few hundred
training steps on a handful of demos do not make a policy that transfers the cube: the point is the loop, and the
success it reports is lerobot-eval's own. Eval seeds start at 100000, far from the demos' seeds (the layout of seed
s is the same in both).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # shared 2-core box: threaded BLAS on tiny matmuls is slower
for _k, _v in {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled", "MUJOCO_GL": "egl"}.items():
    os.environ.setdefault(_k, _v)
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from lerobot_temporalflow.experiments.cli_runs import parse_train_losses, run_logged, tiny_train_argv  # noqa: E402

VENV_BIN = Path(sys.executable).parent
ARMS = {"left arm": ("vx300s_left",), "right arm": ("vx300s_right",)}


def run(cmd: list[str], log: Path) -> float:
    return run_logged(cmd, log, env=os.environ.copy())  # this script's environment, set above


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("outputs/aloha_quickstart"))
    ap.add_argument("--episodes", type=int, default=4, help="scripted transfer-cube demos to keep")
    ap.add_argument("--duration", type=int, default=200, help="control steps per demo (50 Hz; ACT's 400 is slower)")
    ap.add_argument("--seed", type=int, default=0, help="first demo seed (gym-aloha's cube layout)")
    ap.add_argument("--steps", type=int, default=100, help="lerobot-train steps of the tiny model")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--eval-episodes", type=int, default=1)
    ap.add_argument("--eval-length", type=int, default=60, help="env steps per lerobot-eval episode")
    ap.add_argument("--eval-seed", type=int, default=100_000)
    ap.add_argument("--exact-render", action="store_true", help="record with gym-aloha's 4x multisampling (slower)")
    a = ap.parse_args(argv)

    from lerobot_temporalflow.data.label_store import LabelStore
    from lerobot_temporalflow.sim import aloha
    from lerobot_temporalflow.video_backend import announce_video_backend, choose_video_backend

    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    announce_video_backend()
    times: dict[str, float] = {}
    ds_root = out / "dataset"
    # the recorder's own command line (README), labelling included
    times["record + label"] = run([
        sys.executable, "-m", "lerobot_temporalflow.sim.aloha", "record", f"--root={ds_root}", "--task=transfer_cube",
        f"--num-episodes={a.episodes}", f"--seed={a.seed}", f"--duration={a.duration}", "--overwrite", "--label",
        "--no-progress", *([] if a.exact_render else ["--fast-render"]),
    ], out / "record.log")
    rec = json.loads((ds_root / aloha.RECORDING_META).read_text())
    lab = LabelStore.open(ds_root).manifest.get("summary", {})

    run_dir = out / "train"
    shutil.rmtree(run_dir, ignore_errors=True)
    train_log = out / "train.log"
    times["train"] = run(tiny_train_argv(ds_root, run_dir, steps=a.steps, batch_size=a.batch_size, extra=[
        f"--policy.history_camera={aloha.CAMERA_KEY}", f"--log_freq={max(1, a.steps // 10)}",
        f"--policy.optimizer_lr={a.lr}",
        f"--policy.scheduler_warmup_steps={max(1, a.steps // 10)}", f"--policy.scheduler_decay_steps={a.steps}",
        f"--policy.scheduler_decay_lr={a.lr / 10}", f"--dataset.video_backend={choose_video_backend()}",
    ]), train_log)
    ckpt = run_dir / "checkpoints" / "last" / "pretrained_model"

    eval_dir = out / "eval"
    shutil.rmtree(eval_dir, ignore_errors=True)
    times["eval"] = run([
        str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu", "--env.type=aloha",
        f"--env.task={aloha.TASKS['transfer_cube'].lerobot_task}", f"--env.episode_length={a.eval_length}",
        f"--eval.n_episodes={a.eval_episodes}", "--eval.batch_size=1", "--eval.use_async_envs=false",
        f"--seed={a.eval_seed}", f"--output_dir={eval_dir}",
    ], out / "eval.log")
    info = json.loads((eval_dir / "eval_info.json").read_text())
    successes = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]

    t = time.perf_counter()
    from lerobot_temporalflow.viz.flow_field import draw_dataset_flow

    picture = draw_dataset_flow(ds_root, out / "flow_field.png", embodiment=aloha.EMBODIMENT, link_groups=ARMS)
    times["picture"] = time.perf_counter() - t
    times["total"] = sum(times.values())

    tr = parse_train_losses(train_log)
    result = {
        "out": str(out), "times_s": {k: round(v, 1) for k, v in times.items()},
        "scripted": {"attempts": rec["attempts"], "kept": rec["num_episodes"], "seeds": rec["episode_seeds"]},
        "labels": lab, "train_first": tr[0] if tr else None, "train_last": tr[-1] if tr else None,
        "eval_successes": f"{sum(successes)}/{len(successes)}", "checkpoint": str(ckpt),
        "video_dir": str(eval_dir / "videos"), "flow_picture": str(picture), "report": str(out / "report.md"),
    }
    lines = [
        "# ALOHA quickstart (transfer cube, two arms)", "",
        f"- demos: {rec['num_episodes']} scripted episodes of {a.duration} steps (scripted success "
        f"{rec['num_episodes']}/{rec['attempts']}, seeds {rec['episode_seeds']}) -> `{ds_root}`",
        f"- labels: `{ds_root / 'temporal_flow'}` (aloha_top.yaml, both arms): {json.dumps(lab)}",
        f"- train: tiny preset, {a.steps} steps, batch {a.batch_size}; first {tr[0] if tr else '-'}; "
        f"last {tr[-1] if tr else '-'}",
        f"- lerobot-eval --env.type=aloha (AlohaTransferCube-v0, {a.eval_length} steps): success "
        f"{result['eval_successes']} (videos `{result['video_dir']}`)",
        f"- flow picture (left arm red, right arm cyan): `{picture}`",
        "", "| stage | seconds |", "|---|---|", *[f"| {k} | {v:.1f} |" for k, v in times.items()], "",
    ]
    (out / "report.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return result


if __name__ == "__main__":
    main()
