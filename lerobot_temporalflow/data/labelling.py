"""Label every frame of a LeRobotDataset for each rho of ``intervals`` (default {8, 15}; a policy's query offsets
``history_offsets``, e.g. --intervals 12 6 3): episodes in parallel processes, resumable per episode,
shardable across machines, merged into the sidecar (label_store.py)."""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import shutil
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_temporalflow.constants import FLOW_GRID, FLOW_INTERVALS, POLICY_IMAGE_SIZE
from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError
from lerobot_temporalflow.data.label_store import (
    FORMAT_VERSION,
    MANIFEST,
    STORE_DIR,
    LabellerBusyError,
    LabelWriteError,
    NpyAppender,
    atomic_save_npz,
    atomic_write_json,
    dataset_fingerprint,
    labeller_lock,
    read_columns,
    read_info,
    read_tasks,
    remove_temp_files,
)
from lerobot_temporalflow.data.pose_joints import PoseSolveError, residual_percentiles
from lerobot_temporalflow.data.scenes import SceneSet, load_embodiment
from lerobot_temporalflow.flow.labels import LabelParams, label_sequence
from lerobot_temporalflow.flow.render import Renderer

log = logging.getLogger(__name__)
CODE_VERSION = "temporalflow-labels/1"  # bump when label maths changes: parts and stores of another version are stale
# Below this fraction of labellable frames (t >= rho) with any valid patch, the robot mostly renders off the image or
# nowhere near it: a wrong calibration (K, T_cam_from_base, image_ops) or joint mapping, not a property of the data.
LOW_COVERAGE_WARNING = 0.2


class WorkerLostError(RuntimeError):
    """A labelling worker process died (OOM killer, kill -9, a crash in native code) with an episode in hand."""


class MergeParamsError(ValueError):
    """--merge-only flags that contradict the parameters the parts were labelled with."""


def _say_waiting(msg: str):
    print(f"lerobot-temporalflow-label: {msg} (--wait)", file=sys.stderr, flush=True)


def _job_hash(job_desc: dict) -> str:
    return hashlib.sha256(json.dumps(job_desc, sort_keys=True).encode()).hexdigest()


@dataclass
class LabelSummary:
    frames: int
    episodes: int
    labelled_episodes: int  # computed in this run (the rest were resumed or belong to other shards)
    mean_coverage: dict  # rho -> mean c(k) over frames with t >= rho
    valid_patch_fraction: dict  # rho -> fraction of patches with M(k) = 1 over all frames
    nonfinite_frames: int
    frames_per_s: float
    store: Path | None
    frames_with_valid_patch: dict | None = None  # rho -> fraction of frames t >= rho with any M(k) = 1
    skipped_episodes: list | None = None  # [(episode, reason)] masked by --skip-bad-episodes in this run
    pose_residuals: dict | None = None  # joints_from_pose: residual percentiles of the frames solved in this run

    @property
    def low_coverage(self) -> bool:
        return bool(self.frames_with_valid_patch) and min(self.frames_with_valid_patch.values()) < LOW_COVERAGE_WARNING

    def warnings(self) -> list[str]:
        out = []
        if self.low_coverage:
            fr = ", ".join(f"rho={r}: {v:.1%}" for r, v in sorted(self.frames_with_valid_patch.items(),
                                                                  key=lambda kv: int(kv[0])))
            out.append(f"WARNING: only {fr} of the frames have any valid patch (< {LOW_COVERAGE_WARNING:.0%}): the "
                       f"robot hardly lands on the image, a sign of a wrong calibration (camera K and size, "
                       f"T_cam_from_base in OpenCV axes, image_ops) or joint mapping; look at it with "
                       f"`lerobot-temporalflow-check DATASET EMBODIMENT`")
        if self.skipped_episodes:
            out.append(f"skipped {len(self.skipped_episodes)} episodes (labels all masked): " + "; ".join(
                f"episode {e}: {why}" for e, why in self.skipped_episodes))
        return out

    def __str__(self):
        cov = ", ".join(f"rho={r}: {v:.4f}" for r, v in sorted(self.mean_coverage.items(), key=lambda kv: int(kv[0])))
        val = ", ".join(
            f"rho={r}: {v:.2%}" for r, v in sorted(self.valid_patch_fraction.items(), key=lambda kv: int(kv[0]))
        )
        anyv = "" if not self.frames_with_valid_patch else " | frames with a valid patch " + ", ".join(
            f"rho={r}: {v:.1%}" for r, v in sorted(self.frames_with_valid_patch.items(), key=lambda kv: int(kv[0])))
        pose = "" if not self.pose_residuals else " | joints from pose: residual " + ", ".join(
            f"{k} {v:.3g}" for k, v in self.pose_residuals.items())
        text = (
            f"{self.frames} frames in {self.episodes} episodes ({self.labelled_episodes} labelled now) | "
            f"mean coverage {cov} | valid patches {val} (masked: the rest){anyv} | non-finite joint frames "
            f"{self.nonfinite_frames}{pose} | {self.frames_per_s:.1f} frames/s | sidecar {self.store or 'not merged yet'}"
        )
        return "\n".join([text, *self.warnings()])


