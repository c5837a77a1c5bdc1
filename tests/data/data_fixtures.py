"""Shared helpers for the data tests: loading and editing the LIBERO-like dataset (which is built by
lerobot_temporalflow.data.synthetic.make_libero_like_dataset), and watching the labeller's worker processes."""

import os
import signal
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def load_dataset(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/libero_tiny", root=root)


def rewrite_column(root, key, fn):
    """Edit one vector column of the (single) data parquet file in place."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    f = next((root / "data").glob("chunk-*/file-*.parquet"))
    t = pq.read_table(f)
    col = np.stack(t.column(key).to_numpy(zero_copy_only=False)).astype(np.float32)
    col = fn(col)
    arr = pa.array(list(col), type=t.schema.field(key).type)
    pq.write_table(t.set_column(t.schema.get_field_index(key), key, arr), f)


def _comm(pid):
    try:
        return open(f"/proc/{pid}/comm").read().strip()
    except OSError:
        return None


def forked_children(pid, comm_prefix=None) -> list[int]:
    """The live children of `pid` that it forked (they carry its command name: start-up also runs short-lived
    helper programs, e.g. ldconfig through ctypes.util.find_library, which are not workers), or whose command name
    starts with `comm_prefix` (a process that names itself)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            comm = _comm(int(entry))
            if int(fields[1]) == pid and (comm == _comm(pid) if comm_prefix is None else
                                          (comm or "").startswith(comm_prefix)):
                out.append(int(entry))
    return out


def live_processes_named(prefix: str, wait_s: float = 15) -> list[int]:
    """The pids whose command name starts with `prefix` and that are still alive (not zombies: a killed orphan is
    reparented to PID 1, which in a container may never reap it), after waiting up to `wait_s` for them to go
    (SIGKILL lands asynchronously)."""
    deadline = time.time() + wait_s
    while True:
        alive = []
        for entry in os.listdir("/proc"):
            if entry.isdigit() and (_comm(int(entry)) or "").startswith(prefix):
                try:
                    state = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()[0]
                except OSError:
                    continue
                if state not in ("Z", "X"):
                    alive.append(int(entry))
        if not alive or time.time() > deadline:
            return alive
        time.sleep(0.1)


def kill_first_child(proc, comm_prefix=None, deadline_s: float = 300, mid_run: bool = False) -> int | None:
    """SIGKILL the first of forked_children(proc.pid, comm_prefix) to appear while `proc` runs; its pid, or None
    after `deadline_s` (start-up alone takes minutes on a loaded 2-core machine). mid_run: only a child that has
    forked children of its own (a datatrove task once its Manager runs), so the kill lands mid-work and those
    grandchildren outlive it, holding its inherited pipes open."""
    deadline = time.time() + deadline_s
    while time.time() < deadline and proc.poll() is None:
        for kid in forked_children(proc.pid, comm_prefix=comm_prefix):
            if mid_run and not forked_children(kid):
                continue
            try:
                os.kill(kid, signal.SIGKILL)
            except ProcessLookupError:
                continue
            return kid
        time.sleep(0.005)
    return None
