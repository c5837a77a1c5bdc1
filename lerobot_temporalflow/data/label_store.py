"""The label sidecar: `<dataset root>/temporal_flow/`, travelling with the dataset (push_to_hub uploads the root).

    manifest.json          written last, atomically; its presence means the store is complete
    flow_{rho}.npy         (N, 16, 16, 2) float32, row = global frame `index`
    mask_{rho}.npy         (N, 16, 16) bool
    count_{rho}.npy        (N, 16, 16) uint8, |V_k| (coverage = count / 196)
    parts/                 per-episode shards while labelling (resume, job arrays); removed after the merge

Everything is written to a temporary name and renamed, so a killed run never leaves a half-written file under a
final name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_temporalflow.constants import FLOW_GRID

STORE_DIR = "temporal_flow"
MANIFEST = "manifest.json"
FORMAT_VERSION = 1


class StaleLabelsError(RuntimeError):
    pass


def atomic_write_bytes(path: Path, data: bytes):
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj: dict):
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def atomic_save_npz(path: Path, **arrays):
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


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
        fp = dataset_fingerprint(Path(dataset_root), keys)
        if fp != self.manifest["dataset_fingerprint"]:
            raise StaleLabelsError(
                f"{self.dir}: stale flow labels: the dataset at {dataset_root} changed since labelling (fingerprint of "
                f"frame layout + columns {keys} differs); relabel with --overwrite"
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