def resolve_root(dataset_root_or_repo) -> Path:
    p = Path(dataset_root_or_repo).expanduser()
    if (p / "meta" / "info.json").is_file():
        return p
    from lerobot.utils.constants import HF_LEROBOT_HOME

    q = HF_LEROBOT_HOME / str(dataset_root_or_repo)
    if (q / "meta" / "info.json").is_file():
        return q
    raise FileNotFoundError(
        f"{dataset_root_or_repo!r} is neither a LeRobotDataset root nor a repo id under {HF_LEROBOT_HOME} "
        f"(no meta/info.json); download it first (e.g. LeRobotDataset(repo_id)), labels need the local root"
    )


# ------------------------------------------------------------------------------------------------- workers
_W: dict = {}  # per-process state: set in the parent before fork, so children share the loaded meshes


def _set_single_thread():
    try:
        import torch

        torch.set_num_threads(1)  # one process per core: a second torch thread per worker only contends for the cores
    except ImportError:
        pass


def _label_episode(task):
    ep, lo, hi, q, ext, scene = task
    emb: Embodiment = _W["emb"] if scene is None else _W["emb"].member(scene)
    t0 = time.perf_counter()
    cam = emb.camera(ext, first_index=lo)
    out = label_sequence(emb.robot, cam, q, _W["intervals"], _W["params"], renderer=_W["renderer"])
    arrays = {"episode_index": np.int64(ep), "from_index": np.int64(lo), "to_index": np.int64(hi), "job": _W["job"],
              "job_desc": _W["job_desc"]}  # the job's parameters travel with the part: --merge-only reads them
    for r, lab in out.items():
        arrays[f"flow_{r}"] = lab.flow
        arrays[f"mask_{r}"] = lab.mask
        arrays[f"count_{r}"] = lab.count
    arrays["nonfinite"] = np.int64((~np.isfinite(q).all(1)).sum())
    atomic_save_npz(_W["parts"] / f"episode_{ep:06d}.npz", **arrays)
    return ep, hi - lo, time.perf_counter() - t0


WORKER_COMM = "label-worker"  # a labelling worker's command name (`ps`, `top`; Linux's comm, 15 characters at most)


