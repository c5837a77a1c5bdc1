"""Labelling frames/s through datatrove's LocalPipelineExecutor (1 and 2 tasks) against today's process pool
(label_dataset), same dataset, same machine, same run; every run on a fresh copy, end to end (read, label, merge),
so per-task start-up is counted. Also checks the three sidecars are bit-identical.

    python benchmarks/labels_executors.py [--episodes 8] [--length 60] [--workers 2] [--repeats 2]
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lerobot_temporalflow.data.datatrove_executor import label_with_datatrove  # noqa: E402
from lerobot_temporalflow.data.label_store import LabelStore  # noqa: E402
from lerobot_temporalflow.data.labelling import label_dataset  # noqa: E402
from lerobot_temporalflow.data.synthetic import LIBERO_YAML, make_libero_like_dataset  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--length", type=int, default=60)
    p.add_argument("--workers", type=int, default=2, help="processes in total, for every variant")
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    w = args.workers
    variants = {
        f"pool ({w} processes, today's)": lambda r: label_dataset(r, LIBERO_YAML, num_workers=w, progress=False),
        f"datatrove local, 1 task x {w} processes": lambda r: label_with_datatrove(r, LIBERO_YAML, tasks=1,
                                                                                 num_workers=w),
        f"datatrove local, 2 tasks x {max(1, w // 2)} processes": lambda r: label_with_datatrove(
            r, LIBERO_YAML, tasks=2, workers=2, num_workers=max(1, w // 2)),
    }
    with tempfile.TemporaryDirectory() as tmp:
        pristine = make_libero_like_dataset(Path(tmp) / "pristine", lengths=(args.length,) * args.episodes)
        frames = args.length * args.episodes
        times = {k: [] for k in variants}
        stores = {}
        for i in range(args.repeats):  # interleaved, so machine noise hits every variant alike
            for name, fn in variants.items():
                root = Path(tmp) / f"run_{i}_{list(variants).index(name)}"
                shutil.copytree(pristine, root)
                t0 = time.perf_counter()
                fn(root)
                times[name].append(time.perf_counter() - t0)
                stores[name] = LabelStore.open(root).arrays()
        ref = next(iter(stores.values()))
        same = all(all(np.array_equal(ref[k], s[k]) for k in ref) for s in stores.values())
        base = statistics.median(next(iter(times.values())))
        print(f"{frames} frames ({args.episodes} episodes x {args.length}), {os.cpu_count()} cores, "
              f"median of {args.repeats}; sidecars bit-identical: {same}")
        for name, ts in times.items():
            t = statistics.median(ts)
            print(f"  {name:40s} {frames / t:7.1f} frames/s  ({t:.1f} s)  ratio to the pool {base / t:.2f}")


if __name__ == "__main__":
    main()
