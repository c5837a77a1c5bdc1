"""The label sidecar: `<dataset root>/temporal_flow/`, travelling with the dataset (push_to_hub uploads the root).

    manifest.json          written last, atomically; its presence means the store is complete
    flow_{rho}.npy         (N, 16, 16, 2) float32, row = global frame `index`
    mask_{rho}.npy         (N, 16, 16) bool
    count_{rho}.npy        (N, 16, 16) uint8, |V_k| (coverage = count / 196)
    parts/                 per-episode shards while labelling (resume, job arrays); removed after the merge

    .lock, .lock-shard-I-of-K   advisory locks (fcntl.flock) of the running labeller(s); the holder's pid/host inside

Everything is written to a temporary name and renamed, so a killed run never leaves a half-written file under a
final name. Writes use ordinary file writes (never a writable memory map: on a full disk that is SIGBUS); a failed
write removes its temp file and raises LabelWriteError with the path and the free space.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_temporalflow.constants import FLOW_GRID

STORE_DIR = "temporal_flow"
MANIFEST = "manifest.json"
FORMAT_VERSION = 1


class StaleLabelsError(RuntimeError):
    pass


class LabelWriteError(RuntimeError):
    """A sidecar write failed (disk full, quota, read-only file system): the path, the reason and the free space."""


class LabellerBusyError(RuntimeError):
    """Another labeller holds the sidecar's lock."""


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024


def free_space(path: Path) -> str:
    try:
        return f"{_human_bytes(shutil.disk_usage(path).free)} free there"
    except OSError:
        return "free space unknown"


def _write_failed(path: Path, tmp: Path | None, e: OSError) -> LabelWriteError:
    if tmp is not None:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    hint = ("free some space (or label onto a bigger disk) and rerun the same command: finished episodes are kept"
            if e.errno in (errno.ENOSPC, errno.EDQUOT) else "finished episodes are kept; fix it and rerun")
    return LabelWriteError(f"cannot write {path}: {e.strerror or e} ({free_space(path.parent)}); {hint}")


def _write(f, data) -> None:
    """Every byte the atomic writers write goes through here (one place for the disk-full tests to fail)."""
    f.write(data)


@contextlib.contextmanager
def _replacing(path: Path, tmp: Path):
    """Write ``tmp`` inside the block, then rename it over ``path``: a write error becomes one LabelWriteError (temp
    removed), any other exception removes the temp file and propagates; nothing is ever written half."""
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        raise _write_failed(path, tmp, e) from e
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: Path, data: bytes):
    path = Path(path)
    with _replacing(path, path.with_name(f".{path.name}.tmp{os.getpid()}")) as tmp, open(tmp, "wb") as f:
        _write(f, data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_json(path: Path, obj: dict):
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def atomic_save_npz(path: Path, **arrays):
    path = Path(path)
    with _replacing(path, path.with_name(f".{path.name}.tmp{os.getpid()}.npz")) as tmp:
        np.savez(tmp, **arrays)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())


class NpyAppender:
    """Writes one .npy file of a known shape by appending rows in order, to a temp name renamed on commit(): plain
    writes, so a full disk is an ENOSPC error (LabelWriteError), never SIGBUS as with a writable memory map."""

    def __init__(self, path: Path, dtype, shape: tuple[int, ...]):
        self.path, self.dtype, self.shape = Path(path), np.dtype(dtype), tuple(shape)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}")
        self.rows = 0
        self.f = None
        try:
            self.f = open(self.tmp, "wb")
            np.lib.format.write_array_header_1_0(
                self.f, {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False, "shape": self.shape})
        except OSError as e:
            self.abort()
            raise _write_failed(self.path, None, e) from e

    def append(self, a: np.ndarray):
        a = np.ascontiguousarray(a, dtype=self.dtype)
        if a.shape[1:] != self.shape[1:] or self.rows + len(a) > self.shape[0]:
            self.abort()
            raise ValueError(f"{self.path}: rows of shape {a.shape} do not fit {self.shape} after {self.rows} rows")
        try:
            _write(self.f, a.tobytes())
        except OSError as e:
            self.abort()
            raise _write_failed(self.path, None, e) from e
        self.rows += len(a)

    def commit(self):
        if self.rows != self.shape[0]:
            self.abort()
            raise ValueError(f"{self.path}: {self.rows} rows written, {self.shape[0]} expected")
        try:
            self.f.flush()
            os.fsync(self.f.fileno())
            self.f.close()
            os.replace(self.tmp, self.path)
        except OSError as e:
            self.abort()
            raise _write_failed(self.path, None, e) from e

    def abort(self):
        if self.f is not None:
            with contextlib.suppress(OSError):
                self.f.close()
        with contextlib.suppress(OSError):
            os.unlink(self.tmp)


