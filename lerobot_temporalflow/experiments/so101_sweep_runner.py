"""The SO-101 sweep experiment's runner: record and label, train every row x seed with ``lerobot-train``, measure
(held-out, diagnose, ``lerobot-eval``), keep the results, print the tables. The user-facing description and the
commands: examples/so101_sweep_experiment.py, which calls ``main``.

Each stage of a row-seed writes under OUT/runs/<row>/seed<k>/ and is skipped where its output exists; a killed
training resumes from its last checkpoint (``lerobot-train --resume=true``). The held-out measure runs in a process
of its own: ``python -m lerobot_temporalflow.experiments.so101_sweep_runner measure --checkpoint ... --json ...``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from lerobot_temporalflow.experiments.cli_runs import VENV_BIN, run_logged, tiny_train_argv
from lerobot_temporalflow.experiments.so101_runs import history_flags
from lerobot_temporalflow.experiments.so101_sweep_heldout import measure, picture
from lerobot_temporalflow.experiments.so101_sweep_tables import (
    ANTI, EMA_ROWS, ORACLE_RESULT, ROWS, bound_excess, primary_split, table)

MODULE = "lerobot_temporalflow.experiments.so101_sweep_runner"  # `python -m MODULE measure`: measure_stage's process
# --results' default: the kept runs of docs/history_task.md in the checkout the package is imported from (an editable
# install: lerobot_temporalflow/ at the repository's root); a package installed elsewhere keeps them under the current
# directory.
_CHECKOUT = Path(__file__).resolve().parents[2]
RESULTS = ((_CHECKOUT if (_CHECKOUT / "docs" / "history_task.md").is_file() else Path())
           / "docs" / "history_task_runs_v2")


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
        if getattr(a, "robot_free_history", False) and mode != "none":
            from lerobot_temporalflow.sim.so101_sweep import ROBOT_FREE_CAMERA_KEY

            extra.append(f"--policy.history_camera={ROBOT_FREE_CAMERA_KEY}")  # the labels are that view's too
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
        # -P: the package as the environment resolves it (as for lerobot-train and lerobot-eval), not the cwd's
        run_logged(["nice", "-n", str(a.nice), sys.executable, "-P", "-m", MODULE, "measure", f"--checkpoint={ckpt}",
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
ANTI_HELDOUT = "heldout_anti"


def distractor_shape(a) -> str:
    """The distractor's shape of an experiment (--distractor-shape; the spinner for callers that predate it)."""
    return getattr(a, "distractor_shape", "spinner")


def pan_end(a) -> float:
    """The sweep's amplitude of an experiment (--pan-end, checked; so101_sweep.PAN_END where it is not given)."""
    from lerobot_temporalflow.sim.so101_sweep import PAN_END, check_pan_end

    value = getattr(a, "pan_end", None)
    return PAN_END if value is None else check_pan_end(value)


def variant_fields(a) -> dict:
    """What a result keeps of the experiment's task variant beyond the distractor, where it is not the default (results
    measured before these variants have none): the amplitude (--pan-end), the robot not drawn (--hide-robot), the
    history read from the head camera without the robot (--robot-free-history). The eval stage passes each on as
    ``--env.<key>=``."""
    from lerobot_temporalflow.sim.so101_sweep import PAN_END

    return {**({} if pan_end(a) == PAN_END else {"pan_end": pan_end(a)}),
            **{key: True for key in ("hide_robot", "robot_free_history") if getattr(a, key, False)}}


# What a kept result must share with the run (variant_fields' keys; absent: the default): key -> (the runner's flag,
# how a value reads in the message refusing a mix)
VARIANT_CHECKS = {
    "pan_end": ("--pan-end", lambda v: f"amplitude pan_end={'default' if v is None else v}"),
    "hide_robot": ("--hide-robot", lambda v: f"the robot {'hidden' if v else 'drawn'}"),
    "robot_free_history": ("--robot-free-history",
                           lambda v: "the history from the robot-free view" if v else "the history from the head camera"),
}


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
                    *(["--env.distractor=correlated", f"--env.distractor_shape={distractor_shape(a)}"]
                      if getattr(a, "distractor", False) else []),
                    *(f"--env.{k}={str(v).lower() if isinstance(v, bool) else v}"
                      for k, v in variant_fields(a).items()),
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


