"""Does flow supervision make the policy use the robot's motion? The SO-101 sweep experiment, one command.

    python examples/so101_sweep_experiment.py --out outputs/sweep            # record, label, every row x seed, table
    python examples/so101_sweep_experiment.py --out outputs/sweep --table    # the table of what has finished
    python examples/so101_sweep_experiment.py --out outputs/sweep --picture docs/history_task_ambiguous.png

On the sweep task (lerobot_temporalflow/sim/so101_sweep.py) most frames have a twin with the same image and
joint-position state whose action chunk goes the other way; the direction is only in the robot's motion. Every row
is the tiny preset trained from scratch with `lerobot-train` on the same demonstrations, once per seed:

    pi05 (history_mode=none), multi_frame, mem (pi0.5 + MEM, t-16/t-8/t), queries lambda=0, 1 and 10

and measured on 24 held-out episodes (the same noise/time draws per frame for every model):
- the flow-matching action loss (4 draws per frame) on the primary frames (ambiguous, after the pre-roll: every
  twin has its full history), next to the exact single-frame bound at the same draws (so101_sweep_analysis.flow_matching_bound),
  paired frame by frame; the other scored frames and the pre-roll apart;
- the squared error of one sampled chunk, next to the perfect single-frame sampler's, measured by running it;
- `lerobot-temporalflow-diagnose`: removed / swapped / other-episode history;
- `lerobot-eval --env.type=so101_sweep` success with its Wilson interval, and at each replan whether the chunk went
  the right way (so101_sweep_analysis.replan_directions); the single-frame ceiling by the Bayes single-frame sampler acting
  through LeRobot's eval loop (so101_sweep_analysis.single_frame_oracle_success).

With --distractor (issue 32's third regime) a spinner in the head camera turns with the robot's pan in the training
episodes and in the held-out ones ("correlated"), and the held-out episodes are recorded a second time with the same
seeds and the spinner turning against the pan ("anticorrelated", OUT/data/heldout_anti): the held-out measures and
the diagnostic run on both, and a table sets them side by side per row with the paired change (anticorrelated -
correlated). The labels stay robot-only. A row that reads "whatever moves" pays for it on the flipped episodes; a
single-frame row cannot (the single-frame distribution is the same in both: so101_sweep.DISTRACTORS).

Each row-seed writes its stages under OUT/runs/<row>/seed<k>/ and skips what exists; a killed training resumes from
its last checkpoint (`lerobot-train --resume=true`, a checkpoint every --save-every steps), so the whole table
survives being stopped. `--jobs 2` runs two row-seeds at once (one core each).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from lerobot_temporalflow.experiments.cli_runs import VENV_BIN, run_logged, tiny_train_argv  # noqa: E402
from lerobot_temporalflow.experiments.statistics import (  # noqa: E402
    across_seeds, format_interval, per_episode_interval, t_interval, wilson_interval)
from lerobot_temporalflow.experiments.so101_runs import history_flags  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# name -> (history_mode, flow_loss_weight or None, MEM (frames, stride) or None)
# In the order they train: the comparison the experiment is about (pi0.5, lambda = 1, lambda = 0) first, so a
# partial table already answers it.
ROWS = {
    "pi05": ("none", None, None),
    "queries_l1": ("queries", 1.0, None),
    "queries_l0": ("queries", 0.0, None),
    "multi_frame": ("multi_frame", None, None),
    "mem": ("mem", None, (3, 8)),
    "queries_l10": ("queries", 10.0, None),
    "pi05_ema": ("none", None, None),
    "queries_l1_ema": ("queries", 1.0, None),
}
# Rows trained with an exponential moving average of the weights (LeRobot's --ema.type: warmup, the Diffusion Policy
# reference's schedule) and measured with the averaged weights (pretrained_model_ema/); their live weights are the
# row without the suffix, bit for bit (the average changes no training step).
EMA_ROWS = ("pi05_ema", "queries_l1_ema")
SINGLE_FRAME_ROWS = ("pi05", "pi05_ema")


def weights_dir(row: str) -> str:
    """The checkpoint folder a row is measured with: LeRobot writes the EMA weights next to the live ones."""
    return "pretrained_model_ema" if row in EMA_ROWS else "pretrained_model"

TRAIN_LOG_TIME = "%Y%m%d-%H%M%S"  # train.<start>.log: one log per lerobot-train attempt (training_seconds reads it)


# ------------------------------------------------------------------------------------------------ stages
def train_stage(run: Path, train_root: Path, row: str, seed: int, a) -> Path:
    """lerobot-train of one row-seed; resumes a killed run from its last checkpoint. Returns the checkpoint."""
    mode, lam, memory = ROWS[row]
    out = run / "train"
    last = out / "checkpoints" / "last"
    done = last / "pretrained_model" / "model.safetensors"
    step_file = last / "training_state" / "training_step.json"
    if done.is_file() and json.loads(step_file.read_text())["step"] >= a.steps:
        return last / weights_dir(row)
    log = run / f"train.{time.strftime(TRAIN_LOG_TIME)}.log"
    if done.is_file():  # a checkpoint before the end: LeRobot's own resume
        cmd = [str(VENV_BIN / "lerobot-train"), f"--config_path={last / 'pretrained_model' / 'train_config.json'}",
               "--resume=true"]
    else:
        shutil.rmtree(out, ignore_errors=True)  # started but no checkpoint yet: start again
        # Relative actions (chunk minus the current joint positions, pi0.5's use_relative_actions): the held posture
        # is then a zero offset and the pan's offsets depend on the phase alone, so the tiny model's budget goes to
        # the part of the task that needs history. With absolute targets pi0.5 stayed 24x above the bound.
        # Every joint relative, the jaw included (pi0.5 keeps "gripper" absolute by default: relative_exclude_joints).
        extra = [*history_flags(mode, memory), "--policy.use_relative_actions=true",
                 "--policy.relative_exclude_joints=[]", f"--policy.optimizer_lr={a.lr}",
                 f"--policy.scheduler_warmup_steps={max(1, a.steps // 15)}",
                 f"--policy.scheduler_decay_steps={a.steps}", "--policy.scheduler_decay_lr=1e-5",
                 f"--save_freq={min(a.save_every, a.steps)}"]
        if lam is not None:
            extra.append(f"--policy.flow_loss_weight={lam}")
        if row in EMA_ROWS:
            extra.append("--ema.type=warmup")
        init = init_checkpoint(a, seed)
        if init is not None:  # fine-tuning: the backbone from a trained single-frame policy, the temporal part fresh
            extra.append(f"--policy.init_from_pi05={init}")
        cmd = tiny_train_argv(train_root, out, steps=a.steps, batch_size=a.batch_size, seed=seed, extra=extra)
    run_logged(["nice", "-n", str(a.nice), *cmd], log)
    if not done.is_file():
        raise RuntimeError(f"{row} seed {seed}: lerobot-train wrote no checkpoint at {done}; see {log}")
    return last / weights_dir(row)


def init_checkpoint(a, seed: int) -> Path | None:
    """--init-from with this seed filled in: the pretrained single-frame checkpoint a row-seed is fine-tuned from
    (``{seed}`` in the path: each seed from its own pretraining), or None. Checked before any training starts."""
    if not a.init_from:
        return None
    path = Path(a.init_from.format(seed=seed)).resolve()
    if not (path / "model.safetensors").is_file() or not (path / "config.json").is_file():
        raise SystemExit(f"--init-from {a.init_from}: {path} is not a trained checkpoint (no model.safetensors / "
                         "config.json; a pretrained_model directory of the same model_size was expected)")
    mode = json.loads((path / "config.json").read_text()).get("history_mode")
    if mode != "none":
        raise SystemExit(f"--init-from {a.init_from}: {path} has history_mode={mode!r}; the regime fine-tunes from a "
                         "single-frame policy (history_mode='none', the pi05 row)")
    return path


def training_seconds(run: Path) -> float:
    """Wall time of every lerobot-train attempt of a row-seed, a killed one and its resumptions included: each
    attempt's log is named by its start (TRAIN_LOG_TIME, train_stage) and last written when it ended."""
    total = 0.0
    for log in sorted(run.glob("train.*.log")):
        start = time.mktime(time.strptime(log.name.split(".")[1], TRAIN_LOG_TIME))
        total += max(0.0, log.stat().st_mtime - start)
    return total