def _worker_main(conn, inherited):
    """A labelling process: episodes in over its pipe, (episode, frames, seconds) or the exception back."""
    try:  # a forked worker would otherwise carry the CLI's name, like the short-lived helpers start-up forks
        Path("/proc/self/comm").write_text(WORKER_COMM)
    except OSError:
        pass
    for c in inherited:  # the parent's ends of the pipes forked into this child: closed, so EOF means "parent gone"
        c.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops the workers itself
    _set_single_thread()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        try:
            msg = ("ok", _label_episode(task))
        except BaseException as e:  # noqa: BLE001 - handed to the parent, which re-raises it
            msg = ("err", task[0], e, traceback.format_exc())
        try:
            try:
                conn.send(msg)  # a local pipe to our own parent (multiprocessing's serialization), never a socket
            except (OSError, EOFError):
                raise
            except Exception:  # noqa: BLE001 - the exception itself cannot be serialized: send its text
                conn.send(("err", msg[1], RuntimeError(f"{type(msg[2]).__name__}: {msg[2]}"), msg[3]))
        except (OSError, EOFError):
            return


POLL_S = 0.5  # _run_workers: how often each busy worker's process is checked for having died


def _how_it_died(code) -> str:
    if code is None:
        return "stopped answering"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        extra = " (what the OOM killer sends: the machine ran out of memory? fewer --num-workers use less)" \
            if -code == signal.SIGKILL else ""
        return f"was killed by {name}{extra}"
    return f"exited with status {code}"


class _Slot:
    def __init__(self, proc, conn):
        self.proc, self.conn, self.ep, self.open = proc, conn, None, True


def _run_workers(tasks, workers: int, on_done, parts: Path):
    """Run the episode tasks on `workers` forked processes, calling on_done(result) as each finishes.

    Unlike multiprocessing.Pool, a worker that dies (kill -9, the OOM killer, os._exit) is noticed at once through
    its process sentinel: no new episodes are handed out, the ones in flight elsewhere finish (their parts are kept
    for the resume), then WorkerLostError names the lost episode(s). An exception in a worker is re-raised here the
    same way (after the in-flight episodes finish)."""
    from multiprocessing.connection import wait

    ctx = mp.get_context("fork")  # children inherit meshes + compiled kernels
    it = iter(tasks)
    slots: list[_Slot] = []
    lost, errors = [], []
    stopping = False

    def hand_out(s: _Slot):
        task = None if stopping else next(it, None)
        try:
            s.conn.send(task)
        except OSError:  # already dead: its sentinel says so below
            pass
        s.ep = None if task is None else task[0]
        if task is None:
            s.open = False

    try:
        for _ in range(workers):
            parent_end, child_end = ctx.Pipe()
            p = ctx.Process(target=_worker_main, args=(child_end, [s.conn for s in slots] + [parent_end]),
                            daemon=True, name="temporalflow-label")
            p.start()
            child_end.close()
            slots.append(_Slot(p, parent_end))
        for s in slots:
            hand_out(s)
        while True:
            busy = [s for s in slots if s.ep is not None]
            if not busy:
                break
            ready = set(wait([s.conn for s in busy] + [s.proc.sentinel for s in busy], timeout=POLL_S))
            for s in busy:
                # is_alive() too: a process the worker forked would hold its pipe and sentinel open past its death
                if s.conn not in ready and s.proc.sentinel not in ready and s.proc.is_alive():
                    continue
                msg = None
                try:
                    if s.conn.poll():
                        msg = s.conn.recv()
                except (EOFError, OSError):
                    msg = None
                if msg is None:
                    # The pipe (or the sentinel) can signal before the kernel has the exit status: reap it first,
                    # so the message says how the worker died.
                    s.proc.join(5)
                    lost.append((s.ep, s.proc.pid, _how_it_died(s.proc.exitcode)))
                    s.ep, s.open, stopping = None, False, True
                elif msg[0] == "ok":
                    on_done(msg[1])
                    hand_out(s)
                else:
                    errors.append(msg)
                    stopping = True
                    hand_out(s)
        for s in slots:
            s.proc.join(10)
    finally:
        for s in slots:
            if s.proc.is_alive():
                s.proc.terminate()
                s.proc.join(10)
            s.conn.close()
        remove_temp_files(parts, [s.proc.pid for s in slots])  # a dead worker's half-written part
    if lost:
        (ep, pid, how), more = lost[0], lost[1:]
        also = f" (and episodes {[e for e, _, _ in more]} with other workers)" if more else ""
        raise WorkerLostError(
            f"labelling worker pid {pid} {how} while labelling episode {ep}{also}; the episodes finished so far are "
            f"kept in {parts}: rerun the same command to resume"
        )
    if errors:
        _, ep, e, tb = errors[0]
        if hasattr(e, "add_note") and not isinstance(e, LabelWriteError):
            e.add_note(f"in the labelling worker, episode {ep}:\n{tb}")
        raise e


