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
  twin has its full history), next to the exact single-frame bound at the same draws
  (so101_sweep_analysis.flow_matching_bound), paired frame by frame; the other scored frames and the pre-roll apart;
- the squared error of one sampled chunk, next to the perfect single-frame sampler's, measured by running it;
- `lerobot-temporalflow-diagnose`: removed / swapped / other-episode history;
- `lerobot-eval --env.type=so101_sweep` success with its Wilson interval, and at each replan whether the chunk went
  the right way (so101_sweep_analysis.replan_directions); the single-frame ceiling by the Bayes single-frame
  sampler acting through LeRobot's eval loop (so101_sweep_analysis.single_frame_oracle_success).

With --distractor (issue 32's third regime) a spinner in the head camera turns with the robot's pan in the training
episodes and in the held-out ones ("correlated"), and the held-out episodes are recorded a second time with the same
seeds and the spinner turning against the pan ("anticorrelated", OUT/data/heldout_anti): the held-out measures and
the diagnostic run on both, and a table sets them side by side per row with the paired change (anticorrelated -
correlated). The labels stay robot-only. A row that reads "whatever moves" pays for it on the flipped episodes; a
single-frame row cannot (the single-frame distribution is the same in both: so101_sweep.DISTRACTORS).
--distractor-shape stripes puts a stronger mover there instead: a band of stripes behind the arm across the whole
view, scrolling the way the arm moves in the image (so101_sweep.DISTRACTOR_SHAPES). --pan-end 0.2 sweeps a
smaller amplitude (0.7 rad by default): the robot's motion small in the image beside the distractor's, which keeps
its own (so101_sweep.distractor_gain). --hide-robot is that regime's positive control: the robot is not drawn, so
the distractor is the only motion in the image, and a history row that beats the bound there reads it.

Each row-seed writes its stages under OUT/runs/<row>/seed<k>/ and skips what exists; a killed training resumes from
its last checkpoint (`lerobot-train --resume=true`, a checkpoint every --save-every steps), so the whole table
survives being stopped. `--jobs 2` runs two row-seeds at once (one core each).

The runner is lerobot_temporalflow/experiments/so101_sweep_runner.py (the stages; the tables in so101_sweep_tables,
the held-out measure in so101_sweep_heldout, the bounds in so101_sweep_analysis).
"""

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot_temporalflow.experiments.so101_sweep_runner import main  # noqa: E402  (after the environment)

if __name__ == "__main__":
    main(description=__doc__)