def measure_stage(run: Path, ckpt: Path, heldout: Path, a) -> dict:
    """The held-out measures of a checkpoint on the recording ``heldout``, into ``run``/heldout.json."""
    out = run / "heldout.json"
    if not out.is_file():
        run.mkdir(parents=True, exist_ok=True)
        run_logged(["nice", "-n", str(a.nice), sys.executable, __file__, "measure", f"--checkpoint={ckpt}",
                    f"--heldout={heldout}", f"--train={heldout.parent / 'train'}", f"--json={out}"],
                   run / "heldout.log")
    return json.loads(out.read_text())


def diagnose_stage(run: Path, ckpt: Path, heldout: Path, a) -> dict:
    """lerobot-temporalflow-diagnose of a checkpoint on ``heldout``, into ``run``/diagnose."""
    out = run / "diagnose" / "diagnostics.json"
    if not out.is_file():
        run.mkdir(parents=True, exist_ok=True)
        run_logged(["nice", "-n", str(a.nice), str(VENV_BIN / "lerobot-temporalflow-diagnose"),
                    f"--checkpoint={ckpt}", f"--dataset-root={heldout}", f"--out={out.parent}",
                    f"--max-frames={a.diagnose_frames}"], run / "diagnose.log")
    return json.loads(out.read_text())


def diagnose_summary(diag: dict) -> dict:
    """A row-seed's result fields from a diagnostic: the loss changes and the decoders' end-point errors."""
    return {"diagnose": {c: v.get("relative_change", {}) for c, v in diag["loss"].items() if c != "correct"},
            "flow_epe": {rho: {"model": f["epe_px"]["mean"], "zero": f["zero_flow_epe_px"]["mean"]}
                         for rho, f in diag.get("flow", {}).items() if "epe_px" in f}}


# The distractor regime's recordings (--distractor): the spinner's setting of each, and the held-out recording
# measured a second time with the spinner's motion flipped (same episodes, same seeds, same draws per frame).
ANTI = "anticorrelated"
ANTI_HELDOUT = "heldout_anti"


def recordings(a) -> list[tuple[str, int, int, str | None]]:
    """(name under OUT/data, episodes, data seed, distractor) of every recording the experiment needs."""
    spin = "correlated" if a.distractor else None
    out = [("train", a.episodes, a.data_seed, spin), ("heldout", a.heldout_episodes, a.data_seed + 1, spin)]
    if a.distractor:
        out.append((ANTI_HELDOUT, a.heldout_episodes, a.data_seed + 1, ANTI))
    return out


def eval_stage(run: Path, ckpt: Path, a, out: Path | None = None, policy_overrides: dict | None = None) -> dict:
    """lerobot-eval of a checkpoint on the sweep env (into run/eval, or ``out``), its rollouts logged and read at
    the replans. ``policy_overrides``: eval-time ``--policy.<name>=<value>`` settings (EVAL_SETTINGS)."""
    out = out or run / "eval"
    info = out / "eval_info.json"
    overrides = policy_overrides or {}
    if not info.is_file():
        shutil.rmtree(out, ignore_errors=True)
        run_logged(["nice", "-n", str(a.nice), str(VENV_BIN / "lerobot-eval"), f"--policy.path={ckpt}",
                    "--policy.device=cpu", *(f"--policy.{k}={v}" for k, v in overrides.items()),
                    "--env.type=so101_sweep", f"--env.episode_length={a.eval_length}",
                    *(["--env.distractor=correlated"] if getattr(a, "distractor", False) else []),
                    f"--env.rollout_log={out / 'rollouts.jsonl'}",
                    f"--eval.n_episodes={a.eval_episodes}", "--eval.batch_size=1", "--eval.use_async_envs=false",
                    f"--seed={a.eval_seed}", f"--output_dir={out}"], out.parent / f"{out.name}.log")
    data = json.loads(info.read_text())
    succ = [bool(s) for task in data["per_task"] for s in task["metrics"]["successes"]]
    return {"successes": sum(succ), "n": len(succ),
            **replan_summary(out / "rollouts.jsonl", ckpt, overrides.get("n_action_steps"))}


# Eval-time settings of a trained checkpoint that need no retraining: more denoising steps (does the Euler
# discretisation make the chunks rough?) and replanning every 4 steps instead of every 16 (does acting on fresher
# frames correct a chunk's error?). name -> --policy.* overrides.
EVAL_SETTINGS = {
    "denoise_50": {"num_inference_steps": 50},
    "replan_every_4": {"n_action_steps": 4},
}


def eval_settings(root: Path, row: str, seed: int, a, names=tuple(EVAL_SETTINGS)) -> dict:
    """The final checkpoint of a finished row-seed under the EVAL_SETTINGS entries ``names`` (the trained setting is
    its eval stage's), each as the eval stage runs; kept as <row>_seed<k>_settings.json."""
    run = root / "runs" / row / f"seed{seed}"
    kept = kept_result(a, row, seed, "_settings")
    found = json.loads(kept.read_text()) if kept is not None and kept.is_file() else {}
    ckpt = run / "train" / "checkpoints" / "last" / weights_dir(row)
    for name in names:
        overrides = EVAL_SETTINGS[name]
        if name in found:
            continue
        if not ckpt.is_dir():
            raise SystemExit(f"--eval-settings: {row} seed {seed} has no trained checkpoint at {ckpt}")
        found[name] = {"overrides": overrides, **eval_stage(run, ckpt, a, out=run / "settings" / name,
                                                            policy_overrides=overrides)}
        r = found[name]
        print(f"{row} seed {seed} {name}: success {r['successes']}/{r['n']}, replans the right way "
              f"{r['replans']['right_way']}/{r['replans']['replans']}, roughness {r['replans']['roughness_rad']:.3f} "
              f"rad", flush=True)
        if kept is not None:
            kept.parent.mkdir(parents=True, exist_ok=True)
            kept.write_text(json.dumps(found, indent=1))
    return found


def success_curve(root: Path, row: str, seed: int, a) -> list[dict]:
    """Closed-loop success and replans the right way of every saved checkpoint of a trained row-seed (the curve
    against the training budget), each evaluated as the final one is; kept as <row>_seed<k>_curve.json."""
    run = root / "runs" / row / f"seed{seed}"
    kept = kept_result(a, row, seed, "_curve")
    if kept is not None and kept.is_file():
        return json.loads(kept.read_text())
    curve = []
    for ckpt in sorted(p for p in (run / "train" / "checkpoints").iterdir() if p.name.isdigit()):
        ev = eval_stage(run, ckpt / weights_dir(row), a, out=run / "curve" / ckpt.name)
        curve.append({"step": int(ckpt.name), **ev})
        print(f"{row} seed {seed} step {int(ckpt.name)}: success {ev['successes']}/{ev['n']}, replans the right way "
              f"{ev.get('replans', {}).get('right_way')}/{ev.get('replans', {}).get('replans')}", flush=True)
    if kept is not None:
        kept.parent.mkdir(parents=True, exist_ok=True)
        kept.write_text(json.dumps(curve, indent=1))
    return curve