# ------------------------------------------------------------------------------------------------- main entry
def label_dataset(
    dataset_root_or_repo,
    embodiment_yaml,
    *,
    intervals=FLOW_INTERVALS,
    params: LabelParams | None = None,
    num_workers: int | None = None,
    num_shards: int = 1,
    shard_index: int = 0,
    overwrite: bool = False,
    allow_short_episodes: bool = False,
    merge: bool | None = None,
    progress: bool = True,
    wait: bool = False,
    skip_bad_episodes: bool = False,
) -> LabelSummary:
    """Label a dataset in place (sidecar under its root). Returns the summary (also logged).

    A rerun skips episodes whose part is already there for the same job (resume after a kill: the result is
    bit-identical to an uninterrupted run); a complete store for the same job makes the call a no-op unless
    overwrite. With num_shards > 1 each machine labels episodes e with e % num_shards == shard_index and only writes
    parts; `merge_parts` (CLI `--merge-only`) assembles the store once every part is there.

    The run holds an advisory lock on the sidecar (label_store.labeller_lock): a second labeller on the same dataset
    raises LabellerBusyError naming the holder, or waits with wait=True. A worker that dies raises WorkerLostError,
    a failed write (disk full) LabelWriteError; finished episodes are kept for the resume in both cases.

    With an embodiment whose joints come from the end-effector pose (`joints_from_pose`), an episode with a frame
    over the IK thresholds raises PoseSolveError naming it, or with skip_bad_episodes gets all-masked labels and
    is listed in the summary.
    """
    root = resolve_root(dataset_root_or_repo)
    emb = load_embodiment(embodiment_yaml)
    params = params or emb.params
    intervals = tuple(sorted(int(r) for r in (intervals or FLOW_INTERVALS)))
    if not 0 <= shard_index < num_shards:
        raise ValueError(f"--shard-index {shard_index} must be in [0, {num_shards})")
    info = read_info(root)
    emb.check_dataset_features(info["features"], str(root))
    robot = emb.robot  # loads meshes; validates the joint mapping against the robot
    keys = emb.source_keys()
    cols = read_columns(root, keys)
    index, episode = cols["index"], cols["episode_index"]
    n = len(index)
    if not np.array_equal(index, np.arange(n)):
        raise ValueError(f"{root}: the `index` column is not 0..{n - 1} (labels are stored by global index)")
    bounds = np.flatnonzero(np.diff(episode)) + 1
    starts, ends = np.r_[0, bounds], np.r_[bounds, n]
    episodes = [(int(episode[a]), int(a), int(b)) for a, b in zip(starts, ends)]
    if len({e for e, _, _ in episodes}) != len(episodes):
        raise ValueError(f"{root}: episode frames are not contiguous in global index order")
    short = [(e, b - a) for e, a, b in episodes if b - a <= max(intervals)]
    if short and not allow_short_episodes:
        e, length = short[0]
        shorter = [r for r in intervals if r < length]
        rest = (f"; rho={shorter} still label its frames t >= rho" if shorter else "")
        raise ValueError(
            f"{root}: episode {e} has {length} frames, not more than rho={max(intervals)}: none of its frames "
            f"could get a {max(intervals)}-step label ({len(short)} such episodes). Pass --allow-short-episodes to "
            f"label them anyway: each rho < the episode's length labels its frames t >= rho, a rho >= the length "
            f"is all-masked there{rest}"
        )

    scenes = episode_scenes(root, emb, cols, episodes)

    store_dir = root / STORE_DIR
    with labeller_lock(store_dir, shard=(num_shards, shard_index) if num_shards > 1 else None, wait=wait,
                       on_wait=_say_waiting):
        return _label_locked(root, emb, params, intervals, info, robot, keys, cols, n, episodes, num_workers,
                             num_shards, shard_index, overwrite, merge, progress, skip_bad_episodes, scenes)


