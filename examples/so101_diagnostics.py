"""Does the temporal pathway carry history? (issue 12) Train tiny rows on the SO-101 experiment's data and run
`lerobot-temporalflow-diagnose` on each: held-out action loss with correct / removed / swapped / other-episode
history at matched noise and time, D8/D15 flow EPE against zero and mean flow, and grad_share_temp from the
training log.

    python examples/so101_experiment.py ...                 # records + labels outputs/so101_experiment/data first
    python examples/so101_diagnostics.py --steps 240 --rows queries:1 multi_frame queries:0 queries:10 none

A row is `history_mode[:lambda]` (lambda = --policy.flow_loss_weight, default 1). Writes <out>/report.md (the tables,
also printed) and <out>/diag/<row>/{diagnostics.json, flow_fields.png}. A row whose diagnostics.json was measured
with the same settings is read back, not trained again, so a stopped run goes on where it was (a row killed
mid-training starts again); --fresh measures every row anew.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from lerobot_temporalflow.diagnostics import diagnose
from lerobot_temporalflow.experiments.cli_runs import finished_result
from lerobot_temporalflow.experiments.so101_runs import train

REPO = Path(__file__).resolve().parents[1]


def parse_row(text: str) -> tuple[str, str, float]:
    mode, _, lam = text.partition(":")
    lam = float(lam) if lam else 1.0
    return (f"{mode}_l{lam:g}" if mode in ("queries", "q8_only", "q15_only") else mode), mode, lam


def grad_share(log: Path) -> dict[str, float]:
    """Mean of each grad_share_temp_* over the logged windows of a lerobot-train log (the second half of training,
    where the decoders' FiLM has left its zero init)."""
    import re

    values: dict[str, list[float]] = {}
    for line in Path(log).read_text(errors="replace").splitlines():
        for key, val in re.findall(r"(grad_share_temp_\w+):([-0-9.e]+)", line):
            values.setdefault(key, []).append(float(val))
    return {k: float(np.mean(v[len(v) // 2:])) for k, v in values.items() if v}


def table(rows: list[dict]) -> str:
    def rel(r, c):
        x = r["loss"].get(c, {}).get("relative_change")
        return "n/a" if x is None else f"{100 * x['rel']:+.3f} % ± {100 * x['ci95']:.3f}"

    def epe(r, rho, key):
        f = r["flow"].get(str(rho)) or r["flow"].get(rho)
        return "" if not f or not f.get("valid_frames") else f"{f[key]['mean']:.2f}"

    lines = ["| row | held-out action loss | removed | swapped | other episode | EPE8 px (zero / mean) | "
             "EPE15 px (zero / mean) | grad share queries / VLM |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c = r["loss"]["correct"]
        g = r.get("grad_share", {})
        share = (f"{g['grad_share_temp_queries']:.3f} / {g.get('grad_share_temp_vlm', float('nan')):.3f}"
                 if "grad_share_temp_queries" in g else "")  # the flow term's share; no queries, no flow term
        e8 = f"{epe(r, 8, 'epe_px')} ({epe(r, 8, 'zero_flow_epe_px')} / {epe(r, 8, 'mean_flow_epe_px')})"
        e15 = f"{epe(r, 15, 'epe_px')} ({epe(r, 15, 'zero_flow_epe_px')} / {epe(r, 15, 'mean_flow_epe_px')})"
        lines.append(f"| {r['name']} | {c['mean']:.4f} ± {c['ci95']:.4f} | {rel(r, 'removed')} | {rel(r, 'swapped')} | "
                     f"{rel(r, 'other_episode')} | {e8 if r['flow'] else ''} | {e15 if r['flow'] else ''} | {share} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=Path("outputs/so101_experiment/data"),
                   help="folder with so101_train/ and so101_heldout/ (labelled; examples/so101_experiment.py)")
    p.add_argument("--train-root", type=Path, default=None, help="default: <data>/so101_train")
    p.add_argument("--heldout-root", type=Path, default=None, help="default: <data>/so101_heldout")
    p.add_argument("--out", type=Path, default=Path("outputs/so101_diagnostics"))
    p.add_argument("--rows", nargs="+", default=["queries:1", "multi_frame", "queries:0", "queries:10", "none"])
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-frames", type=int, default=96, help="held-out frames the diagnostic evaluates")
    p.add_argument("--fresh", action="store_true", help="train and diagnose every row again, finished or not")
    a = p.parse_args(argv)
    train_root = (a.train_root or a.data / "so101_train").resolve()
    held_root = (a.heldout_root or a.data / "so101_heldout").resolve()
    out = a.out.resolve()
    log_freq = max(1, min(25, a.steps // 4))  # so101_runs.train's --log_freq
    results = []
    for name, mode, lam in map(parse_row, a.rows):
        run = out / "runs" / name
        settings = {"steps": a.steps, "batch_size": a.batch_size, "lr": a.lr, "seed": a.seed,
                    "max_frames": a.max_frames, "train_root": str(train_root), "heldout_root": str(held_root)}
        done = out / "diag" / name / "diagnostics.json"
        if not a.fresh and (kept := finished_result(done, settings, name)) is not None:
            results.append(kept)
            continue
        shutil.rmtree(run, ignore_errors=True)
        extra = ["--policy.scheduler_decay_lr=1e-5"]
        if mode != "none":
            extra.append(f"--policy.grad_share_freq={log_freq}")  # one measurement per logged window
        if mode in ("queries", "q8_only", "q15_only"):
            extra.append(f"--policy.flow_loss_weight={lam}")
        commit = subprocess.run(["git", "-C", str(REPO), "log", "--oneline", "-1"], capture_output=True,
                                text=True).stdout.strip()
        tr = train(train_root, run, history_mode=mode, steps=a.steps, batch_size=a.batch_size, seed=a.seed, lr=a.lr,
                   extra=extra)
        t = time.perf_counter()
        rep = diagnose(tr["checkpoint"], held_root, out_dir=out / "diag" / name, max_frames=a.max_frames,
                       seed=a.seed)
        rep.update(name=name, steps=a.steps, commit=commit, train_s=tr["train_s"], diag_s=time.perf_counter() - t,
                   grad_share=grad_share(tr["log"]), settings=settings)
        done.write_text(json.dumps(rep, indent=1))
        results.append(rep)
        print(name, {k: rep[k] for k in ("commit", "train_s", "diag_s", "grad_share")}, flush=True)
    text = (f"Tiny rows, {a.steps} steps x batch {a.batch_size}, lr {a.lr}, seed {a.seed}, on {train_root}; "
            f"diagnostic on {results[0]['frames']} frames of {held_root}.\n\n{table(results)}\n")
    (out / "report.md").write_text(text)
    print(text)
    return results


if __name__ == "__main__":
    main()
