"""LIBERO end to end, offline, on CPU: set up LIBERO -> scripted demos -> flow labels -> train the tiny preset ->
`lerobot-eval --env.type=libero` -> flow picture -> report.md. Every stage is timed.

    python examples/libero_end_to_end.py --out outputs/libero_e2e --episodes 4 --steps 300 --eval-episodes 1

LIBERO steps at 2-4 env steps/s on a 2-core CPU (two 256² software renders per step), so this is slow (see the
timings it writes); `make quickstart` (SO-101) is the fast default. A few hundred training steps on a handful of
demos do not make a policy that solves the task: the point is the loop, and the success it reports is the real one.
"""

from __future__ import annotations

import argparse
import dataclasses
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


def run(cmd: list[str], log: Path) -> float:
    return run_logged(cmd, log, env=os.environ.copy())  # this script's environment, set above


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("outputs/libero_e2e"))
    ap.add_argument("--task", default="libero_spatial:0", help="a scripted task (sim/libero_demos.TASK_PLANS)")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=10, help="first init state of the demos; eval uses init state 0..")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--lr", type=float, default=5e-4, help="the paper recipe's 2.5e-5 with 1000 warm-up steps does not move in 100")
    ap.add_argument("--reuse-dataset", action="store_true", help="keep --out/dataset (and its labels) from an earlier run")
    ap.add_argument("--eval-episodes", type=int, default=1)
    ap.add_argument("--eval-length", type=int, default=None, help="env steps per eval episode (default: LeRobot's suite max)")
    a = ap.parse_args(argv)

    from lerobot_temporalflow.sim import libero as sl
    from lerobot_temporalflow.video_backend import announce_video_backend, choose_video_backend

    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    announce_video_backend()
    times: dict[str, float] = {}
    t = time.perf_counter()
    setup = sl.setup(out / "libero_config", tasks=())  # config kept under --out, not ~/.libero
    times["setup"] = time.perf_counter() - t

    from lerobot_temporalflow.sim.libero_demos import embodiment_for, record

    t = time.perf_counter()
    ds_root = out / "dataset"
    if a.reuse_dataset and (ds_root / "meta" / "libero_recording.json").is_file():
        rec_meta = json.loads((ds_root / "meta" / "libero_recording.json").read_text())
        task_rep = rec_meta["tasks"][a.task]
    else:
        task_rep = record(ds_root, (a.task,), a.episodes, a.seed, overwrite=True).tasks[a.task]
    times["record"] = time.perf_counter() - t

    from lerobot_temporalflow.data.labelling import label_dataset

    t = time.perf_counter()
    emb_yaml = embodiment_for((a.task,))  # camera/base pose depend on the task's LIBERO scene class
    lab = label_dataset(ds_root, emb_yaml, num_workers=1, overwrite=not a.reuse_dataset)
    times["label"] = time.perf_counter() - t

    # LeRobot 0.7's lerobot-eval refuses a checkpoint with an input the sim does not give (the recorder's
    # observation.joint_pos, which only the labels read): train on the sim's observations only
    from lerobot_temporalflow.sim.libero_demos import policy_input_features

    suite, tid = a.task.split(":")
    ds_features = json.loads((ds_root / "meta" / "info.json").read_text())["features"]
    input_features = policy_input_features(ds_features, suite, int(tid))

    run_dir = out / "train"
    shutil.rmtree(run_dir, ignore_errors=True)
    train_log = out / "train.log"
    times["train"] = run(tiny_train_argv(ds_root, run_dir, steps=a.steps, batch_size=a.batch_size, extra=[
        f"--log_freq={max(1, a.steps // 10)}", f"--policy.optimizer_lr={a.lr}",
        f"--policy.scheduler_warmup_steps={max(1, a.steps // 10)}", f"--policy.scheduler_decay_steps={a.steps}",
        f"--policy.scheduler_decay_lr={a.lr / 10}", f"--policy.input_features={json.dumps(input_features)}",
        f"--dataset.video_backend={choose_video_backend()}",
    ]), train_log)
    ckpt = run_dir / "checkpoints" / "last" / "pretrained_model"

    eval_dir = out / "eval"
    shutil.rmtree(eval_dir, ignore_errors=True)
    eval_cmd = [
        str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu", "--env.type=libero",
        f"--env.task={suite}", f"--env.task_ids=[{tid}]", "--env.observation_height=256", "--env.observation_width=256",
        f"--eval.n_episodes={a.eval_episodes}", "--eval.batch_size=1", "--eval.use_async_envs=false",
        f"--output_dir={eval_dir}",
    ] + ([f"--env.episode_length={a.eval_length}"] if a.eval_length else [])
    times["eval"] = run(eval_cmd, out / "eval.log")
    info = json.loads((eval_dir / "eval_info.json").read_text())
    successes = [bool(s) for task in info["per_task"] for s in task["metrics"]["successes"]]

    t = time.perf_counter()
    from lerobot_temporalflow.viz.flow_field import draw_dataset_flow

    picture = draw_dataset_flow(ds_root, out / "flow_field.png", camera_key="observation.images.image")
    times["picture"] = time.perf_counter() - t
    times["total"] = sum(times.values())

    tr = parse_train_losses(train_log)
    result = {
        "out": str(out), "task": a.task, "times_s": {k: round(v, 1) for k, v in times.items()},
        "scripted": {"attempts": task_rep["attempts"], "successes": task_rep["successes"],
                     "init_states": task_rep["episode_init_states"]},
        "frames": sum(task_rep["attempt_steps"][i] for i, ok in enumerate(task_rep["attempt_success"]) if ok),
        "labels": dataclasses.asdict(lab) if dataclasses.is_dataclass(lab) else str(lab),
        "train_first": tr[0] if tr else None, "train_last": tr[-1] if tr else None,
        "eval_successes": f"{sum(successes)}/{len(successes)}", "checkpoint": str(ckpt),
        "video_dir": str(eval_dir / "videos"), "flow_picture": str(picture), "libero_config": str(setup.config_dir),
    }
    lines = [
        f"# LIBERO end to end ({a.task})", "",
        f"- demos: {len(task_rep['episode_init_states'])} scripted episodes ({result['frames']} frames), scripted success "
        f"{task_rep['successes']}/{task_rep['attempts']}, init states {task_rep['episode_init_states']} -> `{ds_root}`",
        f"- labels: `{ds_root}` sidecar ({emb_yaml.name})",
        f"- train: tiny preset, {a.steps} steps, batch {a.batch_size}; first {tr[0] if tr else '-'}; last {tr[-1] if tr else '-'}",
        f"- lerobot-eval --env.type=libero: success {result['eval_successes']} (video `{result['video_dir']}`)",
        f"- flow picture: `{picture}`",
        "", "| stage | seconds |", "|---|---|", *[f"| {k} | {v:.1f} |" for k, v in times.items()], "",
    ]
    (out / "report.md").write_text("\n".join(lines))
    print(json.dumps(result, indent=1, default=str))
    return result


if __name__ == "__main__":
    main()