def refresh_replans(root: Path, a) -> None:
    """replan_directions (so101_sweep_analysis) again over the rollout logs the finished row-seeds, their budget
    curves and the oracle wrote (after a change to how a replan is read: the rollouts themselves are not re-run);
    rewrites their results in place."""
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
            # the oracle replans as the rows do (single_frame_oracle_success's n_action_steps)
            found["replans"] = replan_directions(oracle_log, found.get("n_action_steps", 16), keep_records=False)
            path.write_text(json.dumps(found, indent=1))


def replan_summary(rollout_log: Path, ckpt: Path, n_action_steps: int | None = None) -> dict:
    """replan_directions (so101_sweep_analysis) of an eval's rollouts at the checkpoint's replan interval, or the
    eval's own ``n_action_steps`` where it overrode it (its summary: the rollout log keeps the per-replan records)."""
    from lerobot_temporalflow.experiments.so101_sweep_analysis import replan_directions

    if not rollout_log.is_file():
        return {}
    n_action_steps = n_action_steps or json.loads((ckpt / "config.json").read_text())["n_action_steps"]
    return {"replans": replan_directions(rollout_log, n_action_steps, keep_records=False)}


def oracle_stage(root: Path, a) -> dict:
    """The closed-loop ceiling of a single-frame policy (so101_sweep_analysis.single_frame_oracle_success: LeRobot's
    eval loop on the same env, episode length and seeds as the rows), once per experiment; kept next to the
    results."""
    from lerobot_temporalflow.experiments.so101_sweep_analysis import single_frame_oracle_success

    out = root / "data" / "single_frame_oracle.json"
    kept = Path(a.results) / ORACLE_RESULT if a.results else None
    for path in (kept, out):
        if path is not None and path.is_file():
            found = json.loads(path.read_text())
            if found["n"] == a.oracle_episodes:
                return found
    res = single_frame_oracle_success(a.oracle_episodes, seed=a.eval_seed, episode_length=a.eval_length,
                                      rollout_log=root / "data" / "oracle_rollouts.jsonl", pan_end=pan_end(a))
    out.write_text(json.dumps(res, indent=1))
    if kept is not None:
        kept.parent.mkdir(parents=True, exist_ok=True)
        kept.write_text(json.dumps(res, indent=1))
    return res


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
            if a.distractor and result.get("distractor_shape", "spinner") != distractor_shape(a):
                raise SystemExit(f"{path}: measured with the {result.get('distractor_shape', 'spinner')} as the "
                                 f"distractor, this run asks for the {distractor_shape(a)}: keep each shape's results "
                                 "in its own --out and --results")
            variant = variant_fields(a)
            for key, (flag, reads) in VARIANT_CHECKS.items():
                if result.get(key) != variant.get(key):
                    raise SystemExit(f"{path}: measured with {reads(result.get(key))}, this run asks for "
                                     f"{reads(variant.get(key))} ({flag}): keep each variant's results in its own "
                                     "--out and --results")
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
    result.update(variant_fields(a))
    if a.distractor:
        result["distractor"] = "correlated"  # training, held-out and eval episodes
        result["distractor_shape"] = distractor_shape(a)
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


# ------------------------------------------------------------------------------------------------ main
def prepare_data(root: Path, a) -> None:
    from lerobot_temporalflow.experiments.so101_sweep_analysis import single_frame_bound
    from lerobot_temporalflow.sim.so101_sweep import check_recording, label_sweep_dataset, record_sweep_dataset

    for name, n, seed, distractor in recordings(a):
        ds = root / "data" / name
        if not (ds / "temporal_flow").is_dir():
            t = time.perf_counter()
            print(record_sweep_dataset(ds, n, seed, overwrite=True, progress=not a.quiet, distractor=distractor,
                                       distractor_shape=distractor_shape(a), pan_end=pan_end(a),
                                       hide_robot=getattr(a, "hide_robot", False),
                                       robot_free_history=getattr(a, "robot_free_history", False)), flush=True)
            print(label_sweep_dataset(ds, num_workers=1, progress=not a.quiet), flush=True)
            print(f"{name}: recorded and labelled in {time.perf_counter() - t:.0f} s", flush=True)
        try:  # the episodes (and the spinner) asked for, not whatever an earlier run of other options left there
            check_recording(ds, n, seed, distractor, distractor_shape(a), pan_end(a), getattr(a, "hide_robot", False),
                            getattr(a, "robot_free_history", False))
        except (ValueError, FileNotFoundError) as err:
            raise SystemExit(f"--out {root}: {err}") from None
    proof = root / "data" / "single_frame_bound.json"
    if not proof.is_file():
        proof.write_text(json.dumps(single_frame_bound(root / "data" / "heldout", root / "data" / "train"), indent=1))
    print("single-frame bound (radians^2):", proof.read_text(), flush=True)