def remove_temp_files(directory: Path, pids=None) -> int:
    """Remove the atomic writers' leftovers (`.NAME.tmpPID…`) in `directory` (only those of `pids` when given)."""
    n = 0
    if not Path(directory).is_dir():
        return 0
    for p in Path(directory).glob(".*.tmp*"):
        if pids is not None and not any(f".tmp{pid}" in p.name for pid in pids):
            continue
        with contextlib.suppress(OSError):
            p.unlink()
            n += 1
    return n


# ------------------------------------------------------------------------------------------------- labeller lock
LOCK = ".lock"


def _lock_holders(store_dir: Path) -> list[str]:
    out = []
    for p in sorted(Path(store_dir).glob(".lock*")):
        try:
            h = json.loads(p.read_text() or "null")
        except (OSError, ValueError):
            continue
        if not h:
            continue
        shard = f", shard {h['shard'][0]} of {h['shard'][1]}" if h.get("shard") else ""
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(h.get("since", 0)))
        out.append(f"pid {h.get('pid')} on host {h.get('host')}{shard}, since {since}")
    return out


@contextlib.contextmanager
def labeller_lock(store_dir: Path, *, shard: tuple[int, int] | None = None, wait: bool = False, on_wait=None):
    """Advisory lock (fcntl.flock) on the sidecar for the duration of a labelling or merge run.

    Unsharded runs and merges lock `.lock` exclusively; a shard of a job array locks `.lock` shared (shards of one
    job run side by side on a shared file system) plus `.lock-shard-I-of-K` exclusively. A run that cannot get its
    lock raises LabellerBusyError naming the holder (pid, host), or with wait=True blocks until it is free. The
    lock dies with its holder (kill -9 included), so a stale lock never blocks a rerun."""
    store_dir = Path(store_dir)
    store_dir.mkdir(parents=True, exist_ok=True)
    if shard is None:
        specs = [(store_dir / LOCK, fcntl.LOCK_EX, True)]
    else:
        specs = [(store_dir / LOCK, fcntl.LOCK_SH, False),
                 (store_dir / f"{LOCK}-shard-{shard[1]}-of-{shard[0]}", fcntl.LOCK_EX, True)]
    held = []
    try:
        for path, mode, record in specs:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                try:
                    fcntl.flock(fd, mode | fcntl.LOCK_NB)
                except BlockingIOError:
                    who = "; ".join(_lock_holders(store_dir)) or "pid and host unknown"
                    if not wait:
                        raise LabellerBusyError(
                            f"another labeller holds the lock on {store_dir} ({who}); wait for it to finish, or pass "
                            f"--wait to start when it does"
                        ) from None
                    if on_wait is not None:
                        on_wait(f"waiting for the labeller holding {store_dir} ({who})")
                    fcntl.flock(fd, mode)
            except BaseException:
                os.close(fd)  # not ours: leave the holder's pid/host in the file
                raise
            held.append((fd, record))
            if record:
                info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(),
                        "argv": sys.argv, "shard": list(shard[::-1]) if shard else None}
                os.ftruncate(fd, 0)
                os.pwrite(fd, json.dumps(info).encode(), 0)
        yield
    finally:
        for fd, record in reversed(held):
            if record:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, 0)
            os.close(fd)


