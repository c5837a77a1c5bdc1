"""Labelling on datatrove, the engine LeRobot's own large-dataset jobs run on (examples/dataset/
slurm_compute_rabc.py, dataset porting): a pipeline step labels one episode shard (episodes e with
e % tasks == rank, the split of --num-shards/--shard-index), and a dependent one-task stage merges the parts into the
sidecar. Every task calls labelling.label_dataset (parts, atomic writes, locks, stale refusal unchanged) and the
merge is labelling.merge_parts, so the sidecar is bit-identical to a single run whatever the executor and tasks.

datatrove's completion markers live under a directory named after the labelling job (labelling.describe_job):
markers of another embodiment / dataset state / parameters are never read, and a marker whose task's parts are gone
(and no sidecar of the job exists) is dropped before launch, so the markers and our parts always agree.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lerobot_temporalflow.constants import FLOW_INTERVALS
from lerobot_temporalflow.data.label_store import MANIFEST, STORE_DIR, labeller_lock, read_columns
from lerobot_temporalflow.data.labelling import (
    LabelSummary,
    WorkerLostError,
    _how_it_died,
    describe_job,
    label_dataset,
    merge_parts,
    resolve_root,
)
from lerobot_temporalflow.data.scenes import load_embodiment

try:
    from datatrove.pipeline.base import PipelineStep
except ImportError:  # the `datatrove` extra is not installed: label_with_datatrove says so
    PipelineStep = object

EXTRA_HINT = "pip install 'lerobot_policy_temporalflow[datatrove]'"
EXECUTORS = ("local", "slurm", "ray")


@dataclass
class RayOptions:
    """What the Ray executor runs with (datatrove RayPipelineExecutor's arguments of the same names)."""

    address: str | None = None  # ray.init(address=...): None = $RAY_ADDRESS, else a local instance
    cpus_per_task: int = 1  # also the labelling processes per task
    mem_per_cpu_gb: float = 2


@dataclass
class SlurmOptions:
    """What the Slurm executor submits with (datatrove SlurmPipelineExecutor's arguments of the same names)."""

    partition: str
    time: str = "04:00:00"
    cpus_per_task: int = 4  # also the labelling processes per task
    mem_per_cpu_gb: int = 2
    qos: str | None = None
    job_name: str = "temporalflow-label"
    env_command: str | None = None  # default: `source <this venv>/bin/activate`
    sbatch_args: dict = field(default_factory=dict)


class LabelEpisodeShard(PipelineStep):
    """Datatrove step: label the episodes of shard `rank` of `world_size` (parts only, no merge)."""

    name = "temporal-flow labels"
    type = "LABEL"

    def __init__(self, root, embodiment_yaml, intervals, params_overrides, num_workers, allow_short_episodes, wait,
                 skip_bad_episodes: bool = False, report_dir=None):
        super().__init__()
        self.root, self.embodiment_yaml = str(root), str(embodiment_yaml)
        self.intervals, self.params_overrides = list(intervals), dict(params_overrides)
        self.num_workers, self.allow_short_episodes, self.wait = num_workers, allow_short_episodes, wait
        self.skip_bad_episodes = skip_bad_episodes
        self.report_dir = None if report_dir is None else str(report_dir)  # skipped episodes, one JSON per task

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        params = replace(load_embodiment(self.embodiment_yaml).params, **self.params_overrides)
        with self.track_time():
            s = label_dataset(self.root, self.embodiment_yaml, intervals=self.intervals, params=params,
                              num_workers=self.num_workers, num_shards=world_size, shard_index=rank, merge=False,
                              allow_short_episodes=self.allow_short_episodes, progress=False, wait=self.wait,
                              skip_bad_episodes=self.skip_bad_episodes)
        self.stat_update("episodes_labelled", value=s.labelled_episodes)
        self.stat_update("episodes_skipped", value=len(s.skipped_episodes or ()))
        if self.report_dir is not None:  # read back by the local executor's summary (a resumed task adds its own)
            out = Path(self.report_dir) / f"skipped_{rank:05d}.json"
            out.parent.mkdir(parents=True, exist_ok=True)
            old = json.loads(out.read_text()) if out.is_file() else []
            tmp = out.with_suffix(".tmp")
            tmp.write_text(json.dumps(sorted({tuple(x) for x in old} | set(s.skipped_episodes or ()))))
            os.replace(tmp, out)
        return data


class MergeLabelParts(PipelineStep):
    """Datatrove step (one task, after every LabelEpisodeShard task): labelling.merge_parts."""

    name = "temporal-flow merge"
    type = "MERGE"

    def __init__(self, root, embodiment_yaml, intervals, params_overrides, wait):
        super().__init__()
        self.root, self.embodiment_yaml = str(root), str(embodiment_yaml)
        self.intervals, self.params_overrides, self.wait = list(intervals), dict(params_overrides), wait
        self.fps = 0.0  # set by the local executor once the label stage is done (unknown on Slurm)

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        merge_parts(self.root, embodiment_yaml=self.embodiment_yaml, intervals=self.intervals,
                    params_overrides=self.params_overrides, wait=self.wait, fps=self.fps)
        return data


TASK_COMM = "label-task-"  # a task process's command name, then its rank
POLL_S = 0.5  # _run_local_tasks: how often each running task's process is checked for having died


class TaskLostError(WorkerLostError):
    """A datatrove task's process died (kill -9, the OOM killer) before finishing its shard."""


def _run_one_rank(pipeline, tasks: int, rank: int, logging_dir: str, conn):
    """Child process: datatrove task `rank` alone (LocalPipelineExecutor with workers=1 runs it in this process: its
    logs, stats and completion marker as usual); an exception goes back to the parent through `conn`."""
    from datatrove.executor import LocalPipelineExecutor

    os.setpgid(0, 0)  # its own process group: the parent can take down the task with its labelling workers
    try:  # `ps`/`top` show which task a process is (15 characters at most: Linux's comm)
        Path("/proc/self/comm").write_text(f"{TASK_COMM}{rank}"[:15])
    except OSError:
        pass
    try:
        LocalPipelineExecutor(pipeline, tasks=tasks, workers=1, local_tasks=1, local_rank_offset=rank,
                              logging_dir=logging_dir).run()
        conn.send(None)
    except BaseException as e:  # noqa: BLE001 - everything goes to the parent, which re-raises it
        try:
            conn.send(e)
        except Exception:  # noqa: BLE001 - an exception that does not pickle: its text
            conn.send(RuntimeError(f"{type(e).__name__}: {e}"))
        conn.close()
        os._exit(1)
    conn.close()


def _run_local_tasks(pipeline, tasks: int, ranks, workers: int, logging_dir: Path):
    """Run datatrove tasks `ranks` of `tasks`, `workers` at a time, each in its own process.

    Not LocalPipelineExecutor(workers > 1): it runs tasks in a multiprocess.Pool, which waits forever for a task
    whose process was killed (the pool replaces the worker, the task's result never comes). Here every task's
    process sentinel is watched, as labelling._run_workers does for episodes: a task that dies stops the hand-out,
    the tasks in flight finish (their parts and markers are kept for the resume), then TaskLostError names it. A task
    that raises re-raises here, after the same wait. Each task is also polled (is_alive), since its own children can
    keep its sentinel from ever signalling."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("fork")  # the steps are already built: no re-import, no pickling of the pipeline
    pending, running, lost, errors = list(ranks), {}, [], []
    try:
        while pending or running:
            while pending and len(running) < workers and not (lost or errors):
                rank = pending.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_run_one_rank, args=(pipeline, tasks, rank, str(logging_dir), send),
                                   name=f"datatrove-task-{rank}")
                proc.start()
                send.close()
                running[proc.sentinel] = (rank, proc, recv)
            if not running:
                break
            ready = set(wait(list(running), timeout=POLL_S))
            # A task's sentinel alone is not enough: the processes it forked (datatrove's Manager) inherit the write
            # end of its sentinel pipe and outlive a kill -9, so the pipe never closes; is_alive() reaps it instead.
            for sentinel in [s for s, (_, proc, _) in running.items() if s in ready or not proc.is_alive()]:
                rank, proc, recv = running.pop(sentinel)
                try:  # a killed task's pipe is closed with nothing in it: poll() says readable, recv() EOFError
                    result = recv.recv() if recv.poll() else None
                except EOFError:
                    result = None
                proc.join()
                recv.close()
                _kill_group(proc.pid)  # whatever the task left behind (datatrove's manager, labelling workers)
                if isinstance(result, BaseException):
                    errors.append(result)
                elif proc.exitcode != 0:
                    lost.append((rank, proc.pid, _how_it_died(proc.exitcode)))
    finally:
        for rank, proc, _ in running.values():  # an interrupt (Ctrl-C) or an error here: no task outlives the run
            _kill_group(proc.pid)
            proc.join()
    if errors:
        raise errors[0]
    if lost:
        (rank, pid, how), more = lost[0], lost[1:]
        also = "".join(f"; task {r} (pid {p}) {h}" for r, p, h in more)
        raise TaskLostError(
            f"datatrove task {rank} (pid {pid}) {how} before finishing its episode shard{also}. Finished tasks and "
            f"episodes are kept: run the same command again to resume. The task's log: "
            f"{logging_dir / 'logs' / f'task_{rank:05d}.log'}")


def _kill_group(pgid: int):
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _has_part(path: Path, job: str) -> bool:
    try:
        with np.load(path) as z:
            return str(z["job"]) == job
    except Exception:  # noqa: BLE001 - missing or corrupt: not done
        return False


def _episodes(cols) -> list[tuple[int, int, int]]:
    ep, n = cols["episode_index"], len(cols["index"])
    b = np.flatnonzero(np.diff(ep)) + 1
    return [(int(ep[a]), int(a), int(c)) for a, c in zip(np.r_[0, b], np.r_[b, n])]


def _reconcile_markers(stage_dir: Path, parts: Path, episodes, tasks: int, job: str) -> list[int]:
    """Drop the completion marker of every task whose episodes do not all have a part of this job; returns the
    ranks still to run (datatrove skips the others)."""
    todo = []
    for rank in range(tasks):
        marker = stage_dir / "completions" / f"{rank:05d}"
        done = all(_has_part(parts / f"episode_{e:06d}.npz", job) for e, _, _ in episodes if e % tasks == rank)
        if not done:
            marker.unlink(missing_ok=True)
            todo.append(rank)
    return todo


def _label_on_ray(label: dict, opts: RayOptions, tasks, workers, allow_short_episodes, wait, skip_bad_episodes, logs,
                  frames_todo, todo, root, embodiment_yaml, intervals, params) -> LabelSummary:
    """The label stage on datatrove's RayPipelineExecutor (a task that fails is resubmitted by it, three times at
    most), then the merge in this process. Not datatrove's `depends=`: its dependent stage polls forever for a task
    that never completes; here incomplete tasks after the run are one TaskLostError naming them and their logs."""
    try:
        import ray as ray_lib
        from datatrove.executor.ray import RayPipelineExecutor
    except ImportError as e:
        raise ImportError("--executor ray needs ray: pip install 'lerobot_policy_temporalflow[ray]'") from e

    started = not ray_lib.is_initialized()
    if started:  # a cluster at --ray-address / $RAY_ADDRESS, else a local instance for this run
        ray_lib.init(address=opts.address, include_dashboard=False, log_to_driver=False)
    try:
        reports = logs / "label" / "skipped"
        label_exec = RayPipelineExecutor(
            [LabelEpisodeShard(**label, num_workers=opts.cpus_per_task, allow_short_episodes=allow_short_episodes,
                               wait=wait, skip_bad_episodes=skip_bad_episodes, report_dir=reports)],
            tasks=tasks, workers=workers or tasks, cpus_per_task=opts.cpus_per_task,
            mem_per_cpu_gb=opts.mem_per_cpu_gb, logging_dir=str(logs / "label"))
        t0 = time.perf_counter()
        label_exec.run()
        dt = time.perf_counter() - t0
    finally:
        if started:
            ray_lib.shutdown()
    if missing := label_exec.get_incomplete_ranks(range(tasks)):
        raise TaskLostError(
            f"datatrove tasks {missing} did not complete on Ray (each was retried by datatrove); finished tasks "
            f"and episodes are kept: run the same command again to resume. Their logs: "
            + ", ".join(str(logs / "label" / "logs" / f"task_{r:05d}.log") for r in missing))
    return _merge_here(label, wait, logs, frames_todo / dt if frames_todo and dt > 0 else 0.0, len(todo), root,
                       embodiment_yaml, intervals, params)


def _merge_here(label: dict, wait, logs: Path, fps: float, labelled_now: int, root, embodiment_yaml, intervals,
                params) -> LabelSummary:
    """After a local or Ray label stage: the merge as the next stage in this process (a LocalPipelineExecutor, not a
    `depends=` dependent), then this run's summary with every task's skipped episodes."""
    from datatrove.executor import LocalPipelineExecutor

    merge_step = MergeLabelParts(**label, wait=wait)
    merge_step.fps = fps
    (logs / "merge" / "completions" / "00000").unlink(missing_ok=True)  # the sidecar is gone: merge again
    LocalPipelineExecutor([merge_step], tasks=1, workers=1, logging_dir=str(logs / "merge")).run()
    # labelling's own summary of the merged sidecar (its no-op path reads the manifest), for this run
    s = label_dataset(root, embodiment_yaml, intervals=intervals, params=params, num_workers=1, progress=False)
    reports = logs / "label" / "skipped"  # LabelEpisodeShard's report_dir
    skipped = sorted({(int(e), why) for f in (reports.glob("skipped_*.json") if reports.is_dir() else ())
                      for e, why in json.loads(f.read_text())})
    return replace(s, labelled_episodes=labelled_now, frames_per_s=fps, skipped_episodes=skipped or None)


def label_with_datatrove(dataset_root_or_repo, embodiment_yaml, *, executor: str = "local", tasks: int = 1,
                         workers: int | None = None, num_workers: int | None = None, intervals=FLOW_INTERVALS,
                         params_overrides: dict | None = None, overwrite: bool = False,
                         allow_short_episodes: bool = False, logging_dir=None, slurm: SlurmOptions | None = None,
                         wait: bool = False, skip_bad_episodes: bool = False, ray: RayOptions | None = None,
                         ) -> LabelSummary | str:
    """Label a dataset through datatrove: `tasks` episode shards, then the merge as a dependent stage.

    executor="local": datatrove tasks (LocalPipelineExecutor, one rank each) in `workers` watched processes at a
    time (default: min(tasks, cores)), each with `num_workers` labelling processes (default: cores // workers);
    a task killed midway raises TaskLostError instead of hanging (see _run_local_tasks); returns the
    LabelSummary (skip_bad_episodes: the masked episodes of every task). executor="slurm":
    SlurmPipelineExecutor (a job array of `tasks`, the merge job starts afterok); returns what was submitted.
    A rerun resumes: finished tasks are skipped by their completion markers, unfinished ones by their episodes'
    parts. Logs, markers and (Slurm) the launch scripts go under `logging_dir` (default:
    <root>/temporal_flow/datatrove/<job>-<tasks>tasks).
    """
    try:
        from datatrove.executor import LocalPipelineExecutor, SlurmPipelineExecutor
    except ImportError as e:
        raise ImportError(f"--executor {executor} --tasks {tasks} runs on datatrove, which is not installed: "
                          f"{EXTRA_HINT}") from e
    if executor not in EXECUTORS:
        raise ValueError(f"executor={executor!r}: expected one of {', '.join(EXECUTORS)}")
    if tasks < 1:
        raise ValueError(f"--tasks {tasks}: must be >= 1")
    if executor == "slurm" and slurm is None:
        raise ValueError("executor='slurm' needs the Slurm options (--partition at least)")
    root = resolve_root(dataset_root_or_repo)
    emb = load_embodiment(embodiment_yaml)
    over = dict(params_overrides or {})
    params = replace(emb.params, **over)
    intervals = tuple(sorted(int(r) for r in (intervals or FLOW_INTERVALS)))
    store = root / STORE_DIR
    keys = emb.source_keys()
    cols = read_columns(root, keys)
    job, _ = describe_job(root, emb, params, intervals, keys, cols)
    manifest = store / MANIFEST
    if manifest.is_file() and not overwrite:  # today's answer: a no-op for this job, a refusal for another
        return label_dataset(root, embodiment_yaml, intervals=intervals, params=params, num_workers=1,
                             progress=False, wait=wait)
    if overwrite and store.exists():
        with labeller_lock(store, wait=wait):
            for p in store.iterdir():
                if not p.name.startswith(".lock"):
                    shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    logs = Path(logging_dir) if logging_dir else store / "datatrove" / f"{job[:16]}-{tasks}tasks"
    episodes = _episodes(cols)
    ranks = _reconcile_markers(logs / "label", store / "parts", episodes, tasks, job)
    todo = [b - a for e, a, b in episodes if e % tasks in ranks and
            not _has_part(store / "parts" / f"episode_{e:06d}.npz", job)]  # frames of the episodes labelled now
    frames_todo = sum(todo)
    label = dict(root=root, embodiment_yaml=embodiment_yaml, intervals=intervals, params_overrides=over)
    cores = os.cpu_count() or 1

    if executor == "local":
        workers = max(1, min(workers or cores, tasks))
        per_task = num_workers or max(1, cores // workers)
        reports = logs / "label" / "skipped"
        label_step = LabelEpisodeShard(**label, num_workers=per_task, allow_short_episodes=allow_short_episodes,
                                       wait=wait, skip_bad_episodes=skip_bad_episodes, report_dir=reports)
        label_exec = LocalPipelineExecutor([label_step], tasks=tasks, workers=workers,
                                           logging_dir=str(logs / "label"))
        t0 = time.perf_counter()
        _run_local_tasks([label_step], tasks, label_exec.get_incomplete_ranks(range(tasks)), workers, logs / "label")
        dt = time.perf_counter() - t0
        if missing := label_exec.get_incomplete_ranks(range(tasks)):  # should not happen: every task returned 0
            raise RuntimeError(f"datatrove tasks {missing} have no completion marker in {logs / 'label'}")
        # the label stage ran above (label_exec was never .run()): the merge is the next stage, not a dependent
        return _merge_here(label, wait, logs, frames_todo / dt if frames_todo and dt > 0 else 0.0, len(todo), root,
                           embodiment_yaml, intervals, params)

    if executor == "ray":
        return _label_on_ray(label, ray or RayOptions(), tasks, workers, allow_short_episodes, wait, skip_bad_episodes,
                             logs, frames_todo, todo, root, embodiment_yaml, intervals, params)

    env = slurm.env_command or (f"source {Path(sys.prefix) / 'bin' / 'activate'}"
                                if (Path(sys.prefix) / "bin" / "activate").is_file() else None)
    common = dict(time=slurm.time, partition=slurm.partition, qos=slurm.qos, env_command=env,
                  sbatch_args=dict(slurm.sbatch_args), slurm_logs_folder=str(logs / "slurm_logs"))
    label_exec = SlurmPipelineExecutor(
        [LabelEpisodeShard(**label, num_workers=slurm.cpus_per_task, allow_short_episodes=allow_short_episodes,
                           wait=wait, skip_bad_episodes=skip_bad_episodes)],
        tasks=tasks, cpus_per_task=slurm.cpus_per_task, mem_per_cpu_gb=slurm.mem_per_cpu_gb,
        job_name=slurm.job_name, logging_dir=str(logs / "label"), **common)
    (logs / "merge" / "completions" / "00000").unlink(missing_ok=True)
    merge_exec = SlurmPipelineExecutor(
        [MergeLabelParts(**label, wait=wait)], tasks=1, cpus_per_task=1, mem_per_cpu_gb=slurm.mem_per_cpu_gb,
        job_name=f"{slurm.job_name}-merge", logging_dir=str(logs / "merge"), depends=label_exec, **common)
    merge_exec.run()
    return (f"submitted {len(ranks)} of {tasks} labelling tasks (job {label_exec.job_id}) and the merge "
            f"(job {merge_exec.job_id}, after the labelling job succeeds); launch scripts and logs in {logs}")


__all__ = ["LabelEpisodeShard", "MergeLabelParts", "RayOptions", "SlurmOptions", "TaskLostError",
           "label_with_datatrove"]