def measure_main(argv) -> dict:
    """``measure --checkpoint CKPT --heldout DIR [--train DIR] --json OUT``: measure_stage's process."""
    p = argparse.ArgumentParser(prog=f"python -m {MODULE} measure")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--heldout", type=Path, required=True)
    p.add_argument("--train", type=Path, default=None)
    p.add_argument("--json", type=Path, required=True)
    m = p.parse_args(argv)
    res = measure(m.checkpoint, m.heldout, m.train)
    m.json.write_text(json.dumps(res, indent=1))
    return res


def main(argv=None, description: str | None = None):
    """The experiment's command line (examples/so101_sweep_experiment.py passes its own docstring as the
    ``description``); ``measure`` first: measure_main."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["measure"]:
        return measure_main(argv[1:])
    p = argparse.ArgumentParser(description=description or __doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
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
    p.add_argument("--results", default=str(RESULTS),
                   help="finished row-seeds are kept here (and skipped from here); '' to keep nothing")
    p.add_argument("--init-from", default="",
                   help="fine-tune every row-seed from this single-frame checkpoint (--policy.init_from_pi05; "
                        "'{seed}' in it becomes the seed), e.g. OUT/runs/pi05/seed{seed}/train/checkpoints/last/"
                        "pretrained_model")
    p.add_argument("--distractor", action="store_true",
                   help="issue 32's third regime: a spinner in the head camera turning with the pan in the training "
                        "and held-out episodes, and the held-out episodes again with it turning against the pan "
                        "(both measured; the table sets them side by side)")
    p.add_argument("--distractor-shape", default="spinner", choices=["spinner", "stripes"],
                   help="with --distractor: the spinner, or a band of stripes scrolling with the pan behind the arm "
                        "across the whole view (sim.so101_sweep.DISTRACTOR_SHAPES)")
    p.add_argument("--pan-end", type=float, default=None,
                   help="the sweep's amplitude in radians (default: sim.so101_sweep.PAN_END; smaller: the "
                        "small-motion variant, the robot's motion small in the image beside the distractor's)")
    p.add_argument("--hide-robot", action="store_true",
                   help="the positive control of the distractor regime: the robot not drawn, the distractor the only "
                        "motion in the image (with --distractor)")
    p.add_argument("--robot-free-history", action="store_true",
                   help="the positive control with the robot in view (with --distractor): the head camera recorded "
                        "again without the robot, and the history rows read their history from that view "
                        "(--policy.history_camera); the current frame still shows the arm")
    p.add_argument("--record-only", action="store_true",
                   help="record and label the recordings (and the single-frame proof), and stop")
    p.add_argument("--jobs", type=int, default=1,
                   help="row-seeds (or --offline-at measures) run at once, one core each")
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
    if a.distractor_shape != "spinner" and not a.distractor:
        p.error(f"--distractor-shape {a.distractor_shape} is the distractor regime's: add --distractor")
    for flag, on in (("--hide-robot", a.hide_robot), ("--robot-free-history", a.robot_free_history)):
        if on and not a.distractor:
            p.error(f"{flag} is a positive control of the distractor regime: add --distractor")
    if a.hide_robot and a.robot_free_history:
        p.error("--hide-robot and --robot-free-history are two positive controls: ask for one")
    try:
        pan_end(a)
    except ValueError as err:
        p.error(f"--pan-end: {err}")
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
    if a.offline_at is not None:  # each measure its own subprocess (measure_stage): --jobs of them at once
        todo = [(row, seed, step) for step in a.offline_at for seed in seeds for row in a.rows]
        with ThreadPoolExecutor(max_workers=a.jobs) as pool:
            return list(pool.map(lambda job: offline_at(root, *job, a), todo))  # job: (row, seed, step)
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
