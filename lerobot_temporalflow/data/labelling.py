"""Label every frame of a LeRobotDataset for rho in {8, 15}: episodes in parallel processes, resumable per episode,
shardable across machines, merged into the sidecar (label_store.py)."""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_temporalflow.constants import FLOW_GRID, FLOW_INTERVALS, POLICY_IMAGE_SIZE
from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError
from lerobot_temporalflow.data.label_store import (
    FORMAT_VERSION,
    MANIFEST,
    STORE_DIR,
    atomic_save_npz,
    atomic_write_json,
    dataset_fingerprint,
    read_columns,
    read_info,
)
from lerobot_temporalflow.flow.labels import LabelParams, label_sequence
from lerobot_temporalflow.flow.render import Renderer

log = logging.getLogger(__name__)
CODE_VERSION = "temporalflow-labels/1"  # bump when label maths changes: parts and stores of another version are stale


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

    def __str__(self):
        cov = ", ".join(f"rho={r}: {v:.4f}" for r, v in sorted(self.mean_coverage.items(), key=lambda kv: int(kv[0])))
        val = ", ".join(
            f"rho={r}: {v:.2%}" for r, v in sorted(self.valid_patch_fraction.items(), key=lambda kv: int(kv[0]))
        )
        return (
            f"{self.frames} frames in {self.episodes} episodes ({self.labelled_episodes} labelled now) | "
            f"mean coverage {cov} | valid patches {val} (masked: the rest) | non-finite joint frames "
            f"{self.nonfinite_frames} | {self.frames_per_s:.1f} frames/s | sidecar {self.store or 'not merged yet'}"
        )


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

        torch.set_num_threads(1)  # batched FK is ~10x slower with 2 threads under contention (notes §6)
    except ImportError:
        pass


def _label_episode(task):
    ep, lo, hi, q, ext = task
    emb: Embodiment = _W["emb"]
    t0 = time.perf_counter()
    cam = emb.camera(ext, first_index=lo)
    out = label_sequence(emb.robot, cam, q, _W["intervals"], _W["params"], renderer=_W["renderer"])
    arrays = {"episode_index": np.int64(ep), "from_index": np.int64(lo), "to_index": np.int64(hi), "job": _W["job"]}
    for r, lab in out.items():
        arrays[f"flow_{r}"] = lab.flow
        arrays[f"mask_{r}"] = lab.mask
        arrays[f"count_{r}"] = lab.count
    arrays["nonfinite"] = np.int64((~np.isfinite(q).all(1)).sum())
    atomic_save_npz(_W["parts"] / f"episode_{ep:06d}.npz", **arrays)
    return ep, hi - lo, time.perf_counter() - t0