AT_STEP = re.compile(r"_seed\d+_at(\d+)\.json$")  # a kept measure of an earlier checkpoint (offline_at)


def offline_at(root: Path, row: str, seed: int, step: int, a) -> dict:
    """The held-out measures (measure_stage) of a row-seed's saved checkpoint at ``step`` of its training: where the
    row had got by then, on the same frames and draws as the final measure; kept as <row>_seed<k>_at<step>.json."""
    run = root / "runs" / row / f"seed{seed}"
    kept = kept_result(a, row, seed, f"_at{step}")
    if kept is not None and kept.is_file():
        return json.loads(kept.read_text())
    ckpt = run / "train" / "checkpoints" / f"{step:06d}" / weights_dir(row)
    if not ckpt.is_dir():
        saved = sorted(p.name for p in (run / "train" / "checkpoints").glob("[0-9]*")) \
            if (run / "train" / "checkpoints").is_dir() else []
        raise SystemExit(f"{row} seed {seed}: no checkpoint at step {step} under {run / 'train' / 'checkpoints'} "
                         f"(saved: {', '.join(saved) or 'none'}; every --save-every steps)")
    heldout = measure_stage(run / f"at{step}", ckpt, root / "data" / "heldout", a)
    init = init_checkpoint(a, seed)
    result = {"row": row, "seed": seed, "steps": step, "trained_steps": a.steps, "batch_size": a.batch_size,
              "init_from": None if init is None else str(init), "heldout": heldout}
    if kept is not None:
        kept.parent.mkdir(parents=True, exist_ok=True)
        kept.write_text(json.dumps(result, indent=1))
    excess = bound_excess(heldout)
    fm = primary_split(heldout)["flow_matching_loss"]
    against = "" if excess is None else f", minus the bound {excess[0]:+.4f} ± {excess[1]:.4f}"
    print(f"{row} seed {seed} step {step}: flow-matching loss primary {fm:.4f}{against}", flush=True)
    return result


def earlier_checkpoints_table(results: Path | None) -> list[str]:
    """The rows at earlier checkpoints (--offline-at): the primary flow-matching loss minus the bound across seeds,
    and the paired comparisons, per step."""
    if results is None or not Path(results).is_dir():
        return []
    kept = [json.loads(p.read_text()) for p in sorted(Path(results).glob("*_seed*_at*.json")) if AT_STEP.search(p.name)]
    if not kept:
        return []
    lines = ["", "At earlier checkpoints of the same trainings (`--offline-at`; the same held-out frames and draws):",
             "", "| step | row | seeds | FM loss, primary | minus the bound, across seeds (95 %) |",
             "|---|---|---|---|---|"]
    steps = sorted({d["steps"] for d in kept})
    for step in steps:
        for row in ROWS:
            rs = sorted((d for d in kept if d["steps"] == step and d["row"] == row), key=lambda r: r["seed"])
            if not rs:
                continue
            means = [e[0] for e in (bound_excess(r["heldout"]) for r in rs) if e is not None]
            across = "{:+.4f} ± {:.4f}".format(*t_interval(means)) if len(means) > 1 else \
                ("–" if not means else f"{means[0]:+.4f}")
            lines.append(f"| {step} | {row} | {len(rs)} | "
                         f"{interval([primary_split(r['heldout'])['flow_matching_loss'] for r in rs])} | {across} |")
    for step in steps:
        at = [d for d in kept if d["steps"] == step]
        compared = comparison_table(at)
        if compared:
            lines += ["", f"Paired by seed and frame at step {step}:", "", compared]
    return lines


def refresh_replans(root: Path, a) -> None:
    """so101_sweep_analysis.replan_directions again over the rollout logs the finished row-seeds, their budget curves and the
    oracle wrote (after a change to how a replan is read: the rollouts themselves are not re-run); rewrites their
    results in place."""
    from lerobot_temporalflow.experiments.so101_sweep_analysis import replan_directions

    for done in sorted((root / "runs").glob("*/seed*/done.json")):
        result = json.loads(done.read_text())
        ckpt = done.parent / "train" / "checkpoints" / "last" / weights_dir(result["row"])
        result["eval"].update(replan_summary(done.parent / "eval" / "rollouts.jsonl", ckpt))
        for path in (done, kept_result(a, result["row"], result["seed"])):
            if path is not None and path.is_file():
                path.write_text(json.dumps(result, indent=1))
    for curve_file in sorted(Path(a.results).glob("*_seed*_curve.json")) if a.results else ():
        row, seed = curve_file.name[: -len("_curve.json")].rsplit("_seed", 1)
        run = root / "runs" / row / f"seed{seed}"
        curve = json.loads(curve_file.read_text())
        for point in curve:
            name = f"{point['step']:06d}"
            point.update(replan_summary(run / "curve" / name / "rollouts.jsonl",
                                        run / "train" / "checkpoints" / name / weights_dir(row)))
        curve_file.write_text(json.dumps(curve, indent=1))
    oracle_log = root / "data" / "oracle_rollouts.jsonl"
    for path in (root / "data" / ORACLE_RESULT, Path(a.results) / ORACLE_RESULT if a.results else None):
        if path is not None and path.is_file() and oracle_log.is_file():
            found = json.loads(path.read_text())
            # the oracle replans as the rows do (so101_sweep_analysis.single_frame_oracle_success's n_action_steps)
            found["replans"] = replan_directions(oracle_log, found.get("n_action_steps", 16), keep_records=False)
            path.write_text(json.dumps(found, indent=1))


def replan_summary(rollout_log: Path, ckpt: Path, n_action_steps: int | None = None) -> dict:
    """so101_sweep_analysis.replan_directions of an eval's rollouts at the checkpoint's replan interval, or the eval's own
    ``n_action_steps`` where it overrode it (its summary: the rollout log keeps the per-replan records)."""
    from lerobot_temporalflow.experiments.so101_sweep_analysis import replan_directions

    if not rollout_log.is_file():
        return {}
    n_action_steps = n_action_steps or json.loads((ckpt / "config.json").read_text())["n_action_steps"]
    return {"replans": replan_directions(rollout_log, n_action_steps, keep_records=False)}


def oracle_stage(root: Path, a) -> dict:
    """The closed-loop ceiling of a single-frame policy (so101_sweep_analysis.single_frame_oracle_success: LeRobot's eval loop
    on the same env, episode length and seeds as the rows), once per experiment; kept next to the results."""
    from lerobot_temporalflow.experiments.so101_sweep_analysis import single_frame_oracle_success

    out = root / "data" / "single_frame_oracle.json"
    kept = Path(a.results) / ORACLE_RESULT if a.results else None
    for path in (kept, out):
        if path is not None and path.is_file():
            found = json.loads(path.read_text())
            if found["n"] == a.oracle_episodes:
                return found
    res = single_frame_oracle_success(a.oracle_episodes, seed=a.eval_seed, episode_length=a.eval_length,
                                      rollout_log=root / "data" / "oracle_rollouts.jsonl")
    out.write_text(json.dumps(res, indent=1))
    if kept is not None:
        kept.parent.mkdir(parents=True, exist_ok=True)
        kept.write_text(json.dumps(res, indent=1))
    return res


ORACLE_RESULT = "single_frame_oracle.json"


def kept_result(a, row: str, seed: int, kind: str = "") -> Path | None:
    """Where a finished row-seed's result is kept across machines and sessions (--results), or None; ``kind`` names
    the other kept measures of it ("_settings", "_curve", "_at<step>")."""
    return Path(a.results) / f"{row}_seed{seed}{kind}.json" if a.results else None