@contextlib.contextmanager
def atomic_directory(root: Path, overwrite: bool = False):
    """Yields a sibling temp dir to build a whole directory in; on success it replaces `root`, on any error it is
    removed, so `root` is either absent, the old one, or complete. An existing `root` needs overwrite=True."""
    root = Path(root)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} exists; pass overwrite=True (--overwrite) to replace it")
    tmp = root.parent / f".{root.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    root.parent.mkdir(parents=True, exist_ok=True)
    try:
        yield tmp
        if root.exists():
            shutil.rmtree(root)
        os.replace(tmp, root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ------------------------------------------------------------------------------------------------- dataset reading
def read_info(root: Path) -> dict:
    p = root / "meta" / "info.json"
    if not p.is_file():
        raise FileNotFoundError(f"{root} is not a LeRobotDataset root: {p} is missing")
    return json.loads(p.read_text())


def read_tasks(root: Path) -> dict[int, str]:
    """task_index -> task text (LeRobot v3 meta/tasks.parquet: the text is the index, `task_index` a column)."""
    import pyarrow.parquet as pq

    f = Path(root) / "meta" / "tasks.parquet"
    if not f.is_file():
        raise FileNotFoundError(f"{root}: no meta/tasks.parquet (a LeRobot v3 dataset lists its tasks there)")
    t = pq.read_table(f).to_pandas()
    if "task_index" not in t.columns:
        raise KeyError(f"{f}: no `task_index` column; columns: {list(t.columns)}")
    texts = t["task"] if "task" in t.columns else t.index
    return {int(i): str(x) for x, i in zip(texts, t["task_index"])}


def read_columns(root: Path, keys: list[str]) -> dict[str, np.ndarray]:
    """index / episode_index / frame_index + the given columns from the data parquet files (no video decode), sorted
    by global index."""
    import pyarrow.parquet as pq

    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no data/chunk-*/file-*.parquet files")
    cols = ["index", "episode_index", "frame_index", *keys]
    parts: dict[str, list] = {c: [] for c in cols}
    for f in files:
        schema = pq.read_schema(f)
        missing = [c for c in cols if c not in schema.names]
        if missing:
            raise KeyError(f"{f}: columns {missing} are missing")
        t = pq.read_table(f, columns=cols)
        for c in cols:
            a = t.column(c).to_numpy(zero_copy_only=False)
            if a.dtype == object:  # list<float> columns (vectors) come back as arrays of arrays
                a = np.stack(a) if len(a) else np.zeros((0, 1))
            parts[c].append(a)
    out = {c: np.concatenate(v) for c, v in parts.items()}
    order = np.argsort(out["index"], kind="stable")
    return {c: v[order] for c, v in out.items()}


def dataset_fingerprint(root: Path, keys: list[str], columns: dict[str, np.ndarray] | None = None) -> str:
    """What the labels depend on: frame layout (index/episode/frame) and the source columns' values, plus fps."""
    info = read_info(root)
    columns = columns if columns is not None else read_columns(root, keys)
    h = hashlib.sha256(json.dumps({"fps": info.get("fps"), "keys": sorted(keys)}, sort_keys=True).encode())
    for c in ["index", "episode_index", "frame_index", *sorted(keys)]:
        h.update(c.encode())
        h.update(np.ascontiguousarray(columns[c], dtype=np.float64 if c in keys else np.int64).tobytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------- store
@dataclass
class LabelStore:
    dir: Path
    manifest: dict

    @property
    def intervals(self) -> tuple[int, ...]:
        return tuple(self.manifest["intervals"])

    @property
    def num_frames(self) -> int:
        return int(self.manifest["total_frames"])

    @property
    def camera_key(self) -> str | None:
        """The dataset camera the labels were computed for (the embodiment's camera.key), or None if unrecorded."""
        emb = self.manifest.get("embodiment") or {}
        return emb.get("camera_key") or (emb.get("config") or {}).get("camera_key")

    @property
    def embodiment_name(self) -> str | None:
        return (self.manifest.get("embodiment") or {}).get("name")

    @classmethod
    def open(cls, dataset_root) -> "LabelStore":
        d = Path(dataset_root) / STORE_DIR
        p = d / MANIFEST
        if not p.is_file():
            raise FileNotFoundError(f"no flow-label sidecar at {d} (expected {p}); run lerobot-temporalflow-label")
        m = json.loads(p.read_text())
        if m.get("format_version") != FORMAT_VERSION:
            raise StaleLabelsError(f"{p}: format_version {m.get('format_version')} != {FORMAT_VERSION}; relabel")
        return cls(d, m)

    def arrays(self, mmap: bool = True) -> dict[str, np.ndarray]:
        """{"flow_8": (N,16,16,2) float32, "mask_8": (N,16,16) bool, "count_8": ...} memory-mapped read-only."""
        out = {}
        for name, fn in self.manifest["files"].items():
            a = np.load(self.dir / fn, mmap_mode="r" if mmap else None)
            exp = (self.num_frames, FLOW_GRID, FLOW_GRID) + ((2,) if name.startswith("flow") else ())
            if a.shape != exp:
                raise StaleLabelsError(f"{self.dir / fn}: shape {a.shape}, manifest promises {exp}")
            out[name] = a
        return out

    def check_fresh(self, dataset_root, embodiment_hash: str | None = None):
        """Refuse labels computed for another dataset state or another embodiment."""
        keys = self.manifest["source_keys"]
        try:
            fp = dataset_fingerprint(Path(dataset_root), keys)
        except KeyError as e:  # the labelled columns are not even there: labels of another dataset
            fp = f"none: {e.args[0]}"
        if fp != self.manifest["dataset_fingerprint"]:
            # The fingerprint cannot tell a copied sidecar from an edited dataset; either way the labels describe
            # frames this dataset does not have, which is what the user must hear (not a camera hint)
            raise StaleLabelsError(
                f"{self.dir}: stale flow labels: they belong to another dataset, or to the dataset at {dataset_root} "
                f"before it changed (the manifest's dataset_fingerprint {self.manifest['dataset_fingerprint'][:12]} "
                f"is not this dataset's {fp[:12]}: frame layout, fps and columns {keys}); label this dataset with "
                f"`lerobot-temporalflow-label {dataset_root} <embodiment.yaml> --overwrite`"
            )
        if embodiment_hash is not None and embodiment_hash != self.manifest["embodiment"]["hash"]:
            raise StaleLabelsError(
                f"{self.dir}: stale flow labels: labelled with embodiment {self.manifest['embodiment']['name']!r} "
                f"hash {self.manifest['embodiment']['hash'][:12]}, the given embodiment hashes to {embodiment_hash[:12]};"
                f" relabel with --overwrite"
            )


def find_label_store(dataset_root) -> LabelStore | None:
    """The sidecar inside a dataset root, or None when it has none (or only an unfinished run's parts)."""
    try:
        return LabelStore.open(dataset_root)
    except FileNotFoundError:
        return None