def episode_scenes(root, emb: Embodiment, cols, episodes) -> dict[int, str] | None:
    """A scene set (data/scenes.py): episode -> scene, from each episode's task; every task is placed before any
    labelling starts (one error lists those that are not). None for a plain embodiment."""
    if not isinstance(emb, SceneSet):
        return None
    per_episode = {e: sorted(set(cols["task_index"][a:b].tolist())) for e, a, b in episodes}
    tasks = read_tasks(root)
    scenes = emb.scenes_of_episodes(tasks, {e: t[0] for e, t in per_episode.items()}, str(root))
    for e, ts in per_episode.items():
        other = {emb.scene_of(tasks[t]) for t in ts}
        if len(other) > 1:
            raise EmbodimentError(f"{root}: episode {e} has tasks of scenes {sorted(other)} "
                                  f"({[tasks[t] for t in ts]}); an episode is recorded in one scene")
    return scenes


def _placed(emb: Embodiment, scenes: dict | None, e: int) -> Embodiment:
    """The embodiment episode e is labelled with: its scene's member of a scene set, else emb itself."""
    return emb if scenes is None else emb.member(scenes[e])


def _episode_joints(emb: Embodiment, cols, keys, features, e, a, b, skip_bad: bool, skipped: list) -> np.ndarray:
    """(b - a, dof) joints of episode e; a joints_from_pose episode that fails its checks is all-NaN (so every
    label of it is masked) when skip_bad, else its PoseSolveError stops the run."""
    try:
        return emb.joint_positions({k: cols[k][a:b] for k in keys}, features, episode=e, first_index=a)
    except PoseSolveError as err:
        if not skip_bad:
            raise
        skipped.append((e, str(err).split("joints_from_pose: ", 1)[-1].split(". Check")[0]))
        return np.full((b - a, emb.robot.dof), np.nan)


def describe_job(root, emb: Embodiment, params: LabelParams, intervals, keys, cols) -> tuple[str, dict]:
    """The labelling job's identity: (hash, parameters). Parts, the manifest and the datatrove executors' completion
    markers (datatrove_executor.py) all belong to one job; anything of another job is stale."""
    job_desc = {
        "format_version": FORMAT_VERSION,
        "code_version": CODE_VERSION,
        "embodiment_hash": emb.hash(),
        "dataset_fingerprint": dataset_fingerprint(root, keys, cols),
        "intervals": list(intervals),
        "params": vars(params),
    }
    return _job_hash(job_desc), job_desc