def row_seed(root: Path, row: str, seed: int, a) -> dict:
    run = root / "runs" / row / f"seed{seed}"
    done = run / "done.json"
    kept = kept_result(a, row, seed)
    for path in (done, kept):
        if path is not None and path.is_file():
            result = json.loads(path.read_text())
            if (result["steps"], result["batch_size"]) == (a.steps, a.batch_size):
                if not a.distractor or ANTI in result:
                    return result
                print(f"{path}: not measured on the anticorrelated held-out episodes yet: measuring", flush=True)
                break
            print(f"{path}: measured at {result['steps']} steps x batch {result['batch_size']}, not "
                  f"{a.steps} x {a.batch_size}: measuring again", flush=True)
    run.mkdir(parents=True, exist_ok=True)
    times = {}
    ckpt = train_stage(run, root / "data" / "train", row, seed, a)
    if a.train_only:
        return {"row": row, "seed": seed, "checkpoint": str(ckpt)}
    times["train_s"] = training_seconds(run)  # every attempt: a stop and its resumption count both
    t = time.perf_counter()
    heldout = measure_stage(run, ckpt, root / "data" / "heldout", a)
    diag = diagnose_stage(run, ckpt, root / "data" / "heldout", a)
    if a.distractor:  # the same checkpoint on the held-out episodes with the spinner's motion flipped
        anti_heldout = measure_stage(run / ANTI, ckpt, root / "data" / ANTI_HELDOUT, a)
        anti_diag = diagnose_stage(run / ANTI, ckpt, root / "data" / ANTI_HELDOUT, a)
    times["measure_s"] = time.perf_counter() - t
    t = time.perf_counter()
    ev = eval_stage(run, ckpt, a)
    times["eval_s"] = time.perf_counter() - t
    init = init_checkpoint(a, seed)
    result = {"row": row, "seed": seed, "steps": a.steps, "batch_size": a.batch_size, "heldout": heldout,
              "init_from": None if init is None else str(init), **diagnose_summary(diag),
              "eval": ev, "seconds": times}
    if a.distractor:
        result["distractor"] = "correlated"  # training, held-out and eval episodes
        result[ANTI] = {"heldout": anti_heldout, **diagnose_summary(anti_diag)}
    done.write_text(json.dumps(result, indent=1))
    if kept is not None:  # the table's numbers and the per-frame losses (the paired comparison with the bound)
        kept.parent.mkdir(parents=True, exist_ok=True)
        kept.write_text(json.dumps(result, indent=1))
    amb, other = primary_split(heldout), heldout["other"]
    print(f"[{time.strftime('%H:%M:%S')}] {row} seed {seed} done: flow-matching loss primary "
          f"{amb['flow_matching_loss']:.4f} (single-frame bound {amb['flow_matching_bound']:.4f}), other "
          f"{other['flow_matching_loss']:.4f}, success {ev['successes']}/{ev['n']} "
          f"({times['train_s'] / 60:.1f} min train)", flush=True)
    return result


# ------------------------------------------------------------------------------------------------ measure
NOISE_DRAWS = 4  # flow-matching draws (noise, time) per held-out frame: the per-frame loss is their mean


def measure(checkpoint: Path, heldout: Path, train: Path | None = None, draws: int = NOISE_DRAWS,
            batch_size: int = 8) -> dict:
    """Held-out flow-matching loss (``draws`` noise/time draws per frame, the same for every model) and sampled chunk
    error of a checkpoint on every held-out frame, next to the single-frame bounds in the same normalized units:
    the loss of the Bayes-optimal single-frame velocity at the same draws, and the error of that velocity's own
    Euler sampler from the same noise (so101_sweep_analysis.flow_matching_bound / sampler_error). The bounds are taken over
    the scored frames (after the pre-roll: full history for every member of a twin group). Splits: ``primary``
    (ambiguous and scored), ``other`` (scored, not ambiguous), ``pre_roll`` (padded history; no bound)."""
    import torch
    from lerobot.utils.constants import ACTION

    from lerobot_temporalflow.diagnostics import evaluate_batch, load, matched_noise_time
    from lerobot_temporalflow.experiments import so101_sweep_analysis

    policy, pre, ds, _, _ = load(checkpoint, heldout)
    cfg = policy.config
    trained_flow_loss_weight = cfg.flow_loss_weight  # as trained: the result keeps it
    policy.config.flow_loss_weight = 0.0  # the action term only (evaluate_batch); no label is read
    frames = ds.hf_dataset.with_format("numpy")
    flags = np.asarray(frames["labels.ambiguous"]).reshape(-1).astype(bool)
    scored = np.asarray(frames["labels.scored"]).reshape(-1).astype(bool)
    episodes = np.asarray(frames["episode_index"]).reshape(-1)
    shape = (cfg.chunk_size, cfg.max_action_dim)
    a_dim = cfg.output_features[ACTION].shape[0]
    fm = np.zeros((draws, len(ds)))
    err, targets, valids, noises, times = [], [], [], [[] for _ in range(draws)], [[] for _ in range(draws)]
    with torch.no_grad():
        for s in range(0, len(ds), batch_size):
            idx = list(range(s, min(len(ds), s + batch_size)))
            batch = pre(torch.utils.data.default_collate([ds[i] for i in idx]))
            for d in range(draws):  # draw d of frame i: seeded by (d, i), the same for every model
                noise, t = matched_noise_time(policy.model, idx, d, shape, "cpu")
                fm[d, idx] = evaluate_batch(policy, batch, noise, t)[0].numpy()
                noises[d].append(noise[:, :, :a_dim].numpy())
                times[d].append(t.numpy())
                if d == 0:  # one sampled chunk per frame, from draw 0's noise
                    pred = policy.predict_action_chunk(batch, noise=noise)[:, :, :a_dim]  # (B, chunk, A), normalized
            target = batch[ACTION][:, :, :a_dim]
            valid = (~batch["action_is_pad"]).float()[..., None].expand_as(target)  # (B, chunk) -> (B, chunk, A)
            err += (((pred - target) ** 2 * valid).flatten(1).sum(1) / valid.flatten(1).sum(1)).tolist()
            targets.append(target.numpy())
            valids.append((~batch["action_is_pad"]).numpy())
    err = np.asarray(err)
    targets, valids = np.concatenate(targets), np.concatenate(valids)
    noises, times = [np.concatenate(n) for n in noises], [np.concatenate(t) for t in times]
    # The bounds, in the units of the policy's loss (its normalized actions, as the batch carries them)
    recording = so101_sweep_analysis.load_frames(heldout, cfg.chunk_size)  # read once: the groups and the proof
    if not np.array_equal(recording["scored"], scored) or not np.array_equal(recording["episode"], episodes):
        raise ValueError(f"{heldout}: the recording read back differs from the policy's dataset view")
    groups = so101_sweep_analysis.twin_groups(recording["keys"], scored)
    fm_bound = np.mean([so101_sweep_analysis.flow_matching_bound(targets, noises[d], times[d], valids, groups)
                        for d in range(draws)], axis=0)
    sampler = so101_sweep_analysis.sampler_error(targets, noises[0], valids, groups, cfg.num_inference_steps)
    mse_bound = so101_sweep_analysis.within_group_error(targets, valids, groups)
    proof = so101_sweep_analysis.single_frame_bound(heldout, train, chunk_size=cfg.chunk_size, frames=recording) \
        if train else None
    loss = fm.mean(0)

    def split(mask, with_bound=True):
        out = {"flow_matching_loss": float(loss[mask].mean()), "sampled_error": float(err[mask].mean()),
               "frames": int(mask.sum())}
        if with_bound:
            out.update(flow_matching_bound=float(fm_bound[mask].mean()),
                       mse_bound=float(np.nan_to_num(mse_bound[mask]).mean()),
                       sampler_error_bound=float(np.nan_to_num(sampler[mask]).mean()))
        return out

    primary = flags & scored
    return {"primary": split(primary), "other": split(~flags & scored), "pre_roll": split(~scored, False),
            "noise_draws": draws, "radians": proof, "history_mode": cfg.history_mode,
            "flow_loss_weight": trained_flow_loss_weight, "tokenizer_max_length": cfg.tokenizer_max_length,
            "per_frame": {"flow_matching_loss": loss.tolist(), "flow_matching_bound": fm_bound.tolist(),
                          "sampled_error": err.tolist(), "sampler_error_bound": np.nan_to_num(sampler).tolist(),
                          "ambiguous": flags.tolist(), "scored": scored.tolist(), "episode": episodes.tolist()}}


