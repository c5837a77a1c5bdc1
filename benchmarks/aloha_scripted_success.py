"""Scripted ALOHA demos: success of the scripted end-effector run and of its joint replay (the episode a recording
keeps), per task over consecutive seeds, physics only (no camera: the recorder renders only kept episodes).

    python benchmarks/aloha_scripted_success.py [--seeds 20] [--first-seed 0] [--duration 400]

Measured on this 2-core CPU (shared with another job), gym-aloha 0.1.5, MuJoCo 3.3.7, dm_control 1.0.34, seeds 0-19,
400 steps (8 s at 50 Hz), one run:

| task | end-effector run | joint replay (kept) | replay 95 % Wilson | seconds |
|---|---|---|---|---|
| transfer_cube | 20/20 | 20/20 | [0.84, 1.00] | 67 |
| insertion | 20/20 | 20/20 | [0.84, 1.00] | 80 |

Without the recorder's stiffer weld (gym-aloha's own solimp .25 .25) the end-effector run reached 0/3 cube transfers and
0/3 insertions on seeds 0-2: the grippers trail the mocap targets by 1.6-1.8 cm on average (up to 6 cm) against the
joints' friction, against 1.7 mm (max 6 mm) with MuJoCo's default weld impedance (seed 0, after step 50).
"""

from __future__ import annotations

import argparse
import json
import time

from lerobot_temporalflow.sim.aloha import DURATION, TASKS, dry_run
from lerobot_temporalflow.experiments.statistics import wilson_interval


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--duration", type=int, default=DURATION, help="control steps per demo")
    ap.add_argument("--tasks", default=",".join(TASKS))
    args = ap.parse_args()
    print("| task | end-effector run | joint replay (kept) | replay 95 % Wilson | seconds |\n|---|---|---|---|---|")
    out = {}
    for task in args.tasks.split(","):
        t0 = time.perf_counter()
        rows = dry_run(task, range(args.first_seed, args.first_seed + args.seeds), args.duration)
        dt = time.perf_counter() - t0
        k_ee, k = sum(r["ee_success"] for r in rows), sum(r["success"] for r in rows)
        lo, hi = wilson_interval(k, len(rows))
        print(f"| {task} | {k_ee}/{len(rows)} | {k}/{len(rows)} | [{lo:.2f}, {hi:.2f}] | {dt:.0f} |", flush=True)
        out[task] = {"failed_seeds": [r["seed"] for r in rows if not r["success"]], "episodes": rows}
    print(json.dumps({t: v["failed_seeds"] for t, v in out.items()}))


if __name__ == "__main__":
    main()