def _label_locked(root, emb, params, intervals, info, robot, keys, cols, n, episodes, num_workers, num_shards,
                  shard_index, overwrite, merge, progress, skip_bad_episodes=False, scenes=None) -> LabelSummary:
    from tqdm.auto import tqdm

    job, job_desc = describe_job(root, emb, params, intervals, keys, cols)
    store_dir = root / STORE_DIR
    parts = store_dir / "parts"
    manifest_path = store_dir / MANIFEST
    if manifest_path.is_file() and not overwrite:
        m = json.loads(manifest_path.read_text())
        if m.get("job") == job:
            log.info("%s is already labelled for this embodiment and dataset state: nothing to do", store_dir)
            s = m["summary"]
            return LabelSummary(n, len(episodes), 0, s["mean_coverage"], s["valid_patch_fraction"],
                                s["nonfinite_frames"], 0.0, store_dir, s.get("frames_with_valid_patch"))
        raise FileExistsError(
            f"{store_dir} holds labels of another job (embodiment/dataset/params changed); pass --overwrite to relabel"
        )
    if overwrite and store_dir.exists():
        if num_shards == 1:  # everything but the lock files (we hold one)
            for p in store_dir.iterdir():
                if not p.name.startswith(".lock"):
                    shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        else:  # other shards of this run may already have written parts: drop only the stale ones below
            manifest_path.unlink(missing_ok=True)
    parts.mkdir(parents=True, exist_ok=True)
    if num_shards == 1:  # we hold the exclusive lock: any temp file is a killed run's leftover
        remove_temp_files(store_dir)
        remove_temp_files(parts)

    todo = []
    for e, a, b in episodes:
        if e % num_shards != shard_index:
            continue
        p = parts / f"episode_{e:06d}.npz"
        if p.is_file():
            try:
                with np.load(p) as z:
                    if str(z["job"]) == job:
                        continue  # resumed
            except Exception:  # a corrupt part (should not happen with atomic renames): recompute it
                pass
        todo.append((e, a, b))

    def extrinsics(e, a, b):
        key = _placed(emb, scenes, e).extrinsics_key
        return None if not key else cols[key][a:b]

    skipped: list = []
    tasks = (
        (e, a, b, _episode_joints(_placed(emb, scenes, e), cols, keys, info["features"], e, a, b, skip_bad_episodes,
                                  skipped), extrinsics(e, a, b), None if scenes is None else scenes[e])
        for e, a, b in todo
    )
    renderer = Renderer(robot, POLICY_IMAGE_SIZE, cull=params.cull)
    _W.update(emb=emb, intervals=intervals, params=params, renderer=renderer, job=np.array(job), parts=parts,
              job_desc=np.array(json.dumps(job_desc, sort_keys=True)))
    if todo:  # compile/load the numba kernels once in the parent, before forking
        e, a, _ = todo[0]
        label_sequence(robot, _placed(emb, scenes, e).camera(extrinsics(e, a, a + 2)),
                       np.zeros((2, robot.dof)), (1,), params, renderer=renderer)
    workers = num_workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(todo)))
    frames_todo = sum(b - a for _, a, b in todo)
    t0 = time.perf_counter()
    bar = tqdm(total=frames_todo, unit="frame", desc=f"flow labels {root.name}", disable=not progress)
    if workers == 1:
        _set_single_thread()
        for task in tasks:
            _, k, _ = _label_episode(task)
            bar.update(k)
    else:
        try:
            _run_workers(tasks, workers, lambda res: bar.update(res[1]), parts)
        finally:
            bar.close()
    bar.close()
    dt = time.perf_counter() - t0
    fps = frames_todo / dt if dt > 0 else 0.0

    if merge is None:
        merge = num_shards == 1
    store = None
    if merge:
        store = _merge_locked(root, job=job, job_desc=job_desc, emb=emb, episodes=episodes, n=n, keys=keys, fps=fps)
        s = json.loads((store / MANIFEST).read_text())["summary"]
    else:
        s = _summarize(parts, [e for e, _, _ in episodes if e % num_shards == shard_index], intervals, job)
    pose = None
    if emb.pose_residuals:
        pose = residual_percentiles(np.concatenate([p for p, _ in emb.pose_residuals]),
                                    np.concatenate([r for _, r in emb.pose_residuals]))
    summary = LabelSummary(n, len(episodes), len(todo), s["mean_coverage"], s["valid_patch_fraction"],
                           s["nonfinite_frames"], fps, store, s.get("frames_with_valid_patch"), sorted(skipped), pose)
    log.info("%s", summary)
    return summary


