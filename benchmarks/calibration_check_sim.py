"""lerobot-temporalflow-check in simulation: the alignment score against calibration error, and --refine's recovery
(issue 15 §3 perturbation table).

A small SO-101 recording (sim/so101.py, front camera, 128x128) whose true calibration is the shipped
configs/embodiments/so101_front.yaml (read from the MuJoCo model). The true camera is perturbed by rotations and
translations of given sizes in random directions; for each: the score, then --refine's fit from it and the error
left (camera centre mm, rotation degrees, and the mean reprojection error of robot surface points on the 224
policy plane, which is what the labels feel). Target: the true calibration scores above every perturbed one; the
refinement recovers it to <= 5 mm and <= 0.5 deg.

  python benchmarks/calibration_check_sim.py --root /tmp/so101_check --episodes 2

Measured (that command with --frames 3, 2-core CPU shared with other jobs, 2026-12-16; 2 recorded episodes,
seed 0: 6 sampled frames; true calibration score 0.7475; reprojection = mean distance of robot surface points on the
224 policy plane from where the true camera puts them):

| perturbation (mm, deg) | reproj. px | score | refined score | recovered error (mm, deg) | of it depth / lateral mm | reproj. px after |
|---|---|---|---|---|---|---|
| 10, 1 | 4.17 | 0.573 | 0.759 | 12.9, 0.72 | 9.7 / 8.4 | 0.51 |
| 10, 1 | 5.18 | 0.527 | 0.755 | 7.4, 0.53 | 4.1 / 6.2 | 0.41 |
| 20, 2 | 7.71 | 0.426 | 0.738 | 16.1, 1.31 | 0.2 / 16.1 | 0.76 |
| 20, 2 | 16.6 | 0.332 | 0.743 | 21.2, 1.63 | 6.2 / 20.3 | 0.90 |
| 30, 3 | 17.5 | 0.316 | 0.752 | 7.3, 0.54 | 4.3 / 5.9 | 0.56 |
| 30, 3 | 17.8 | 0.383 | 0.754 | 16.3, 0.98 | 11.6 / 11.6 | 0.65 |

LIBERO agentview, 256x256 (recorded with `python -m lerobot_temporalflow.sim.libero record --root outputs/libero_check
--tasks libero_spatial:0 --num-episodes 2`, then `python benchmarks/calibration_check_sim.py --root outputs/libero_check
--embodiment configs/embodiments/libero_panda_agentview.yaml --frames 3 --dirs 1`, 2026-12-16, CPU shared with the test
suite; true calibration score 0.6891 over 6 frames):

| perturbation (mm, deg) | reproj. px | score | refined score | recovered error (mm, deg) | of it depth / lateral mm | reproj. px after |
|---|---|---|---|---|---|---|
| 10, 1 | 2.56 | 0.442 | 0.697 | 4.09, 0.226 | 3.22 / 2.51 | 0.35 |
| 20, 2 | 11.25 | 0.327 | 0.702 | 4.03, 0.051 | 3.52 / 1.96 | 0.36 |
| 30, 3 | 12.57 | 0.302 | 0.702 | 3.12, 0.093 | 3.06 / 0.63 | 0.33 |

On LIBERO the true calibration scores above every perturbed one and --refine meets 5 mm / 0.5 deg (the arm fills
much more of the 256x256 frame). On SO-101 the score ranks the true calibration above every perturbed one, and
--refine brings the robot back to 0.4-0.9 px
of where the true camera draws it, but it does not meet 5 mm / 0.5 deg in pose on these 128x128 frames: the fit
trades rotation against translation (the same image to within a pixel), and depth scales a ~30 px arm by < 1 %.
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
        from lerobot_temporalflow.sim.so101 import SIM_YAML, record_so101_dataset

        args.embodiment = SIM_YAML
        if not (root / "meta" / "info.json").is_file():
            t0 = time.perf_counter()
            record_so101_dataset(root, args.episodes, seed=args.seed, progress=False)
            print(f"recorded {args.episodes} episodes in {time.perf_counter() - t0:.0f} s", flush=True)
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