def primary_frames(per_frame: dict) -> np.ndarray:
    """The frames the experiment is judged on: ambiguous and scored (a result of the task before the pre-roll
    existed has no ``scored``: every frame counts as scored there)."""
    flags = np.asarray(per_frame["ambiguous"], bool)
    return flags & np.asarray(per_frame.get("scored", [True] * len(flags)), bool)


def bound_excess(heldout: dict) -> tuple[float, float] | None:
    """The flow-matching loss minus its single-frame bound on the primary frames, paired frame by frame, with a
    95 % t interval across the held-out episodes (frames of one episode are not independent). None for a result
    measured before the per-frame flags were kept."""
    per = heldout["per_frame"]
    if "ambiguous" not in per:
        return None
    diff = np.asarray(per["flow_matching_loss"]) - np.asarray(per["flow_matching_bound"])
    return primary_per_episode(diff, per)


def primary_per_episode(per_frame_values, per_frame: dict) -> tuple[float, float]:
    """A per-frame quantity averaged over each held-out episode's primary frames, then over the episodes, with a
    95 % t interval across them (frames of one episode are not independent)."""
    return per_episode_interval(per_frame_values, per_frame["episode"], primary_frames(per_frame))


# Row pairs the table compares frame by frame: the flow term's effect (lambda against 0, the same initialisation per
# seed, since lambda changes no parameter) and the flow-supervised queries against raw history.
COMPARISONS = (("queries_l1", "pi05"), ("queries_l0", "pi05"), ("queries_l1", "queries_l0"),
               ("queries_l10", "queries_l0"), ("queries_l1", "multi_frame"), ("queries_l1_ema", "pi05_ema"),
               ("queries_l1_ema", "queries_l1"))


def paired_difference(results_a: list[dict], results_b: list[dict]) -> dict | None:
    """Row A's flow-matching loss minus row B's on the primary frames, frame by frame (every row is measured with
    the same noise and time per frame), for each seed both rows have. Per seed: the mean with a 95 % t interval across
    the held-out episodes; across seeds: the mean of the per-seed means with a 95 % t interval across seeds (the
    seed is the unit the question is about). None when the rows share no seed with per-frame flags."""
    by_seed = {r["seed"]: r for r in results_b}
    per_seed = {}
    for ra in sorted(results_a, key=lambda r: r["seed"]):
        rb = by_seed.get(ra["seed"])
        if rb is None or "ambiguous" not in ra["heldout"]["per_frame"] or \
                "ambiguous" not in rb["heldout"]["per_frame"]:
            continue
        pa, pb = ra["heldout"]["per_frame"], rb["heldout"]["per_frame"]
        if pa["episode"] != pb["episode"] or pa["ambiguous"] != pb["ambiguous"] or \
                pa.get("scored") != pb.get("scored"):
            raise ValueError(f"{ra['row']} seed {ra['seed']} and {rb['row']} seed {rb['seed']} were measured on "
                             "different held-out frames; pair only results of one held-out recording")
        diff = np.asarray(pa["flow_matching_loss"]) - np.asarray(pb["flow_matching_loss"])
        per_seed[ra["seed"]] = primary_per_episode(diff, pa)
    if not per_seed:
        return None
    return {"per_seed": per_seed, "across_seeds": across_seeds(per_seed)}  # 1 seed: None (no spread)


def comparison_table(done: list[dict]) -> str:
    lines = ["| A − B, FM loss on the primary frames | seeds | across seeds (95 %) | per seed (95 % across episodes) |",
             "|---|---|---|---|"]
    for a_row, b_row in COMPARISONS:
        d = paired_difference([r for r in done if r["row"] == a_row], [r for r in done if r["row"] == b_row])
        if d is None:
            continue
        across = "–" if d["across_seeds"] is None else f"{d['across_seeds'][0]:+.4f} ± {d['across_seeds'][1]:.4f}"
        per = " / ".join(f"{s}: {m:+.4f} ± {h:.4f}" for s, (m, h) in d["per_seed"].items())
        lines.append(f"| {a_row} − {b_row} | {len(d['per_seed'])} | {across} | {per} |")
    return "\n".join(lines) if len(lines) > 2 else ""


# ------------------------------------------------------------------------------------------------ table
def interval(values) -> str:
    return format_interval(values)


def pct(values) -> str:
    v = 100 * np.asarray(values, float)
    return format_interval(v, digits=1, signed=True) + (" %" if len(v) else "")


def primary_split(heldout: dict) -> dict:
    """The held-out split a result is judged on: ``primary`` (ambiguous and scored); a result of the task before
    the pre-roll has only ``ambiguous``."""
    return heldout["primary"] if "primary" in heldout else heldout["ambiguous"]