def _summarize(parts: Path, eps, intervals, job):
    cov = {r: [0.0, 0] for r in intervals}
    val = {r: [0, 0] for r in intervals}
    anyv = {r: [0, 0] for r in intervals}  # frames t >= rho with any valid patch / such frames
    nonfinite = 0
    for e in eps:
        with np.load(parts / f"episode_{e:06d}.npz") as z:
            nonfinite += int(z["nonfinite"])
            for r in intervals:
                c = z[f"count_{r}"]
                cov[r][0] += float(c[r:].sum()) / (POLICY_IMAGE_SIZE // FLOW_GRID) ** 2  # c(k) = |V_k| / |S_k|
                cov[r][1] += c[r:].size
                val[r][0] += int(z[f"mask_{r}"].sum())
                val[r][1] += z[f"mask_{r}"].size
                anyv[r][0] += int(z[f"mask_{r}"][r:].any(axis=(1, 2)).sum())
                anyv[r][1] += len(z[f"mask_{r}"][r:])
    return {
        "mean_coverage": {str(r): cov[r][0] / max(cov[r][1], 1) for r in intervals},
        "valid_patch_fraction": {str(r): val[r][0] / max(val[r][1], 1) for r in intervals},
        "nonfinite_frames": nonfinite,
        "frames_with_valid_patch": {str(r): anyv[r][0] / max(anyv[r][1], 1) for r in intervals},
    }


def merge_parts(root, *, embodiment_yaml, intervals=None, params_overrides: dict | None = None, wait: bool = False,
                fps: float = 0.0) -> Path:
    """CLI `--merge-only`: assemble the per-episode parts of all shards into the store + manifest (written last).

    The job's parameters (thresholds, intervals) come from the parts themselves: shards labelled with
    --max-residual-m / --min-coverage / --intervals merge without repeating them. Flags given here must agree with
    the parts (MergeParamsError otherwise); the embodiment and the dataset must be the ones the parts were made for.
    """
    root = Path(root)
    emb = load_embodiment(embodiment_yaml)
    keys = emb.source_keys()
    cols = read_columns(root, keys)
    n = len(cols["index"])
    ep = cols["episode_index"]
    b = np.flatnonzero(np.diff(ep)) + 1
    episodes = [(int(ep[a]), int(a), int(c)) for a, c in zip(np.r_[0, b], np.r_[b, n])]
    same = {"format_version": FORMAT_VERSION, "code_version": CODE_VERSION, "embodiment_hash": emb.hash(),
            "dataset_fingerprint": dataset_fingerprint(root, keys, cols)}
    over = dict(params_overrides or {})
    flags = {**{k: v for k, v in over.items()}, **({"intervals": sorted(int(r) for r in intervals)} if intervals else {})}
    with labeller_lock(root / STORE_DIR, wait=wait, on_wait=_say_waiting):
        jobs = _part_jobs(root / STORE_DIR / "parts", episodes)  # job -> [desc or None, episodes]
        fallback = {**same, "intervals": sorted(int(r) for r in (intervals or FLOW_INTERVALS)),
                    "params": {**vars(emb.params), **over}}  # parts written before they carried their job
        current = [(j, d) for j, (d, _) in jobs.items() if d is not None and all(d.get(k) == v for k, v in same.items())]
        chosen = [(j, d) for j, d in current
                  if all((d["intervals"] if k == "intervals" else d["params"].get(k)) == v for k, v in flags.items())]
        if len(chosen) > 1:
            desc = "; ".join(f"{_describe(d)}: {len(jobs[j][1])} episodes" for j, d in chosen)
            raise MergeParamsError(
                f"{root / STORE_DIR / 'parts'} holds parts of {len(chosen)} labelling jobs ({desc}); pass the "
                f"--max-residual-m / --min-coverage / --intervals of the one to merge"
            )
        if not chosen and current and _job_hash(fallback) not in jobs:
            d = current[0][1]
            given = ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in flags.items())
            raise MergeParamsError(
                f"the parts in {root / STORE_DIR / 'parts'} were labelled with {_describe(d)}, but {given} was given; "
                f"drop the flag (the merge takes the parts' parameters) or pass the values the shards used"
            )
        job, job_desc = chosen[0] if chosen else (_job_hash(fallback), fallback)
        return _merge_locked(root, job=job, job_desc=job_desc, emb=emb, episodes=episodes, n=n, keys=keys, fps=fps)


