"""lerobot-temporalflow-check: does the embodiment's calibration put the rendered robot where the recorded robot is?

    lerobot-temporalflow-check DATASET EMBODIMENT [--episodes 0 3] [--frames 4] [--out DIR] [--video]
    lerobot-temporalflow-check DATASET EMBODIMENT --refine [--fit-intrinsics]   # writes EMBODIMENT stem + _refined.yaml
    lerobot-temporalflow-check DATASET EMBODIMENT --refine --out DIR             # ... into DIR instead

It renders the robot (silhouette + outline) over sampled recorded frames of the labels' camera on the policy plane
and writes a picture grid (and with --video one MP4 per episode), then prints an alignment score that needs no
segmentation of the recorded images. Per sampled frame t (and its predecessor s = t - gap, a static camera):

  motion  cosine similarity of the blurred temporal difference |I_t - I_s| with the blurred region where the
          rendered robot moved (silhouette at t XOR at s): the image changes where the robot moved;
  edges   mean over the rendered outline at t of exp(-d^2 / 2 sigma^2), d the distance to the nearest image edge
          (OpenCV Canny): the robot's outline lies on image edges.

score = mean over frames of (motion + edges) / 2, in [0, 1]. Below ALIGNMENT_WARNING it warns what to check.
A simulated recording that carries the simulator's own robot masks (meta/sim_robot_masks, data/sim_masks.py) also
gets the IoU of the rendered silhouette with them, and a warning below SIM_IOU_WARNING.
--refine maximises the score over the camera extrinsics (6-DoF; with --fit-intrinsics also fx, fy) from the YAML's
guess (Nelder-Mead, coarse-to-fine blur) and writes the corrected YAML next to the original (under --out when given),
never over it. A shipped embodiment's refinement goes to the working directory: the install's configs/ is never
written (a wheel's is site-packages, and a file there would list as shipped).
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

# Measured in simulation (docs/labelling.md §6, checking a calibration): the true calibration scores 0.5-0.7 on
# SO-101 and LIBERO; a 3 cm / 3 degree error already costs ~0.1-0.2; an unrelated pose scores < 0.3.
ALIGNMENT_WARNING = 0.4
# Simulated recordings carry the simulator's robot masks (data/sim_masks.py): the shipped sim calibrations reach
# IoU >= 0.93 on the check plane (tests/sim/test_so101.py); the SO-101 camera 1 cm sideways falls below 0.9
# (tests/data/test_calibration_check.py).
SIM_IOU_WARNING = 0.9
SIGMA_PX = 1.5  # blur / edge tolerance at the check's plane resolution
# Vertex-clustering cell for the check's renders: the score renders hundreds of silhouettes per --refine, and robot
# meshes carry up to ~400k triangles (SO-101's STLs); 2 mm moves an outline by < 1 mm, well below a check-plane pixel.
CHECK_MESH_CELL_M = 0.002


def decimated(robot, cell: float = CHECK_MESH_CELL_M):
    """The robot with each link's mesh vertex-clustered to `cell` (same links, same FK): silhouettes only."""
    from dataclasses import replace

    key = np.c_[robot.vertex_link, np.floor(robot.vertices / cell).astype(np.int64)]  # (V, 4): link + grid cell
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    V = np.zeros((len(first), 3))
    np.add.at(V, inv, robot.vertices)
    V /= np.bincount(inv, minlength=len(first))[:, None]  # cluster means
    F = inv[robot.faces]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    F = np.unique(F, axis=0)  # (F', 3)
    return replace(robot, vertices=V, vertex_link=robot.vertex_link[first].astype(np.int32), faces=F.astype(np.int32))


@dataclass
class Sample:
    episode: int
    index: int  # global index of frame t
    image: np.ndarray  # (S, S) float32 gray on the check plane, frame t
    prev: np.ndarray  # frame s = t - gap
    T_links: np.ndarray  # (L, 4, 4) at t
    T_links_prev: np.ndarray
    rgb: np.ndarray = field(repr=False, default=None)  # (S, S, 3) uint8, for the pictures