def table(root: Path, results: Path | None = None) -> str:
    paths = sorted((root / "runs").glob("*/seed*/done.json"))
    oracle = [p for p in (root / "data" / ORACLE_RESULT,) if p.is_file()]
    if results is not None and Path(results).is_dir():  # kept results of other machines / sessions
        paths += sorted(p for p in Path(results).glob("*_seed*.json")  # after the local ones: the kept record wins
                        if not p.name.endswith(("_curve.json", "_settings.json")) and not AT_STEP.search(p.name))
        oracle += [p for p in (Path(results) / ORACLE_RESULT,) if p.is_file()]
    found = {}  # (row, seed) -> (result, the file it came from)
    for p in paths:
        d = json.loads(p.read_text())
        found[(d["row"], d["seed"])] = (d, p)
    done = [d for d, _ in found.values()]
    if not done:
        return "no row-seed has finished yet"
    budgets = {}
    for d, p in found.values():
        budgets.setdefault((d["steps"], d["batch_size"], bool(d.get("init_from")), d.get("distractor", "")),
                           []).append(p)
    if len(budgets) > 1:  # one table is one budget: rows trained for different steps are not comparable
        raise ValueError("these results were trained with different budgets; print one --out / --results pair at a "
                         "time: " + "; ".join(f"{s} steps x batch {b}{', fine-tuned' if f else ''}"
                                              f"{f', distractor {dis}' if dis else ''}: "
                                              f"{', '.join(str(p) for p in ps[:3])}{' …' if len(ps) > 3 else ''}"
                                              for (s, b, f, dis), ps in budgets.items()))
    h = done[0]["heldout"]
    prim, other = primary_split(h), h["other"]
    episodes = len(set(h["per_frame"]["episode"]))
    sampler = prim.get("sampler_error_bound")
    lines = [
        f"Held-out: {episodes} episodes, {prim['frames']} primary frames (ambiguous, full history for every twin) + "
        f"{other['frames']} other scored frames"
        + (f" + {h['pre_roll']['frames']} pre-roll frames" if "pre_roll" in h else "")
        + f", {h.get('noise_draws', 1)} noise/time draw(s) per frame, the same for every model."
        + (" Every row-seed fine-tuned from a trained single-frame checkpoint (--policy.init_from_pi05), "
           f"{len({d['init_from'] for d in done})} in all, e.g. {min(d['init_from'] for d in done)}."
           if done[0].get("init_from") else "")
        + " Single-frame bounds "
        f"on the primary frames (normalized action units): flow-matching loss {prim['flow_matching_bound']:.4f} (the "
        f"Bayes-optimal single-frame velocity at the same draws), squared chunk error {prim['mse_bound']:.4f} for "
        "the best point prediction"
        + (f", {sampler:.4f} for the perfect single-frame sampler (its Euler run from the same noise)"
           if sampler is not None else "") + "; on the other frames all are 0."]
    if oracle:
        o = json.loads(oracle[-1].read_text())
        lo, hi = wilson_interval(o["successes"], o["n"])
        lines[-1] += (f" Closed-loop ceiling of a single-frame policy (the Bayes single-frame sampler acting through "
                      f"LeRobot's eval loop): {o['successes']}/{o['n']} [{lo:.2f}, {hi:.2f}], "
                      f"{o['replans']['right_way']}/{o['replans']['replans']} replans the right way, ends reached at "
                      f"{o['replans'].get('reached', '–')}/{o['replans']['turns']} of the replans that turn.")
    lines += ["",
        "| row | seeds | FM loss, primary | per seed (below the bound) | minus the bound, per seed (95 % across "
        "episodes) | minus the bound, across seeds (95 %) | FM loss, other | FM loss, pre-roll | sampled chunk "
        "error, primary | removed | swapped | other episode | EPE t-8 / zero px | replans the right way, ends reached | "
        "success (Wilson 95 %) | train min |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in ROWS:
        rs = sorted((d for d in done if d["row"] == row), key=lambda r: r["seed"])
        if not rs:
            continue
        diag = lambda c: pct([r["diagnose"][c]["rel"] for r in rs if c in r["diagnose"]])  # noqa: E731
        epe = [r["flow_epe"] for r in rs if r["flow_epe"]]
        k, n = sum(r["eval"]["successes"] for r in rs), sum(r["eval"]["n"] for r in rs)
        lo, hi = wilson_interval(k, n)
        epe_s = (f"{np.mean([e[next(iter(e))]['model'] for e in epe]):.1f} / "
                 f"{np.mean([e[next(iter(e))]['zero'] for e in epe]):.1f}") if epe else "–"
        prim_fm = [primary_split(r["heldout"])["flow_matching_loss"] for r in rs]
        below = sum(v < prim["flow_matching_bound"] for v in prim_fm)
        excess = [bound_excess(r["heldout"]) for r in rs]
        excess_s = " / ".join("–" if e is None else f"{e[0]:+.4f} ± {e[1]:.4f}" for e in excess)
        means = [e[0] for e in excess if e is not None]
        across = "{:+.4f} ± {:.4f}".format(*t_interval(means)) if len(means) > 1 else "–"
        pre = [r["heldout"]["pre_roll"]["flow_matching_loss"] for r in rs if "pre_roll" in r["heldout"]]
        replans = [r["eval"]["replans"] for r in rs if "replans" in r["eval"]]
        right = (f"{sum(p['right_way'] for p in replans)}/{sum(p['replans'] for p in replans)}, ends reached "
                 f"{sum(p.get('reached', 0) for p in replans)}/{sum(p['turns'] for p in replans)}" if replans else "–")
        lines.append(
            f"| {row} | {len(rs)} | {interval(prim_fm)} | "
            f"{' / '.join(f'{v:.4f}' for v in prim_fm)} ({below}/{len(rs)}) | {excess_s} | {across} | "
            f"{interval([r['heldout']['other']['flow_matching_loss'] for r in rs])} | {interval(pre) if pre else '–'} | "
            f"{interval([primary_split(r['heldout'])['sampled_error'] for r in rs])} | {diag('removed')} | "
            f"{diag('swapped')} | {diag('other_episode')} | {epe_s} | {right} | {k}/{n} [{lo:.2f}, {hi:.2f}] | "
            f"{np.mean([r['seconds']['train_s'] for r in rs]) / 60:.1f} |")
    lines += distractor_table(done)
    lines += precision_table(done, json.loads(oracle[-1].read_text()) if oracle else None)
    compared = comparison_table(done)
    if compared:
        lines += ["", "Paired by seed and frame (the same noise and time per frame in every row):", "", compared]
    lines += earlier_checkpoints_table(results)
    curves = sorted(Path(results).glob("*_seed*_curve.json")) if results is not None and Path(results).is_dir() else []
    if curves:
        loaded = {p.name[: -len("_curve.json")]: json.loads(p.read_text()) for p in curves}
        steps = sorted({c["step"] for curve in loaded.values() for c in curve})
        lines += ["", "Closed loop against the training budget (success, replans the right way and the chunks' roughness "
                  "per checkpoint):",
                  "", "| row-seed | " + " | ".join(str(s) for s in steps) + " |", "|---|" + "---|" * len(steps)]
        for name, curve in loaded.items():
            at = {c["step"]: c for c in curve}
            lines.append(f"| {name} | " + " | ".join(
                f"{at[s]['successes']}/{at[s]['n']} ({at[s]['replans']['right_way']}/{at[s]['replans']['replans']}"
                + (f", {at[s]['replans']['roughness_rad']:.2f} rad" if "roughness_rad" in at[s]['replans'] else "")
                + ")" if s in at else "–" for s in steps) + " |")
    settings = sorted(Path(results).glob("*_seed*_settings.json")) if results is not None and Path(results).is_dir() \
        else []
    if settings:
        trained = {(d["row"], d["seed"]): d["eval"] for d in done}
        lines += ["", "The final checkpoints under eval-time settings (`--eval-settings`: no retraining; the trained "
                      "setting is 10 denoising steps, a replan every 16 steps):", "",
                  "| row-seed | setting | success | replans the right way | RMSE at an end (rad) | roughness (rad) |",
                  "|---|---|---|---|---|---|"]
        for p in settings:
            name = p.name[: -len("_settings.json")]
            row, seed = name.rsplit("_seed", 1)
            runs = {"as trained": trained.get((row, int(seed))), **json.loads(p.read_text())}
            for setting, r in runs.items():
                if r is None or "roughness_rad" not in r.get("replans", {}):
                    continue
                rp = r["replans"]
                lines.append(f"| {name} | {setting} | {r['successes']}/{r['n']} | {rp['right_way']}/{rp['replans']} | "
                             f"{rp['at_end_rmse_rad']:.3f} | {rp['roughness_rad']:.3f} |")
    return "\n".join(lines)


def flip_change(result: dict) -> tuple[float, float] | None:
    """A row-seed's flow-matching loss on the anticorrelated held-out episodes minus on the correlated ones, paired
    frame by frame (the same episodes, frames and noise/time draws; only the spinner's motion differs), on the
    primary frames, with a 95 % t interval across the held-out episodes. None without the anticorrelated measure."""
    if ANTI not in result:
        return None
    pc, pa = result["heldout"]["per_frame"], result[ANTI]["heldout"]["per_frame"]
    if pc["episode"] != pa["episode"] or pc["ambiguous"] != pa["ambiguous"] or pc.get("scored") != pa.get("scored"):
        raise ValueError(f"{result['row']} seed {result['seed']}: the correlated and anticorrelated held-out "
                         "recordings hold different frames; they must be the same episodes")
    diff = np.asarray(pa["flow_matching_loss"]) - np.asarray(pc["flow_matching_loss"])
    return primary_per_episode(diff, pc)


def distractor_table(done: list[dict]) -> list[str]:
    """The distractor regime per row: each measure on the correlated held-out episodes (as trained) next to the
    anticorrelated ones (the spinner's motion flipped), and the paired change anticorrelated - correlated."""
    with_anti = [d for d in done if ANTI in d]
    if not with_anti:
        return []
    bound_c = primary_split(with_anti[0]["heldout"])["flow_matching_bound"]
    bound_a = primary_split(with_anti[0][ANTI]["heldout"])["flow_matching_bound"]
    lines = ["", "Distractor: the spinner in the head camera turns with the pan in training and in the correlated "
             "held-out episodes, against it in the anticorrelated ones (the same episodes, seeds and draws per "
             f"frame; the labels robot-only). Single-frame bound on the primary frames: {bound_c:.4f} correlated, "
             f"{bound_a:.4f} anticorrelated (one frame shows the same in both). Each cell: correlated → "
             "anticorrelated.", "",
             "| row | seeds | FM loss, primary | minus the bound, across seeds (95 %) | anti − corr, per seed (95 % "
             "across episodes) | anti − corr, across seeds (95 %) | sampled chunk error, primary | removed | swapped "
             "| other episode | EPE t-8 px |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in ROWS:
        rs = sorted((d for d in with_anti if d["row"] == row), key=lambda r: r["seed"])
        if not rs:
            continue
        sides = {"c": rs, "a": [{**r, **r[ANTI]} for r in rs]}  # the anticorrelated measures in place

        def both(f):
            return f"{f(sides['c'])} → {f(sides['a'])}"

        def excess(side):
            means = [e[0] for e in (bound_excess(r["heldout"]) for r in side) if e is not None]
            return "{:+.4f} ± {:.4f}".format(*t_interval(means)) if len(means) > 1 else \
                (f"{means[0]:+.4f}" if means else "–")

        def split_of(key):
            return lambda side: interval([primary_split(r["heldout"])[key] for r in side])

        def diag(c):
            return lambda side: pct([r["diagnose"][c]["rel"] for r in side if c in r["diagnose"]])

        def epe(side):
            e = [r["flow_epe"] for r in side if r["flow_epe"]]
            return f"{np.mean([x[next(iter(x))]['model'] for x in e]):.1f}" if e else "–"

        changes = [flip_change(r) for r in rs]
        per = " / ".join(f"{m:+.4f} ± {h:.4f}" for m, h in changes)
        across = "{:+.4f} ± {:.4f}".format(*t_interval([m for m, _ in changes])) if len(changes) > 1 else "–"
        lines.append(
            f"| {row} | {len(rs)} | {both(split_of('flow_matching_loss'))} | {both(excess)} | {per} | {across} | "
            f"{both(split_of('sampled_error'))} | "
            f"{both(diag('removed'))} | {both(diag('swapped'))} | {both(diag('other_episode'))} | {both(epe)} |")
    return lines


def precision_table(done: list[dict], oracle: dict | None) -> list[str]:
    """How precisely the eval rollouts' chunks are executed, apart from their direction (so101_sweep_analysis.replan_directions
    read over every replan): one line per row, averaged over its seeds, and the single-frame oracle's."""
    from lerobot_temporalflow.experiments.so101_sweep_analysis import demo_roughness
    from lerobot_temporalflow.sim.so101_sweep import END_TOLERANCE

    rows = [(row, [r["eval"]["replans"] for r in done if r["row"] == row
                   and "roughness_rad" in r["eval"].get("replans", {})]) for row in ROWS]
    rows = [(row, reps) for row, reps in rows if reps]
    if oracle is not None and "roughness_rad" in oracle["replans"]:
        rows.append(("single-frame oracle", [oracle["replans"]]))
    if not rows:
        return []
    lines = ["", f"Closed-loop precision (radians of pan over the eval rollouts' chunks, mean over seeds; an end counts "
                 f"within {END_TOLERANCE}): the chunk's RMS distance to the demonstration at the replans that start at "
                 f"an end (one way only: one frame is enough) and away from the ends (to the right-way "
                 f"continuation), and the RMS second difference inside each chunk (the demonstration's own: "
                 f"{demo_roughness():.3f}).", "",
             "| row | replans at an end | RMSE at an end | RMSE away from the ends | roughness |", "|---|---|---|---|---|"]
    for row, reps in rows:
        lines.append(f"| {row} | {sum(p['at_end_replans'] for p in reps)} | "
                     f"{np.mean([p['at_end_rmse_rad'] for p in reps]):.3f} | "
                     f"{np.mean([p['chunk_rmse_rad'] for p in reps]):.3f} | "
                     f"{np.mean([p['roughness_rad'] for p in reps]):.3f} |")
    return lines


# ------------------------------------------------------------------------------------------------ picture
def picture(root: Path, out_png: Path, rows=("pi05", "queries_l1"), seed: int = 0, pose: int = 10) -> Path:
    """One ambiguous moment of the held-out set: the twin frames at pose index ``pose`` going right and going left
    (same image, same state), their t-15 / t-8 history, the queries model's predicted 8-step flow on t-8, and both
    models' pan chunks (normalized) against the recorded one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    from lerobot.utils.constants import ACTION

    from lerobot_temporalflow.diagnostics import evaluate_batch, load, matched_noise_time
    from lerobot_temporalflow.flow.policy_plane import ImageTransform, transform_image
    from lerobot_temporalflow.sim import so101_sweep
    from lerobot_temporalflow.viz.flow_field import draw_flow_field

    heldout = root / "data" / "heldout"
    models = {row: load(root / "runs" / row / f"seed{seed}" / "train" / "checkpoints" / "last" / "pretrained_model",
                        heldout) for row in rows}
    hist_row = next(r for r in rows if models[r][0].config.uses_history)
    policy_h, _, ds_h, _, _ = models[hist_row]  # ds_h's items carry the labels (the training join)
    cam = policy_h.config.history_camera
    hf = ds_h.hf_dataset.with_format("numpy")
    episode = np.asarray(hf["episode_index"]).reshape(-1)
    frame = np.asarray(hf["frame_index"]).reshape(-1)
    k = np.asarray(hf["labels.pose_index"]).reshape(-1)
    direction = np.asarray(hf["labels.direction"]).reshape(-1)
    ok = (episode == episode[0]) & (k == pose) & (frame >= so101_sweep.PRE_ROLL_FRAMES)  # scored: full history
    twins = [int(np.flatnonzero(ok & (direction == d))[0]) for d in (1, -1)]

    def plane(img):  # (C, H, W) in [0, 1] -> (224, 224, 3) uint8 on the policy plane
        p = transform_image(img[None].float(), ImageTransform(()))[0]
        return (p.clamp(0, 1) * 255).to(torch.uint8).permute(1, 2, 0).numpy()

    fig, axes = plt.subplots(2, 4, figsize=(16, 8))
    for r, i in enumerate(twins):
        chunks = {}
        noise, time = matched_noise_time(policy_h.model, [i], seed, (policy_h.config.chunk_size,
                                                                     policy_h.config.max_action_dim), "cpu")
        for row, (policy, pre, ds, _, _) in models.items():
            batch = pre(torch.utils.data.default_collate([ds[i]]))
            with torch.no_grad():
                chunks[row] = policy.predict_action_chunk(batch, noise=noise)[0, :, 0].numpy()
                if row == hist_row:
                    _, flows, history = evaluate_batch(policy, batch, noise, time)
                    _, valid = policy.flow_target(batch, 8, history)  # (1, 256) label mask
                    truth = batch[ACTION][0, :, 0].numpy()
        raw = ds_h[i][cam]  # (3, C, H, W): t-15, t-8, t
        axes[r, 0].imshow(plane(raw[0]))
        axes[r, 0].set_title(f"frame {frame[i]}: t-15")
        flow8 = flows[8][0].reshape(16, 16, 2).numpy()  # (256, 2) -> (16, 16, 2)
        mask = valid[0].reshape(16, 16).numpy()  # (256,) -> (16, 16): the robot's patches
        axes[r, 1].imshow(draw_flow_field(plane(raw[1]), flow8, mask, upscale=1, gain=2.0))
        axes[r, 1].set_title(f"t-8, {hist_row} predicted flow t-8 -> t (x2)")
        axes[r, 2].imshow(plane(raw[2]))
        axes[r, 2].set_title(f"t (going {'right' if direction[i] > 0 else 'left'}, pose {pose})")
        ax = axes[r, 3]
        ax.plot(truth, "k-", lw=2, label="recorded")
        for row, c in chunks.items():
            ax.plot(c, "--" if row == hist_row else ":", lw=2, label=row)
        ax.set_xlabel("chunk step")
        ax.set_ylabel("shoulder pan (normalized)")
        ax.legend()
        for a in axes[r, :3]:
            a.axis("off")
    same = np.array_equal(np.asarray(ds_h[twins[0]][cam][2]), np.asarray(ds_h[twins[1]][cam][2]))
    fig.suptitle(f"Held-out twins: current frames {'identical' if same else 'DIFFERENT'}, same state; "
                 f"seed {seed} models")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=80)
    return out_png


# ------------------------------------------------------------------------------------------------ main
def prepare_data(root: Path, a) -> None:
    from lerobot_temporalflow.experiments.so101_sweep_analysis import single_frame_bound
    from lerobot_temporalflow.sim.so101_sweep import check_recording, label_sweep_dataset, record_sweep_dataset

    for name, n, seed, distractor in recordings(a):
        ds = root / "data" / name
        if not (ds / "temporal_flow").is_dir():
            t = time.perf_counter()
            print(record_sweep_dataset(ds, n, seed, overwrite=True, progress=not a.quiet, distractor=distractor),
                  flush=True)
            print(label_sweep_dataset(ds, num_workers=1, progress=not a.quiet), flush=True)
            print(f"{name}: recorded and labelled in {time.perf_counter() - t:.0f} s", flush=True)
        try:  # the episodes (and the spinner) asked for, not whatever an earlier run of other options left there
            check_recording(ds, n, seed, distractor)
        except (ValueError, FileNotFoundError) as err:
            raise SystemExit(f"--out {root}: {err}") from None
    proof = root / "data" / "single_frame_bound.json"
    if not proof.is_file():
        proof.write_text(json.dumps(single_frame_bound(root / "data" / "heldout", root / "data" / "train"), indent=1))
    print("single-frame bound (radians^2):", proof.read_text(), flush=True)


def main(argv=None):
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "measure":
        p = argparse.ArgumentParser()
        p.add_argument("cmd")
        p.add_argument("--checkpoint", type=Path, required=True)
        p.add_argument("--heldout", type=Path, required=True)
        p.add_argument("--train", type=Path, default=None)
        p.add_argument("--json", type=Path, required=True)
        m = p.parse_args()
        res = measure(m.checkpoint, m.heldout, m.train)
        m.json.write_text(json.dumps(res, indent=1))
        return res
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("outputs/sweep"))
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    p.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1 of every row")
    p.add_argument("--only-seeds", type=int, nargs="+", default=None, help="these seeds instead of --seeds")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--heldout-episodes", type=int, default=24)  # intervals across episodes that resolve a 40 % gain
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--save-every", type=int, default=500)
    p.add_argument("--diagnose-frames", type=int, default=96)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--eval-length", type=int, default=140)  # so101_sweep.EPISODE_LENGTH: the demos need 100
    p.add_argument("--eval-seed", type=int, default=100_000)
    p.add_argument("--oracle-episodes", type=int, default=50,
                   help="episodes of the single-frame oracle's closed-loop ceiling (0: skip it)")
    p.add_argument("--results", default=str(REPO / "docs" / "history_task_runs_v2"),
                   help="finished row-seeds are kept here (and skipped from here); '' to keep nothing")
    p.add_argument("--init-from", default="",
                   help="fine-tune every row-seed from this single-frame checkpoint (--policy.init_from_pi05; "
                        "'{seed}' in it becomes the seed), e.g. OUT/runs/pi05/seed{seed}/train/checkpoints/last/"
                        "pretrained_model")
    p.add_argument("--distractor", action="store_true",
                   help="issue 32's third regime: a spinner in the head camera turning with the pan in the training "
                        "and held-out episodes, and the held-out episodes again with it turning against the pan "
                        "(both measured; the table sets them side by side)")
    p.add_argument("--record-only", action="store_true",
                   help="record and label the recordings (and the single-frame proof), and stop")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--nice", type=int, default=10)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--table", action="store_true", help="print the table of finished row-seeds and stop")
    p.add_argument("--replans", action="store_true",
                   help="re-read the kept rollout logs of finished row-seeds (and the oracle's) at the replans, and stop")
    p.add_argument("--offline-at", type=int, nargs="+", default=None, metavar="STEP",
                   help="the held-out measures of the saved checkpoints at these steps of the trained --rows / seeds "
                        "(kept as <row>_seed<k>_at<step>.json; the table shows them per step), and stop")
    p.add_argument("--curve", action="store_true",
                   help="closed-loop success of every saved checkpoint of the trained --rows / seeds, and stop")
    p.add_argument("--eval-settings", nargs="*", choices=list(EVAL_SETTINGS), default=None, metavar="SETTING",
                   help="evaluate the final checkpoint of the trained --rows / seeds under these EVAL_SETTINGS entries "
                        f"(eval-time --policy.* overrides; none named: all of {', '.join(EVAL_SETTINGS)}), and stop")
    p.add_argument("--train-only", action="store_true",
                   help="train (or resume) every row-seed and stop; a later run without it measures them")
    p.add_argument("--picture", type=Path, default=None,
                   help="draw one ambiguous moment with the seed-0 pi05 and queries_l1 models to this PNG and stop")
    a = p.parse_args(argv)
    root = a.out.resolve()
    seeds = a.only_seeds if a.only_seeds is not None else range(a.seeds)
    if a.table:
        print(table(root, a.results or None))
        return None
    if a.picture:
        print(picture(root, a.picture))
        return None
    if a.replans:
        return refresh_replans(root, a)
    if a.curve:
        return [success_curve(root, row, seed, a) for row in a.rows for seed in seeds]
    if a.offline_at is not None:
        return [offline_at(root, row, seed, step, a) for step in a.offline_at for seed in seeds for row in a.rows]
    if a.eval_settings is not None:
        names = a.eval_settings or list(EVAL_SETTINGS)
        return [eval_settings(root, row, seed, a, names) for row in a.rows for seed in seeds]
    if not a.train_only:
        prepare_data(root, a)
        if a.record_only:
            return None
    elif not (root / "data" / "train" / "temporal_flow").is_dir():
        raise SystemExit(f"--train-only: no labelled training recording at {root / 'data' / 'train'} yet")
    order = [(row, seed) for seed in seeds for row in a.rows]  # every row's seed 0 first
    for seed in seeds:
        init_checkpoint(a, seed)  # a wrong --init-from stops here, not after the first trainings
    with ThreadPoolExecutor(max_workers=a.jobs) as pool:
        results = list(pool.map(lambda rs: row_seed(root, rs[0], rs[1], a), order))
    if a.train_only:
        return results
    if a.oracle_episodes > 0:
        oracle_stage(root, a)
    text = table(root, a.results or None)
    (root / "table.md").write_text(text + "\n")
    print(text)
    return results


if __name__ == "__main__":
    main()