def _describe(d: dict) -> str:
    p = d["params"]
    return f"max_residual_m={p.get('max_residual_m')}, min_coverage={p.get('min_coverage')}, intervals={d['intervals']}"


def _part_jobs(parts: Path, episodes) -> dict:
    jobs: dict = {}
    for e, _, _ in episodes:
        p = parts / f"episode_{e:06d}.npz"
        if not p.is_file():
            continue
        try:
            with np.load(p) as z:
                job = str(z["job"])
                desc = json.loads(str(z["job_desc"])) if "job_desc" in z.files else None
        except Exception:  # noqa: BLE001 - a corrupt part counts as missing
            continue
        jobs.setdefault(job, [desc, []])[1].append(e)
    return jobs


def _merge_locked(root, *, job, job_desc, emb, episodes, n, keys, fps=0.0) -> Path:
    """Assemble the parts of `job` (caller holds the sidecar lock). Each array is streamed into its .npy with plain
    writes (a full disk raises LabelWriteError, never SIGBUS), renamed into place, the manifest last."""
    intervals = tuple(job_desc["intervals"])
    store = root / STORE_DIR
    parts = store / "parts"
    missing = []
    for e, _, _ in episodes:
        p = parts / f"episode_{e:06d}.npz"
        ok = p.is_file()
        if ok:
            try:
                with np.load(p) as z:
                    ok = str(z["job"]) == job
            except Exception:  # noqa: BLE001
                ok = False
        if not ok:
            missing.append(e)
    if missing:
        raise FileNotFoundError(
            f"{parts}: {len(missing)} episode parts missing or from another job (first: episode {missing[0]}); "
            f"run the remaining shards, or copy their parts/ here, then merge again"
        )
    remove_temp_files(store)
    files = {}
    outs: dict[str, NpyAppender] = {}
    try:
        for r in intervals:
            for name, shape, dtype in (
                (f"flow_{r}", (n, FLOW_GRID, FLOW_GRID, 2), np.float32),
                (f"mask_{r}", (n, FLOW_GRID, FLOW_GRID), np.bool_),
                (f"count_{r}", (n, FLOW_GRID, FLOW_GRID), np.uint8),
            ):
                outs[name] = NpyAppender(store / f"{name}.npy", dtype, shape)
                files[name] = f"{name}.npy"
        for e, a, b in sorted(episodes, key=lambda x: x[1]):  # index order: rows are appended
            with np.load(parts / f"episode_{e:06d}.npz") as z:
                for name, w in outs.items():
                    w.append(z[name])
        for w in outs.values():
            w.commit()
    except BaseException:
        for w in outs.values():
            w.abort()
        raise
    summary = _summarize(parts, [e for e, _, _ in episodes], intervals, job)
    manifest = {
        **job_desc,
        "job": job,
        "intervals": list(intervals),
        "total_frames": int(n),
        "total_episodes": len(episodes),
        "grid": FLOW_GRID,
        "plane": POLICY_IMAGE_SIZE,
        "patch": POLICY_IMAGE_SIZE // FLOW_GRID,
        "source_keys": keys,
        "embodiment": {"name": emb.name, "hash": job_desc["embodiment_hash"], "file": str(emb.path),
                       "camera_key": emb.camera_key, "config": emb.config_dict()},
        "files": files,
        "summary": {**summary, "frames_per_s_last_run": fps},
        "created_unix": time.time(),
    }
    atomic_write_json(store / MANIFEST, manifest)
    shutil.rmtree(parts)  # the store now holds everything; parts only served resume/merge
    return store


__all__ = ["EmbodimentError", "LabelSummary", "LabelWriteError", "LabellerBusyError", "MergeParamsError",
           "PoseSolveError", "WorkerLostError", "label_dataset", "merge_parts", "resolve_root"]