def plane_size(emb) -> int:
    """Check-plane side: at least twice the stored image (sub-pixel outlines), within [224, 512]."""
    return int(min(512, max(224, 2 * max(emb.width, emb.height))))


def camera_with(emb, T: np.ndarray, K: np.ndarray | None = None, size: int | None = None):
    from lerobot_temporalflow.flow.camera import Camera
    from lerobot_temporalflow.flow.policy_plane import ImageTransform

    return Camera(emb.K if K is None else K, emb.width, emb.height, T,
                  ImageTransform(emb.image_ops, size=size or plane_size(emb)))


def load_samples(root, emb, episodes=None, frames: int = 4, gap: int = 8) -> list[Sample]:
    """`frames` evenly spaced frames t >= gap of each chosen episode (default: up to 4 episodes spread over the
    dataset), decoded through LeRobotDataset and mapped onto the check plane with pi05's resize-with-pad."""
    for name, v in (("--frames", frames), ("--gap", gap)):  # --frames 0 sampled nothing, then blamed the episodes
        if v < 1:
            raise ValueError(f"{name} {v}: must be >= 1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.data.label_store import read_columns, read_info
    from lerobot_temporalflow.flow.policy_plane import ImageTransform, transform_image
    from lerobot_temporalflow.video_backend import choose_video_backend

    root = Path(root)
    info = read_info(root)
    emb.check_dataset_features(info["features"], str(root))
    if emb.extrinsics_key:
        raise ValueError(f"{emb.path}: the check fits one static camera; this embodiment reads per-frame extrinsics "
                         f"from {emb.extrinsics_key!r}")
    keys = emb.source_keys()
    cols = read_columns(root, keys)
    ep = cols["episode_index"]
    all_eps = list(dict.fromkeys(int(e) for e in ep))
    if episodes is None:
        episodes = [all_eps[i] for i in np.unique(np.linspace(0, len(all_eps) - 1, min(4, len(all_eps))).astype(int))]
    unknown = [e for e in episodes if e not in all_eps]
    if unknown:
        raise ValueError(f"{root}: no episode {unknown[0]} (episodes {all_eps[0]}..{all_eps[-1]})")
    ds = LeRobotDataset(info.get("repo_id") or f"local/{root.name}", root=root, video_backend=choose_video_backend())
    size = plane_size(emb)
    out = []
    for e in episodes:
        idx = np.flatnonzero(ep == e)
        a, b = int(idx[0]), int(idx[-1]) + 1
        if b - a <= gap:
            continue
        q = emb.joint_positions({k: cols[k][a:b] for k in keys}, info["features"], episode=e, first_index=a)
        T = emb.robot.fk(np.nan_to_num(q))  # (n, L, 4, 4)
        for t in np.unique(np.linspace(gap, b - a - 1, frames).astype(int)):
            pair = []
            for i in (a + t, a + t - gap):
                img = ds[int(i)][emb.camera_key]  # (C, H, W) float in [0, 1]
                pl = transform_image(img[None].float().clamp(0, 1), ImageTransform((), size=size))[0]  # (3, S, S)
                pair.append((pl.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))  # (S, S, 3)
            gray = [p.astype(np.float32).mean(-1) / 255 for p in pair]
            out.append(Sample(int(e), a + int(t), gray[0], gray[1], T[t], T[t - gap], rgb=pair[0]))
    if not out:
        raise ValueError(f"{root}: no episode among {episodes} is longer than the gap ({gap} frames)")
    return out


# ------------------------------------------------------------------------------------------------- score
class Scorer:
    """Alignment score of a camera guess over fixed samples (image terms are precomputed once)."""

    def __init__(self, emb, samples: list[Sample], sigma: float = SIGMA_PX):
        import cv2

        from lerobot_temporalflow.flow.render import Renderer

        self.emb, self.samples, self.size = emb, samples, plane_size(emb)
        self.renderer = Renderer(decimated(emb.robot), self.size, cull=False)  # clustered meshes are not closed
        self.set_sigma(sigma)
        self._cv2 = cv2

    def set_sigma(self, sigma: float):
        import cv2

        self.sigma = float(sigma)
        self.D, self.dt = [], []
        for s in self.samples:
            d = cv2.GaussianBlur(np.abs(s.image - s.prev), (0, 0), self.sigma)
            self.D.append(d / (np.linalg.norm(d) + 1e-12))
            g = cv2.GaussianBlur((s.image * 255).astype(np.uint8), (0, 0), 1.0)
            edges = cv2.Canny(g, 30, 90)
            self.dt.append(cv2.distanceTransform((edges == 0).astype(np.uint8), cv2.DIST_L2, 5))

    def silhouettes(self, cam) -> list[tuple[np.ndarray, np.ndarray]]:
        P = cam.projections()[0]
        m = cam.mapping
        out = []
        for s in self.samples:
            sil = [self.renderer.render(self.renderer.link_projections(P, T), m.valid, m.mirrored, cam.znear).link >= 0
                   for T in (s.T_links, s.T_links_prev)]
            out.append((sil[0].copy(), sil[1].copy()))
        return out

    def terms(self, cam) -> tuple[np.ndarray, np.ndarray]:
        """(motion, edges) per sample for camera `cam`."""
        cv2 = self._cv2
        motion, edges = [], []
        kernel = np.ones((3, 3), np.uint8)
        for (a, b), D, dt in zip(self.silhouettes(cam), self.D, self.dt):
            R = cv2.GaussianBlur((a ^ b).astype(np.float32), (0, 0), self.sigma)
            nr = np.linalg.norm(R)
            motion.append(float((D * R).sum() / nr) if nr > 0 else np.nan)
            outline = a & ~cv2.erode(a.astype(np.uint8), kernel).astype(bool)
            edges.append(float(np.exp(-dt[outline] ** 2 / (2 * self.sigma ** 2)).mean()) if outline.any() else 0.0)
        return np.array(motion), np.array(edges)

    def score(self, cam) -> float:
        motion, edges = self.terms(cam)
        per = np.where(np.isnan(motion), edges, (np.nan_to_num(motion) + edges) / 2)  # a still robot: edges only
        return float(per.mean())


# ------------------------------------------------------------------------------------------------- refine
def perturb(T: np.ndarray, x: np.ndarray, pivot: np.ndarray | None = None) -> np.ndarray:
    """T_cam_from_base after a camera-frame correction x = (rotation vector (3) rad, translation (3) m): camera-frame
    points p -> R (p - pivot) + pivot + t, the rotation about ``pivot`` (camera frame; default the camera centre)."""
    from scipy.spatial.transform import Rotation

    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
    D[:3, 3] = x[3:6] if pivot is None else pivot - D[:3, :3] @ pivot + x[3:6]
    return D @ T


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(camera-centre distance in mm, rotation angle in degrees) between two base->camera transforms."""
    from scipy.spatial.transform import Rotation

    ca = -T_a[:3, :3].T @ T_a[:3, 3]
    cb = -T_b[:3, :3].T @ T_b[:3, 3]
    ang = Rotation.from_matrix(T_a[:3, :3] @ T_b[:3, :3].T).magnitude()
    return float(np.linalg.norm(ca - cb) * 1e3), float(np.degrees(ang))


def robot_pivot(samples: list[Sample], T_cam_from_base: np.ndarray) -> np.ndarray:
    """(3,) mean position of the robot's links over the samples, in the camera frame of ``T_cam_from_base``."""
    origins = np.concatenate([s.T_links[:, :, 3] for s in samples])  # (S*L, 4) homogeneous link origins, base frame
    return (origins @ T_cam_from_base.T)[:, :3].mean(axis=0)


def refine(scorer: Scorer, T0: np.ndarray, K0: np.ndarray, fit_intrinsics: bool = False, max_evals: int = 600):
    """Maximise the score from (T0, K0): Nelder-Mead over the 6-DoF correction (+ fx, fy scale), first at a wide
    blur (basin), then at the check's own, restarted from its best point while that still gains. Returns
    (T, K, score).

    The rotation turns the camera about the robot (``robot_pivot``), not about its own centre: turning about the
    centre by 1 deg moves a robot 0.5 m away ~9 mm across the image, which a lateral shift of the camera undoes, and
    Nelder-Mead crawls along that diagonal valley (measured: stuck 20+ mm off on 256 px SO-101 frames). About the
    robot, a rotation and a shift change the picture independently.
    """
    from scipy.optimize import minimize

    n = 8 if fit_intrinsics else 6
    scale = np.r_[np.full(3, np.radians(1.0)), np.full(3, 0.01), np.full(2, 0.01)][:n]  # 1 deg, 1 cm, 1 %
    pivot = robot_pivot(scorer.samples, T0)

    def unpack(z):
        x = z * scale
        K = K0.copy()
        if fit_intrinsics:
            K[0, 0] *= 1 + x[6]
            K[1, 1] *= 1 + x[7]
        return perturb(T0, x, pivot), K

    def loss(z):
        T, K = unpack(z)
        return -scorer.score(camera_with(scorer.emb, T, K))

    def search(z, init, evals):
        simplex = np.vstack([z, z + init * np.eye(n)])
        res = minimize(loss, z, method="Nelder-Mead",
                       options={"initial_simplex": simplex, "maxfev": evals, "xatol": 0.02, "fatol": 1e-5})
        return res.x, -res.fun

    z = np.zeros(n)
    base_sigma = scorer.sigma
    budget = max_evals // 4
    for sigma, init in ((4 * base_sigma, 3.0), (2 * base_sigma, 1.0)):
        scorer.set_sigma(sigma)
        z, _ = search(z, init, budget)
    scorer.set_sigma(base_sigma)
    z, best = search(z, 0.3, budget)
    for _ in range(3):  # a fresh simplex leaves a collapsed one's dead end
        z_new, s_new = search(z, 0.3, budget // 2)
        if s_new <= best + 1e-4:
            break
        z, best = z_new, s_new
    T, K = unpack(z)
    return T, K, scorer.score(camera_with(scorer.emb, T, K))


def write_refined_yaml(emb, T: np.ndarray, K: np.ndarray | None, score_before: float, score_after: float,
                       out_dir: Path | None = None) -> Path:
    """<stem>_refined.yaml in `out_dir` (default: next to the embodiment file, or the working directory for a shipped
    one): the same content with the fitted camera. Written elsewhere, its relative robot paths are made absolute (as
    Embodiment.resolve_path reads them)."""
    from lerobot_temporalflow.data.embodiment import dump_embodiment
    from lerobot_temporalflow.shipped_configs import is_shipped, shipped_configs_dir

    raw = dict(emb.raw)
    if out_dir is None:
        folder = Path.cwd() if is_shipped(emb.path) else emb.path.parent
    elif is_shipped(out_dir):
        raise ValueError(f"--out {out_dir} is inside the install's shipped configs ({shipped_configs_dir()}): a "
                         "refined embodiment written there would list as shipped; give a folder of your own")
    else:
        folder = Path(out_dir)
    if folder.resolve() != emb.path.parent.resolve() and isinstance(raw.get("robot"), dict):
        robot = dict(raw["robot"])
        for k in ("urdf", "mjcf"):
            if isinstance(robot.get(k), str) and not robot[k].startswith("pkg://"):
                robot[k] = str(emb.resolve_path(robot[k]).resolve())
        if isinstance(robot.get("package_dirs"), dict):
            robot["package_dirs"] = {n: v if str(v).startswith("pkg://") else str(emb.resolve_path(v).resolve())
                                     for n, v in robot["package_dirs"].items()}
        raw["robot"] = robot
    cam = dict(raw["camera"])
    cam["T_cam_from_base"] = [[float(v) for v in row] for row in T]
    if K is not None:
        cam.pop("fovy_deg", None)
        cam["K"] = [[float(v) for v in row] for row in K]
    raw["camera"] = cam
    raw["name"] = f"{raw.get('name', emb.path.stem)}_refined"
    out = folder / f"{emb.path.stem}_refined.yaml"
    if out.resolve() == emb.path.resolve():
        raise ValueError(f"refusing to write over {emb.path}")
    folder.mkdir(parents=True, exist_ok=True)
    head = (f"Written by lerobot-temporalflow-check --refine from {emb.path.name}: the camera fitted to the "
            f"recorded frames\n(alignment score {score_before:.3f} -> {score_after:.3f}). Look at the picture "
            f"before labelling with it.")
    out.write_text(dump_embodiment(raw, header=head))  # the generated files' one writer and number format
    return out


# ------------------------------------------------------------------------------------------------- pictures
def overlay(sample: Sample, sil: np.ndarray) -> np.ndarray:
    """(S, S, 3) uint8: the frame, the rendered silhouette tinted green, its outline in red."""
    import cv2

    img = sample.rgb.copy()
    tint = img.astype(np.float32)
    tint[sil] = 0.55 * tint[sil] + 0.45 * np.array([0, 255, 0])
    outline = sil & ~cv2.erode(sil.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    tint[outline] = (255, 0, 0)
    return tint.round().astype(np.uint8)


def picture_grid(tiles: list[np.ndarray], labels: list[str], cols: int = 4) -> np.ndarray:
    import cv2

    S = tiles[0].shape[0]
    rows = -(-len(tiles) // cols)
    grid = np.full((rows * (S + 18), cols * S, 3), 255, np.uint8)
    for i, (t, lab) in enumerate(zip(tiles, labels)):
        r, c = divmod(i, cols)
        grid[r * (S + 18) + 18:(r + 1) * (S + 18), c * S:(c + 1) * S] = t
        cv2.putText(grid, lab, (c * S + 3, r * (S + 18) + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    return grid


def write_png(path: Path, rgb: np.ndarray):
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), rgb[..., ::-1]):
        raise OSError(f"could not write {path}")


def write_episode_videos(root, emb, cam, episodes, out_dir: Path, fps: float) -> list[Path]:
    """One MP4 per episode: every frame with the rendered robot over it."""
    import cv2
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.data.label_store import read_columns, read_info
    from lerobot_temporalflow.flow.policy_plane import ImageTransform, transform_image
    from lerobot_temporalflow.flow.render import Renderer
    from lerobot_temporalflow.video_backend import choose_video_backend

    info = read_info(Path(root))
    keys = emb.source_keys()
    cols = read_columns(Path(root), keys)
    ds = LeRobotDataset(info.get("repo_id") or f"local/{Path(root).name}", root=root, video_backend=choose_video_backend())
    S = cam.plane_size
    ren = Renderer(decimated(emb.robot), S, cull=False)
    P, m = cam.projections()[0], cam.mapping
    paths = []
    for e in episodes:
        idx = np.flatnonzero(cols["episode_index"] == e)
        a, b = int(idx[0]), int(idx[-1]) + 1
        q = emb.joint_positions({k: cols[k][a:b] for k in keys}, info["features"], episode=e, first_index=a)
        T = emb.robot.fk(np.nan_to_num(q))
        path = out_dir / f"check_episode_{e:06d}.mp4"
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (S, S))
        if not w.isOpened():
            raise OSError(f"OpenCV cannot write {path} (no mp4v encoder in this build)")
        for t in range(b - a):
            img = transform_image(ds[a + t][emb.camera_key][None].float().clamp(0, 1), ImageTransform((), size=S))[0]
            rgb = (img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            sil = ren.render(ren.link_projections(P, T[t]), m.valid, m.mirrored, cam.znear).link >= 0
            w.write(overlay(Sample(e, a + t, None, None, None, None, rgb=rgb), sil)[..., ::-1])
        w.release()
        paths.append(path)
    return paths


# ------------------------------------------------------------------------------------------------- CLI
@dataclass
class CheckResult:
    score: float
    motion: float
    edges: float
    frames: int
    picture: Path
    refined_yaml: Path | None = None
    refined_score: float | None = None
    videos: list = field(default_factory=list)
    sim_iou: float | None = None  # silhouette vs the simulator's robot segmentation (sim recordings only)
    refined_sim_iou: float | None = None

    @property
    def ok(self) -> bool:
        return self.score >= ALIGNMENT_WARNING and (self.sim_iou is None or self.sim_iou >= SIM_IOU_WARNING)


def simulator_masks(root, emb, samples: list[Sample], size: int) -> list[np.ndarray] | None:
    """The simulator's own robot segmentation (data/sim_masks.py) of each sample's frame t, mapped onto the
    (size, size) check plane as the images are; None when the dataset carries no simulator masks."""
    import torch

    from lerobot_temporalflow.data.sim_masks import read_robot_masks
    from lerobot_temporalflow.flow.policy_plane import ImageTransform, transform_image

    masks = read_robot_masks(root, emb.camera_key)
    if masks is None:
        return None
    missing = [s.index for s in samples if s.index not in masks]
    if missing:
        raise ValueError(f"{root}: the simulator's robot masks for {emb.camera_key!r} lack frame {missing[0]}")
    out = []
    for s in samples:
        m = torch.from_numpy(masks[s.index].astype(np.float32))[None, None].expand(1, 3, -1, -1)  # (1, 3, H, W)
        out.append(transform_image(m, ImageTransform((), size=size))[0, 0].numpy() > 0.5)  # (S, S) bool
    return out


def simulator_iou(plane_masks: list[np.ndarray], silhouettes) -> float:
    """Mean IoU over the samples of the rendered silhouette at t with the simulator's mask of that frame."""
    from lerobot_temporalflow.data.sim_masks import iou

    return float(np.mean([iou(sil, m) for m, (sil, _) in zip(plane_masks, silhouettes, strict=True)]))


def check(dataset, embodiment_yaml, *, episodes=None, frames: int = 4, gap: int = 8, out=None, video: bool = False,
          do_refine: bool = False, fit_intrinsics: bool = False) -> CheckResult:
    from lerobot_temporalflow.data.labelling import resolve_root
    from lerobot_temporalflow.data.scenes import load_embodiment

    root = resolve_root(dataset)
    emb = load_embodiment(embodiment_yaml)
    samples = load_samples(root, emb, episodes, frames, gap)
    scorer = Scorer(emb, samples)
    cam = camera_with(emb, emb.T_cam_from_base)
    motion, edges = scorer.terms(cam)
    score = scorer.score(cam)
    given_out = Path(out) if out else None  # --refine writes its YAML there only when asked to
    out = given_out or root / "temporal_flow_check"
    sils = scorer.silhouettes(cam)
    sim_masks = simulator_masks(root, emb, samples, scorer.size)  # read and mapped once, for the file and --refine
    tiles = [overlay(s, a) for s, (a, _) in zip(samples, sils)]
    labels = [f"ep {s.episode} idx {s.index}" for s in samples]
    res = CheckResult(score, float(np.nanmean(motion)) if np.isfinite(motion).any() else float("nan"),
                      float(edges.mean()), len(samples), out / f"check_{emb.path.stem}.png",
                      sim_iou=None if sim_masks is None else simulator_iou(sim_masks, sils))
    if do_refine:
        T, K, after = refine(scorer, emb.T_cam_from_base, emb.K, fit_intrinsics)
        res.refined_yaml = write_refined_yaml(emb, T, K if fit_intrinsics else None, score, after, given_out)
        res.refined_score = after
        sils = scorer.silhouettes(camera_with(emb, T, K))
        res.refined_sim_iou = None if sim_masks is None else simulator_iou(sim_masks, sils)
        tiles += [overlay(s, a) for s, (a, _) in zip(samples, sils)]
        labels += [f"refined ep {s.episode} idx {s.index}" for s in samples]
    write_png(res.picture, picture_grid(tiles, labels))
    if video:
        from lerobot_temporalflow.data.label_store import read_info

        eps = sorted({s.episode for s in samples})
        res.videos = write_episode_videos(root, emb, camera_with(emb, emb.T_cam_from_base), eps, out,
                                          float(read_info(root).get("fps", 10)))
    return res


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lerobot-temporalflow-check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", help="LeRobotDataset root (folder with meta/info.json) or a repo id in HF_LEROBOT_HOME")
    p.add_argument("embodiment", help="embodiment YAML (configs/embodiments/*.yaml)")
    p.add_argument("--episodes", type=int, nargs="+", default=None, help="episode indices (default: 4 spread out)")
    p.add_argument("--frames", type=int, default=4, help="sampled frames per episode (>= 1)")
    p.add_argument("--gap", type=int, default=8, help="frames between the two images of the motion term (>= 1)")
    p.add_argument("--out", default=None, help="output folder (default: DATASET/temporal_flow_check)")
    p.add_argument("--video", action="store_true", help="also one MP4 per checked episode")
    p.add_argument("--refine", action="store_true",
                   help="fit the camera extrinsics to the frames; writes <embodiment>_refined.yaml next to it "
                        "(a shipped embodiment: in the working directory), or under --out when given")
    p.add_argument("--fit-intrinsics", action="store_true", help="with --refine: also fit fx, fy")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        res = check(args.dataset, args.embodiment, episodes=args.episodes, frames=args.frames, gap=args.gap,
                    out=args.out, video=args.video, do_refine=args.refine, fit_intrinsics=args.fit_intrinsics)
    except (ValueError, FileNotFoundError, KeyError, OSError) as e:
        print(f"lerobot-temporalflow-check: error: {e}", file=sys.stderr)
        return 2
    print(f"alignment score {res.score:.3f} (motion {res.motion:.3f}, edges {res.edges:.3f}) over {res.frames} "
          f"frames; picture {res.picture}")
    if res.sim_iou is not None:
        print(f"simulator segmentation IoU {res.sim_iou:.3f} (rendered silhouette vs the recorder's robot masks)")
    for v in res.videos:
        print(f"video {v}")
    if res.sim_iou is not None and res.sim_iou < SIM_IOU_WARNING:
        print(f"WARNING: simulator segmentation IoU {res.sim_iou:.3f} < {SIM_IOU_WARNING}: {args.embodiment} does "
              f"not draw the robot where the simulator did; check the camera and base pose against the scene",
              file=sys.stderr)
    if res.score < ALIGNMENT_WARNING:
        print(f"WARNING: alignment score {res.score:.3f} < {ALIGNMENT_WARNING}: the rendered robot does not sit on "
              f"the recorded one. Check the camera K against the stored image resolution (K is for "
              f"{args.embodiment}'s width x height), T_cam_from_base in OpenCV axes (x right, y down, z forward; a "
              f"ROS/OpenGL camera needs diag(1, -1, -1)), and image_ops (a flipped or rotated stored image); "
              f"look at {res.picture}, or try --refine", file=sys.stderr)
    if res.refined_yaml is not None:
        iou = "" if res.refined_sim_iou is None else f", simulator segmentation IoU {res.refined_sim_iou:.3f}"
        print(f"refined: alignment score {res.refined_score:.3f}{iou}; wrote {res.refined_yaml}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