def _init_worker():
    _set_single_thread()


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
) -> LabelSummary:
    """Label a dataset in place (sidecar under its root). Returns the summary (also logged).

    A rerun skips episodes whose part is already there for the same job (resume after a kill: the result is
    bit-identical to an uninterrupted run); a complete store for the same job makes the call a no-op unless
    overwrite. With num_shards > 1 each machine labels episodes e with e % num_shards == shard_index and only writes
    parts; `merge_parts` (CLI `--merge-only`) assembles the store once every part is there.
    """
    from tqdm.auto import tqdm

    root = resolve_root(dataset_root_or_repo)
    emb = Embodiment.load(embodiment_yaml)
    params = params or emb.params
    intervals = tuple(sorted(int(r) for r in intervals))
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
        raise ValueError(
            f"{root}: episode {e} has {length} frames, not more than rho={max(intervals)}: none of its frames "
            f"could get a {max(intervals)}-step label ({len(short)} such episodes). Pass --allow-short-episodes to "
            f"label them all-masked"
        )

    fingerprint = dataset_fingerprint(root, keys, cols)
    ehash = emb.hash()
    job_desc = {
        "format_version": FORMAT_VERSION,
        "code_version": CODE_VERSION,
        "embodiment_hash": ehash,
        "dataset_fingerprint": fingerprint,
        "intervals": list(intervals),
        "params": vars(params),
    }
    job = hashlib.sha256(json.dumps(job_desc, sort_keys=True).encode()).hexdigest()
    store_dir = root / STORE_DIR
    parts = store_dir / "parts"
    manifest_path = store_dir / MANIFEST
    if manifest_path.is_file() and not overwrite:
        m = json.loads(manifest_path.read_text())
        if m.get("job") == job:
            log.info("%s is already labelled for this embodiment and dataset state: nothing to do", store_dir)
            s = m["summary"]
            return LabelSummary(n, len(episodes), 0, s["mean_coverage"], s["valid_patch_fraction"],
                                s["nonfinite_frames"], 0.0, store_dir)
        raise FileExistsError(
            f"{store_dir} holds labels of another job (embodiment/dataset/params changed); pass --overwrite to relabel"
        )
    if overwrite and store_dir.exists():
        if num_shards == 1:
            shutil.rmtree(store_dir)
        else:  # other shards of this run may already have written parts: drop only the stale ones below
            manifest_path.unlink(missing_ok=True)
    parts.mkdir(parents=True, exist_ok=True)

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

    ext_all = cols[emb.extrinsics_key] if emb.extrinsics_key else None
    tasks = (
        (e, a, b, emb.joint_positions({k: cols[k][a:b] for k in keys}, info["features"]),
         None if ext_all is None else ext_all[a:b])
        for e, a, b in todo
    )
    renderer = Renderer(robot, POLICY_IMAGE_SIZE, cull=params.cull)
    _W.update(emb=emb, intervals=intervals, params=params, renderer=renderer, job=np.array(job), parts=parts)
    if todo:  # compile/load the numba kernels once in the parent, before forking
        label_sequence(robot, emb.camera(ext_all[:2] if ext_all is not None else None),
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
        ctx = mp.get_context("fork")  # children inherit meshes + compiled kernels
        with ctx.Pool(workers, initializer=_init_worker) as pool:
            for _, k, _ in pool.imap_unordered(_label_episode, tasks, chunksize=1):
                bar.update(k)
    bar.close()
    dt = time.perf_counter() - t0
    fps = frames_todo / dt if dt > 0 else 0.0

    if merge is None:
        merge = num_shards == 1
    store = None
    if merge:
        store = merge_parts(root, job=job, job_desc=job_desc, emb=emb, episodes=episodes, n=n, intervals=intervals,
                            keys=keys, fps=fps)
        s = json.loads((store / MANIFEST).read_text())["summary"]
    else:
        s = _summarize(parts, [e for e, _, _ in episodes if e % num_shards == shard_index], intervals, job)
    summary = LabelSummary(n, len(episodes), len(todo), s["mean_coverage"], s["valid_patch_fraction"],
                           s["nonfinite_frames"], fps, store)
    log.info("%s", summary)
    return summary


def _summarize(parts: Path, eps, intervals, job):
    cov = {r: [0.0, 0] for r in intervals}
    val = {r: [0, 0] for r in intervals}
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
    return {
        "mean_coverage": {str(r): cov[r][0] / max(cov[r][1], 1) for r in intervals},
        "valid_patch_fraction": {str(r): val[r][0] / max(val[r][1], 1) for r in intervals},
        "nonfinite_frames": nonfinite,
    }


def merge_parts(root, *, job=None, job_desc=None, emb=None, episodes=None, n=None, intervals=None, keys=None,
                fps=0.0, embodiment_yaml=None) -> Path:
    """Assemble the per-episode parts into the memory-mappable store + manifest (written last)."""
    root = Path(root)
    if job is None:  # CLI --merge-only: recompute the job from the embodiment and the dataset
        if embodiment_yaml is None:
            raise ValueError("merge_parts needs the embodiment yaml to know which parts are current")
        emb = Embodiment.load(embodiment_yaml)
        intervals = tuple(sorted(intervals or FLOW_INTERVALS))
        keys = emb.source_keys()
        cols = read_columns(root, keys)
        n = len(cols["index"])
        ep = cols["episode_index"]
        b = np.flatnonzero(np.diff(ep)) + 1
        episodes = [(int(ep[a]), int(a), int(c)) for a, c in zip(np.r_[0, b], np.r_[b, n])]
        job_desc = {
            "format_version": FORMAT_VERSION, "code_version": CODE_VERSION, "embodiment_hash": emb.hash(),
            "dataset_fingerprint": dataset_fingerprint(root, keys, cols), "intervals": list(intervals),
            "params": vars(emb.params),
        }
        job = hashlib.sha256(json.dumps(job_desc, sort_keys=True).encode()).hexdigest()
    store = root / STORE_DIR
    parts = store / "parts"
    missing = []
    for e, _, _ in episodes:
        p = parts / f"episode_{e:06d}.npz"
        ok = p.is_file()
        if ok:
            with np.load(p) as z:
                ok = str(z["job"]) == job
        if not ok:
            missing.append(e)
    if missing:
        raise FileNotFoundError(
            f"{parts}: {len(missing)} episode parts missing or from another job (first: episode {missing[0]}); "
            f"run the remaining shards, or copy their parts/ here, then merge again"
        )
    files = {}
    outs = {}
    for r in intervals:
        for name, shape, dtype in (
            (f"flow_{r}", (n, FLOW_GRID, FLOW_GRID, 2), np.float32),
            (f"mask_{r}", (n, FLOW_GRID, FLOW_GRID), np.bool_),
            (f"count_{r}", (n, FLOW_GRID, FLOW_GRID), np.uint8),
        ):
            tmp = store / f".{name}.npy.tmp"
            outs[name] = (np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=shape), tmp)
            files[name] = f"{name}.npy"
    for e, a, b in episodes:
        with np.load(parts / f"episode_{e:06d}.npz") as z:
            for name, (mm, _) in outs.items():
                mm[a:b] = z[name]
    for name, (mm, tmp) in outs.items():
        mm.flush()
        del mm
        os.replace(tmp, store / files[name])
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


__all__ = ["EmbodimentError", "LabelSummary", "label_dataset", "merge_parts", "resolve_root"]
