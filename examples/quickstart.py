"""The README's first command (`make quickstart`): the whole product end to end on an embedded default.

SO-101 pick-and-place in MuJoCo (CPU-friendly): record scripted demonstrations as a LeRobotDataset v3, label them
with robot-surface flow (configs/embodiments/so101_front.yaml), train the tiny TemporalFlow model with
`lerobot-train --policy.type=temporalflow`, evaluate it with `lerobot-eval --env.type=so101_pickplace`, draw the
flow field and write outputs/quickstart/report.md. Its wall time per stage, with the machine it was measured on:
docs/results.md, "End-to-end runs".

LIBERO end to end (slower: LIBERO renders every step): examples/libero_end_to_end.py.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="outputs/quickstart")
    ap.add_argument("--episodes", type=int, default=12, help="scripted demonstrations to record")
    ap.add_argument("--steps", type=int, default=300, help="lerobot-train steps of the tiny model")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--eval-episodes", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from lerobot_temporalflow.experiments.so101_runs import quickstart

    result = quickstart(args.out, episodes=args.episodes, steps=args.steps, eval_episodes=args.eval_episodes,
                        seed=args.seed, batch_size=args.batch_size)
    print(f"\nreport: {result['report']}\nflow field: {result['picture']}")


if __name__ == "__main__":
    main()
