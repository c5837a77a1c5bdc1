"""Throughput of the flow-label pipeline (FK + one render per frame + labels for rho = 8 and 15; no video decode)
for the LIBERO Panda on the agentview camera at 224², against the MuJoCo-renderer reference pipeline timed in the
same run (segmentation + depth render per frame, same ring-buffer reuse, numpy labels).

    OPENBLAS_NUM_THREADS=1 MUJOCO_GL=egl python benchmarks/labels.py [--frames 1200] [--workers 2]
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import argparse  # noqa: E402
import multiprocessing as mp  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from lerobot_temporalflow.data.embodiment import Embodiment  # noqa: E402
from lerobot_temporalflow.flow import label_sequence  # noqa: E402
from lerobot_temporalflow.flow.render import Renderer  # noqa: E402
from lerobot_temporalflow.flow.robot import make_T  # noqa: E402

YAML = Path(__file__).resolve().parents[1] / "configs" / "embodiments" / "libero_panda_agentview.yaml"
HOME = np.array([0, -0.161, 0.0, -2.445, 0.0, 2.227, np.pi / 4, 0.02, -0.02])
INTERVALS = (8, 15)
_G: dict = {}


def episodes(n_frames: int, length: int, seed: int = 0) -> list[np.ndarray]:
    """Random-walk joint trajectories near LIBERO's init pose (per-step sigma 0.03 rad, fingers in [0, 0.04])."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(max(1, n_frames // length)):
        q = HOME + np.cumsum(rng.normal(0, 0.03, (length, 9)), 0)
        g = np.clip(0.02 + np.cumsum(rng.normal(0, 0.002, length)), 0, 0.04)
        q[:, 7], q[:, 8] = g, -g
        out.append(q)
    return out


def _ours(q):
    import torch

    torch.set_num_threads(1)
    label_sequence(_G["robot"], _G["cam"], q, INTERVALS, renderer=_G["renderer"])
    return len(q)


def run_ours(emb, eps, workers):
    _G.update(robot=emb.robot, cam=emb.camera(), renderer=Renderer(emb.robot, 224))
    _ours(eps[0][:20])  # numba kernels compiled/loaded before timing (and before fork)
    t, c = time.perf_counter(), time.process_time()
    if workers == 1:
        n = sum(_ours(q) for q in eps)
    else:
        with mp.get_context("fork").Pool(workers) as pool:
            n = sum(pool.imap_unordered(_ours, eps))
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    return n / wall, (n / cpu if workers == 1 else None)


def reference(emb, eps):
    """MuJoCo pipeline: per frame one segmentation + one depth render; both intervals from the ring of renders."""
    from lerobot_temporalflow.flow.mujoco_reference import MujocoOracle, compile_with_camera
    from lerobot_temporalflow.flow.robot import robosuite_robot_xml

    import mujoco

    robot = emb.robot
    m = compile_with_camera(robosuite_robot_xml())
    orc = MujocoOracle(m, robot.link_names, robot.joint_names, "robot0_base")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    b = m.body("robot0_base").id
    Twb = make_T(d.xmat[b].reshape(3, 3), d.xpos[b])
    Twc = Twb @ np.linalg.inv(emb.T_cam_from_base)  # world <- camera (OpenCV)
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, (Twc[:3, :3] @ np.diag([1.0, -1.0, -1.0])).reshape(-1))  # OpenCV -> MuJoCo camera axes
    fovy = np.rad2deg(2 * np.arctan(emb.height / 2 / emb.K[1, 1]))
    orc.set_camera(Twc[:3, 3], q, fovy)
    op = emb.image_ops[0] if emb.image_ops else None
    out = []
    n = 0
    t = time.perf_counter()
    for qe in eps:
        ring = {}
        for i in range(len(qe)):
            ring[i] = orc.frame(qe[i])
            ring.pop(i - max(INTERVALS) - 1, None)
            for r in INTERVALS:
                if i - r >= 0:
                    fl, mk, _ = orc.pool(*orc.pixel_flow_frames(ring[i - r], ring[i]), op=op)
                    out.append((n + i, r, fl, mk))
        n += len(qe)
    return n / (time.perf_counter() - t), out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1200)
    ap.add_argument("--episode-length", type=int, default=100)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--ref-frames", type=int, default=200, help="frames for the (slow) MuJoCo reference")
    args = ap.parse_args()
    emb = Embodiment.load(YAML)
    emb.robot  # mesh loading is start-up, not throughput
    eps = episodes(args.frames, args.episode_length)
    n = sum(len(q) for q in eps)
    f1, f1_cpu = run_ours(emb, eps, 1)
    fN = run_ours(emb, eps, args.workers)[0] if args.workers > 1 else f1
    ref_eps = episodes(args.ref_frames, args.episode_length)
    fr, ref_out = reference(emb, ref_eps)

    # the two pipelines must agree on what was timed
    ours = [label_sequence(emb.robot, emb.camera(), q, INTERVALS) for q in ref_eps]
    agree, dfl, off = [], [], 0
    starts = np.cumsum([0] + [len(q) for q in ref_eps])
    for idx, r, fl, mk in ref_out:
        e = int(np.searchsorted(starts, idx, side="right") - 1)
        lab = ours[e][r]
        t = idx - starts[e]
        agree.append((lab.mask[t] == mk).mean())
        both = lab.mask[t] & mk
        dfl.append(np.abs(lab.flow[t][both] - fl[both]).ravel() * 224)
    dfl = np.concatenate(dfl) if dfl else np.zeros(1)

    print(f"LIBERO Panda ({len(emb.robot.faces)} triangles), agentview -> 224x224, rho = {INTERVALS}, {n} frames, "
          f"{os.cpu_count()} cores, load average at the end {os.getloadavg()[0]:.2f} (other processes share the cores)")
    print(f"  ours, 1 process           : {f1:8.1f} frames/s  ({f1_cpu:.1f} frames per CPU-second: the rate per "
          f"core when it is not shared)")
    print(f"  ours, {args.workers} processes         : {fN:8.1f} frames/s")
    print(f"  MuJoCo reference, 1 proc  : {fr:8.1f} frames/s  ({sum(len(q) for q in ref_eps)} frames; llvmpipe GL)")
    print(f"  ratio ours({args.workers}p) / reference : {fN / fr:8.2f}x    ratio 1p / 1p : {f1 / fr:.2f}x")
    print(f"  agreement on the reference frames: masks {np.mean(agree):.4%}, |dflow| mean {dfl.mean():.5f} px, "
          f"p99 {np.percentile(dfl, 99):.4f} px")


if __name__ == "__main__":
    main()
