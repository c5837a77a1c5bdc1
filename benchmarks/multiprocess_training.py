"""Two-process data-parallel training through lerobot-train (torchrun + gloo on CPU), measured in one run:

* sweep: every history_mode, with and without the flow loss (sidecar labels), 2 processes x 3 steps each, plus one
  run with `--accelerator.ddp.find_unused_parameters=false` (expected to fail: pi05 leaves parameters unused);
* agreement: the same global batch (4) and seed in 1 process x batch 4 and 2 processes x batch 2 over 20 steps,
  against the spread of two 1-process runs with different seeds (the flow-matching noise cannot match: LeRobot seeds
  every rank alike, so both ranks draw the same noise where one process draws four independent ones; the curves can
  only agree statistically); then the 2-process checkpoint is evaluated with lerobot-eval --policy.path on the toy env.

    python benchmarks/multiprocess_training.py [--only sweep|agreement] [--out outputs/bench_ddp]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lerobot_temporalflow.experiments.cli_runs import parse_train_losses, run_logged, subprocess_env  # noqa: E402

BIN = Path(sys.executable).parent
# the two CI covers (tests/policy/test_multiprocess_training.py) last
SWEEP = [("q8_only", 1.0), ("q8_only", 0.0), ("q15_only", 1.0), ("q15_only", 0.0), ("multi_frame", 1.0),
         ("none", 1.0), ("queries", 1.0), ("queries", 0.0)]


def train_cmd(root, repo_id, camera, out, *, nproc, batch, steps, seed=1000, extra=()):
    launch = ([str(BIN / "torchrun"), "--standalone", f"--nproc_per_node={nproc}", str(BIN / "lerobot-train")]
              if nproc > 1 else [str(BIN / "lerobot-train")])
    return [*launch, "--policy.type=temporalflow", "--policy.model_size=tiny", f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}", f"--policy.history_camera={camera}", "--policy.device=cpu",
            "--policy.push_to_hub=false", "--policy.chunk_size=16", "--policy.tokenizer_max_length=64",
            f"--steps={steps}", f"--batch_size={batch}", "--num_workers=0", f"--save_freq={steps}", "--log_freq=1",
            "--env_eval_freq=0", f"--seed={seed}", f"--output_dir={out}", *extra]


def sweep(out: Path):
    from lerobot_temporalflow.data.labelling import label_dataset
    from lerobot_temporalflow.data.synthetic import LIBERO_YAML, make_libero_like_dataset

    root = out / "libero_tiny"
    if not (root / "temporal_flow" / "manifest.json").is_file():
        make_libero_like_dataset(root, lengths=(20, 18))
        label_dataset(root, LIBERO_YAML, num_workers=1, progress=False)
    bad = out / "sweep" / "find_unused_false.log"
    try:
        run_logged(train_cmd(root, "local/libero_tiny", "observation.images.image", out / "sweep" / "fu_false",
                             nproc=2, batch=2, steps=3, extra=("--accelerator.ddp.find_unused_parameters=false",)),
                   bad, timeout=900)
        print("find_unused_parameters=false: trained (unexpected)", flush=True)
    except RuntimeError:
        text = bad.read_text()
        hint = next((ln.strip() for ln in text.splitlines() if "Expected to have finished reduction" in ln
                     or "did not receive grad" in ln), text.strip().splitlines()[-1])
        print(f"find_unused_parameters=false: fails as expected: {hint[:200]}", flush=True)
    rows = []
    for mode, lam in SWEEP:
        name = f"{mode}_flow{lam:g}"
        t0 = time.perf_counter()
        run_logged(train_cmd(root, "local/libero_tiny", "observation.images.image", out / "sweep" / name, nproc=2,
                             batch=2, steps=3, extra=(f"--policy.history_mode={mode}",
                                                      f"--policy.flow_loss_weight={lam}")),
                   out / "sweep" / f"{name}.log", timeout=900)
        log = (out / "sweep" / f"{name}.log").read_text()
        losses = parse_train_losses(out / "sweep" / f"{name}.log")
        ok = "Effective batch size: 2 x 2 dp workers" in log and [r["smpl"] for r in losses] == [4, 8, 12]
        rows.append((name, ok, losses[-1]["loss"], losses[-1].get("flow_loss"), time.perf_counter() - t0))
        print(f"sweep {name:22s} world_size_2={ok} last loss {losses[-1]['loss']:.3f} flow_loss "
              f"{losses[-1].get('flow_loss')} ({rows[-1][-1]:.0f} s)", flush=True)
    return rows


def agreement(out: Path, steps: int = 20, lr: float = 1e-3):
    from lerobot_temporalflow.data.synthetic import make_toy_dataset

    root = out / "tiny"
    if not (root / "meta" / "info.json").is_file():
        make_toy_dataset(root)
    cam = "observation.images.head"
    runs = {"1proc": dict(nproc=1, batch=4, seed=1000), "2proc": dict(nproc=2, batch=2, seed=1000),
            "1proc_seed1001": dict(nproc=1, batch=4, seed=1001)}
    curves, walls = {}, {}
    for name, kw in runs.items():
        # a high constant-ish lr (no warmup) so that the loss falls within the run: the curves then compare the
        # learning, not only the per-step noise (pi05's default warmup keeps the tiny model still for 20 steps)
        extra = (f"--policy.optimizer_lr={lr}", "--policy.scheduler_warmup_steps=1", f"--policy.scheduler_decay_lr={lr}")
        walls[name] = run_logged(train_cmd(root, "local/tiny", cam, out / "agree" / name, steps=steps, extra=extra,
                                           **kw),
                                 out / "agree" / f"{name}.log", timeout=1200)
        rows = parse_train_losses(out / "agree" / f"{name}.log")
        assert [r["smpl"] for r in rows] == [4 * (i + 1) for i in range(steps)], (name, rows)
        curves[name] = [r["loss"] for r in rows]
    a, b, c = curves["1proc"], curves["2proc"], curves["1proc_seed1001"]
    d_world = statistics.mean(abs(x - y) for x, y in zip(a, b))
    d_seed = statistics.mean(abs(x - y) for x, y in zip(a, c))
    for i in range(steps):
        print(f"step {i + 1:2d}  1proc {a[i]:.3f}  2proc {b[i]:.3f}  1proc(seed+1) {c[i]:.3f}")
    print(f"first 5 / last 5 steps, mean loss: 1proc {statistics.mean(a[:5]):.3f} -> {statistics.mean(a[-5:]):.3f}, "
          f"2proc {statistics.mean(b[:5]):.3f} -> {statistics.mean(b[-5:]):.3f}, "
          f"1proc(seed+1) {statistics.mean(c[:5]):.3f} -> {statistics.mean(c[-5:]):.3f}")
    print(f"mean loss over {steps} steps: 1proc {statistics.mean(a):.4f}  2proc {statistics.mean(b):.4f}  "
          f"1proc(seed+1) {statistics.mean(c):.4f}")
    print(f"mean |loss_1proc - loss_2proc| per step = {d_world:.4f}; seed-to-seed (1proc) = {d_seed:.4f}; "
          f"ratio {d_world / d_seed:.2f} (<= ~1: two processes differ from one no more than a reseed does)")
    ckpt = out / "agree" / "2proc" / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    ev = out / "agree" / "eval"
    run_logged([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=temporalflow_toy",
                "--env.episode_length=20", "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=false",
                "--policy.device=cpu", f"--output_dir={ev}"], out / "agree" / "eval.log", timeout=900)
    info = json.loads((ev / "eval_info.json").read_text())
    print(f"lerobot-eval --policy.path=<2-process checkpoint>: {info['overall']['n_episodes']} episodes, "
          f"avg_sum_reward {info['overall']['avg_sum_reward']:.3f}")
    print("wall s: " + ", ".join(f"{k} {v:.0f}" for k, v in walls.items()))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", choices=("sweep", "agreement"), default=None)
    p.add_argument("--out", type=Path, default=REPO / "outputs" / "bench_ddp")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--lr", type=float, default=1e-3, help="agreement runs: peak = final lr, one warmup step")
    args = p.parse_args()
    env = subprocess_env()
    assert env["OMP_NUM_THREADS"]  # one thread per rank (the two ranks share the cores)
    if args.only in (None, "agreement"):
        agreement(args.out, args.steps, args.lr)
    if args.only in (None, "sweep"):
        sweep(args.out)


if __name__ == "__main__":
    main()
