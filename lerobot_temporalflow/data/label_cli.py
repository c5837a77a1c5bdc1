"""lerobot-temporalflow-label: robot-surface temporal-flow labels for a LeRobotDataset (paper §III-B).

    lerobot-temporalflow-label <dataset root | repo id> configs/embodiments/libero_panda_agentview.yaml
    lerobot-temporalflow-label ROOT EMB --num-shards 8 --shard-index $SLURM_ARRAY_TASK_ID   # job array, parts only
    lerobot-temporalflow-label ROOT EMB --merge-only                                         # after all shards
    lerobot-temporalflow-label ROOT EMB --tasks 16 --executor slurm --partition cpu    # datatrove: shards + merge
    lerobot-temporalflow-label ROOT EMB --tasks 16 --executor ray --cpus-per-task 4    # datatrove on a Ray cluster

Errors end the run with one line on stderr and exit status 2; finished episodes are kept, so rerunning the same
command resumes (a lost worker, a full disk, another labeller holding the dataset's lock).
"""

from __future__ import annotations

import os

# one BLAS/OpenMP thread per process, set before numpy/torch load (workers parallelize across episodes instead)
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lerobot-temporalflow-label", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", help="LeRobotDataset root (folder with meta/info.json) or a repo id in HF_LEROBOT_HOME")
    p.add_argument("embodiment", help="embodiment YAML (configs/embodiments/*.yaml)")
    p.add_argument("--intervals", type=int, nargs="+", default=None,
                   help="rho values (default: 8 15; --merge-only: those of the parts)")
    p.add_argument("--num-workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--num-shards", type=int, default=1, help="split episodes across this many jobs")
    p.add_argument("--shard-index", type=int, default=0, help="this job's shard, in [0, num-shards)")
    p.add_argument("--merge-only", action="store_true",
                   help="assemble the sidecar from all shards' parts (with the parameters the parts were labelled with)")
    p.add_argument("--overwrite", action="store_true", help="relabel even if a current sidecar exists")
    p.add_argument("--allow-short-episodes", action="store_true",
                   help="label episodes with <= max(rho) frames instead of refusing (a rho shorter than the "
                        "episode labels its frames t >= rho; a rho >= its length is all-masked there)")
    p.add_argument("--max-residual-m", type=float, default=None, help="override the embodiment's 3-D residual (m)")
    p.add_argument("--min-coverage", type=float, default=None, help="override the embodiment's coverage threshold")
    p.add_argument("--wait", action="store_true",
                   help="if another labeller holds this dataset's lock, wait for it instead of exiting")
    p.add_argument("--skip-bad-episodes", action="store_true",
                   help="joints_from_pose: mask (all labels invalid) the episodes with a frame over the IK residual / "
                        "joint-limit thresholds instead of stopping; they are listed in the summary")
    p.add_argument("--no-progress", action="store_true")
    d = p.add_argument_group(
        "datatrove executors", "label in --tasks episode shards on datatrove, then merge as a dependent stage (one "
        "command; the `datatrove` extra). --executor local with --tasks 1 (the default) is the run above, no datatrove")
    d.add_argument("--executor", choices=("local", "slurm", "ray"), default="local")
    d.add_argument("--tasks", type=int, default=1, help="episode shards (datatrove tasks), default 1")
    d.add_argument("--workers", type=int, default=None, help="local / ray: tasks at a time (default: local min(tasks, cores), ray all)")
    d.add_argument("--logging-dir", default=None,
                   help="datatrove logs + completion markers (default: ROOT/temporal_flow/datatrove/<job>-<N>tasks)")
    d.add_argument("--partition", help="slurm: partition (required for --executor slurm)")
    d.add_argument("--time", default="04:00:00", help="slurm: time limit per task (default 04:00:00)")
    d.add_argument("--cpus-per-task", type=int, default=None,
                   help="slurm / ray: CPUs = labelling processes per task (default: 4 on slurm, 1 on ray)")
    d.add_argument("--mem-per-cpu-gb", type=int, default=2, help="slurm / ray: memory per CPU in GB")
    d.add_argument("--ray-address", default=None,
                   help="ray: the cluster to join (default: $RAY_ADDRESS, else a local Ray instance for this run)")
    d.add_argument("--qos", default=None, help="slurm: QOS (default: the partition's)")
    d.add_argument("--job-name", default="temporalflow-label", help="slurm: job name (the merge job adds -merge)")
    d.add_argument("--env-command", default=None, help="slurm: shell line that activates the environment "
                                                      "(default: `source` this venv's bin/activate)")
    d.add_argument("--sbatch-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="slurm: extra #SBATCH directive, e.g. --sbatch-arg account=myproj (repeatable)")
    return p


def _datatrove(args, over) -> str:
    from lerobot_temporalflow.data.datatrove_executor import RayOptions, SlurmOptions, label_with_datatrove

    if args.num_shards != 1 or args.merge_only:
        raise ValueError("--num-shards/--shard-index/--merge-only are the job-array way without datatrove; with "
                         "--tasks/--executor slurm datatrove shards and merges itself: drop them")
    slurm = None
    if args.executor == "slurm":
        if not args.partition:
            raise ValueError("--executor slurm needs --partition")
        bad = [a for a in args.sbatch_arg if "=" not in a]
        if bad:
            raise ValueError(f"--sbatch-arg {bad[0]!r}: expected KEY=VALUE (e.g. account=myproj)")
        slurm = SlurmOptions(partition=args.partition, time=args.time, cpus_per_task=args.cpus_per_task or 4,
                             mem_per_cpu_gb=args.mem_per_cpu_gb, qos=args.qos, job_name=args.job_name,
                             env_command=args.env_command, sbatch_args=dict(a.split("=", 1) for a in args.sbatch_arg))
    return str(label_with_datatrove(
        args.dataset, args.embodiment, executor=args.executor, tasks=args.tasks, workers=args.workers,
        num_workers=args.num_workers, intervals=args.intervals, params_overrides=over, overwrite=args.overwrite,
        allow_short_episodes=args.allow_short_episodes, logging_dir=args.logging_dir, slurm=slurm, wait=args.wait,
        skip_bad_episodes=args.skip_bad_episodes,
        ray=RayOptions(args.ray_address, args.cpus_per_task or 1, args.mem_per_cpu_gb) if args.executor == "ray" else None))


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from dataclasses import replace

    from lerobot_temporalflow.data.labelling import (
        LabellerBusyError,
        LabelWriteError,
        WorkerLostError,
        label_dataset,
        merge_parts,
        resolve_root,
    )
    from lerobot_temporalflow.data.scenes import load_embodiment

    over = {k: v for k, v in (("max_residual_m", args.max_residual_m), ("min_coverage", args.min_coverage))
            if v is not None}
    try:
        if args.executor != "local" or args.tasks != 1:
            print(_datatrove(args, over))
            return 0
        if args.merge_only:
            store = merge_parts(resolve_root(args.dataset), embodiment_yaml=args.embodiment, intervals=args.intervals,
                                params_overrides=over, wait=args.wait)
            print(f"merged into {store}")
            return 0
        params = load_embodiment(args.embodiment).params
        summary = label_dataset(
            args.dataset, args.embodiment, intervals=args.intervals, params=replace(params, **over),
            num_workers=args.num_workers, num_shards=args.num_shards, shard_index=args.shard_index,
            overwrite=args.overwrite, allow_short_episodes=args.allow_short_episodes, progress=not args.no_progress,
            wait=args.wait, skip_bad_episodes=args.skip_bad_episodes,
        )
    except (ValueError, FileNotFoundError, FileExistsError, KeyError, LabellerBusyError, LabelWriteError,
            WorkerLostError, ImportError) as e:
        print(f"lerobot-temporalflow-label: error: {e}", file=sys.stderr)
        return 2
    print(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
