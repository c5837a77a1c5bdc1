"""lerobot-temporalflow-check in simulation: the alignment score against calibration error, and --refine's recovery
(issue 15 §3 perturbation table).

A small SO-101 recording (sim/so101.py, front camera, 128x128 or --image-size) whose true calibration is the one the
recorder writes beside it (meta/so101_front.yaml, read from the MuJoCo model; the shipped so101_front.yaml at 128). The true camera is perturbed by rotations and
translations of given sizes in random directions; for each: the score, then --refine's fit from it and the error
left (camera centre mm, rotation degrees, and the mean reprojection error of robot surface points on the 224
policy plane, which is what the labels feel). Target: the true calibration scores above every perturbed one; the
refinement recovers it to <= 5 mm and <= 0.5 deg.

  python benchmarks/calibration_check_sim.py --root /tmp/so101_check --episodes 2                      # 128 px
  python benchmarks/calibration_check_sim.py --root /tmp/so101_check256 --episodes 2 --image-size 256  # 256 px

Measured with --frames 3 --dirs 2 (2-core CPU shared with other jobs, 2026-12-16; 2 recorded episodes, seed 0:
6 sampled frames; reprojection = mean distance of robot surface points on the 224 policy plane from where the true
camera puts them; --refine turning the camera about the robot, with restarts).

SO-101 front, 256x256 (true calibration score 0.7385), the <= 5 mm / 0.5 deg target met in every row:

| perturbation (mm, deg) | reproj. px | score | refined score | recovered error (mm, deg) | of it depth / lateral mm | reproj. px after |
|---|---|---|---|---|---|---|
| 10, 1 | 4.17 | 0.472 | 0.753 | 3.97, 0.117 | 3.75 / 1.31 | 0.20 |
| 10, 1 | 5.18 | 0.423 | 0.752 | 3.75, 0.069 | 3.71 / 0.54 | 0.21 |
| 20, 2 | 7.71 | 0.327 | 0.752 | 3.22, 0.100 | 3.14 / 0.74 | 0.19 |
| 20, 2 | 16.6 | 0.267 | 0.753 | 4.31, 0.088 | 4.24 / 0.78 | 0.19 |
| 30, 3 | 17.5 | 0.244 | 0.752 | 4.05, 0.151 | 3.78 / 1.45 | 0.19 |
| 30, 3 | 17.8 | 0.292 | 0.752 | 3.46, 0.126 | 3.31 / 1.01 | 0.19 |

SO-101 front, 128x128 (true calibration score 0.7475), the target missed (3-10 mm, 0.34-0.82 deg):

| perturbation (mm, deg) | reproj. px | score | refined score | recovered error (mm, deg) | of it depth / lateral mm | reproj. px after |
|---|---|---|---|---|---|---|
| 10, 1 | 4.17 | 0.573 | 0.755 | 10.11, 0.823 | 4.43 / 9.09 | 0.57 |
| 10, 1 | 5.18 | 0.528 | 0.755 | 10.12, 0.809 | 4.75 / 8.94 | 0.57 |
| 20, 2 | 7.71 | 0.426 | 0.759 | 8.96, 0.434 | 7.69 / 4.60 | 0.41 |
| 20, 2 | 16.6 | 0.332 | 0.755 | 3.02, 0.336 | 2.43 / 1.81 | 0.26 |
| 30, 3 | 17.5 | 0.316 | 0.759 | 9.04, 0.494 | 7.11 / 5.58 | 0.38 |
| 30, 3 | 17.8 | 0.383 | 0.758 | 9.77, 0.571 | 7.63 / 6.10 | 0.48 |

(Before the pivot parameterisation, the same 128 px rows ended 7-21 mm / 0.5-1.6 deg off, and two 256 px rows stuck
21-24 mm off at a lower score than the true camera's: Nelder-Mead crawling along the rotate-vs-shift valley.)

LIBERO agentview, 256x256 (recorded with `python -m lerobot_temporalflow.sim.libero_demos record
--root outputs/libero_check --tasks libero_spatial:0 --num-episodes 2`, then `python benchmarks/calibration_check_sim.py
--root outputs/libero_check --embodiment configs/embodiments/libero_panda_agentview.yaml --frames 3 --dirs 1`; true
calibration score 0.6891):

| perturbation (mm, deg) | reproj. px | score | refined score | recovered error (mm, deg) | of it depth / lateral mm | reproj. px after |
|---|---|---|---|---|---|---|
| 10, 1 | 2.56 | 0.442 | 0.703 | 4.05, 0.216 | 3.62 / 1.81 | 0.25 |
| 20, 2 | 11.25 | 0.327 | 0.703 | 4.11, 0.190 | 3.56 / 2.05 | 0.29 |
| 30, 3 | 12.57 | 0.302 | 0.703 | 4.18, 0.207 | 3.78 / 1.79 | 0.28 |

The true calibration scores above every perturbed one everywhere. What is left after refining is mostly depth along
the optical axis (3-4 mm: depth scales the silhouette by < 1 %), slightly biased: the refined score is a little above
the true camera's. On 128 px SO-101 frames (the arm ~30 px tall) the fit still trades rotation against translation
within a pixel: 0.3-0.6 px on the policy plane but up to 10 mm in pose; record the check's frames at 256 px or more.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", default="outputs/so101_check", help="dataset (recorded here if absent)")
    ap.add_argument("--embodiment", default=None, help="default: the SO-101 front camera file")
    ap.add_argument("--episodes", type=int, default=2, help="episodes to record if the dataset is absent")
    ap.add_argument("--image-size", type=int, default=128, help="SO-101 frames to record if the dataset is absent")
    ap.add_argument("--frames", type=int, default=6, help="sampled frames per episode")
    ap.add_argument("--sizes", default="10:1,20:2,30:3", help="perturbations mm:deg, each in --dirs random directions")
    ap.add_argument("--dirs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON table here too")
    args = ap.parse_args(argv)

    from lerobot_temporalflow.data.calibration_check import (
        Scorer,
        camera_with,
        load_samples,
        perturb,
        pose_error,
        refine,
    )
    from lerobot_temporalflow.data.embodiment import Embodiment

    root = Path(args.root)
    if args.embodiment is None:
        from lerobot_temporalflow.sim.so101 import record_so101_dataset

        if not (root / "meta" / "info.json").is_file():
            t0 = time.perf_counter()
            record_so101_dataset(root, args.episodes, seed=args.seed, image_size=args.image_size, progress=False)
            print(f"recorded {args.episodes} episodes in {time.perf_counter() - t0:.0f} s", flush=True)
        args.embodiment = root / "meta" / "so101_front.yaml"  # the recorder's, for its image size
    emb = Embodiment.load(args.embodiment)
    samples = load_samples(root, emb, frames=args.frames)
    scorer = Scorer(emb, samples)
    T_true = emb.T_cam_from_base
    true_score = scorer.score(camera_with(emb, T_true))
    print(f"true calibration: score {true_score:.4f} over {len(samples)} frames", flush=True)
    rng = np.random.default_rng(args.seed)
    # robot surface points at the sampled frames (base frame), for the reprojection error on the policy plane:
    # what a calibration error does to the labels (a rotation and a lateral shift can nearly cancel in the image)
    V = emb.robot.vertices[::50]
    L = emb.robot.vertex_link[::50]
    pts = np.concatenate([np.einsum("vij,vj->vi", s.T_links[L], np.c_[V, np.ones(len(V))])[:, :3] for s in samples])

    def plane_px(T):
        from lerobot_temporalflow.flow.camera import Camera
        from lerobot_temporalflow.flow.policy_plane import ImageTransform

        P = Camera(emb.K, emb.width, emb.height, T, ImageTransform(emb.image_ops)).projections()[0]  # 224 plane
        h = np.c_[pts, np.ones(len(pts))] @ P.T
        return h[:, :2] / h[:, 2:]

    px_true = plane_px(T_true)
    rows = []
    for size in args.sizes.split(","):
        mm, deg = (float(v) for v in size.split(":"))
        for _ in range(args.dirs):
            r = rng.normal(size=3)
            t = rng.normal(size=3)
            x = np.r_[r / np.linalg.norm(r) * np.radians(deg), t / np.linalg.norm(t) * mm / 1e3]
            T_p = perturb(T_true, x)
            s_p = scorer.score(camera_with(emb, T_p))
            t0 = time.perf_counter()
            T_r, _, s_r = refine(scorer, T_p, emb.K)
            e_mm, e_deg = pose_error(T_r, T_true)
            p_mm, p_deg = pose_error(T_p, T_true)
            # camera-centre error along the true optical axis (depth: scales the silhouette, weakly observable) and
            # across it (moves the silhouette)
            dc = T_true[:3, :3] @ ((-T_r[:3, :3].T @ T_r[:3, 3]) - (-T_true[:3, :3].T @ T_true[:3, 3]))
            reproj = lambda T: float(np.linalg.norm(plane_px(T) - px_true, axis=1).mean())  # noqa: E731
            row = {"perturbation_mm": round(p_mm, 1), "perturbation_deg": round(p_deg, 2), "score": round(s_p, 4),
                   "perturbed_reproj_px": round(reproj(T_p), 2), "recovered_reproj_px": round(reproj(T_r), 2),
                   "refined_score": round(s_r, 4), "recovered_mm": round(e_mm, 2), "recovered_deg": round(e_deg, 3),
                   "recovered_depth_mm": round(abs(dc[2]) * 1e3, 2), "recovered_lateral_mm": round(np.hypot(*dc[:2]) * 1e3, 2),
                   "refine_s": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"\ntrue calibration score {true_score:.4f} ({len(samples)} frames, {emb.path.name})")
    print("| perturbation (mm, deg) | reproj. px | score | refined score | recovered error (mm, deg) | "
          "of it depth / lateral mm | reproj. px after |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['perturbation_mm']}, {r['perturbation_deg']} | {r['perturbed_reproj_px']} | {r['score']} | "
              f"{r['refined_score']} | {r['recovered_mm']}, {r['recovered_deg']} | {r['recovered_depth_mm']} / "
              f"{r['recovered_lateral_mm']} | {r['recovered_reproj_px']} |")
    print(f"true above every perturbed: {all(true_score > r['score'] for r in rows)}")
    if args.out:
        Path(args.out).write_text(json.dumps({"true_score": true_score, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
