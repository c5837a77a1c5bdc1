"""Arrows of a temporal-flow label (or a prediction next to it) over the frame it is defined on (paper §III-B:
patches of the source frame t-rho, flow to frame t, on the 224x224 policy plane, normalized by 224)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_temporalflow.constants import FLOW_GRID, PATCH_SIZE, POLICY_IMAGE_SIZE


# arrow colours of the robot parts in draw_dataset_flow(link_groups=...): first group red, second cyan, ...
GROUP_COLOURS = ((255, 40, 40), (40, 220, 255), (80, 255, 80), (255, 220, 40))


def draw_flow_field(plane_image: np.ndarray, flow: np.ndarray, mask: np.ndarray, *, upscale: int = 2,
                    gain: float = 1.0, colour=(255, 40, 40), patch_group: np.ndarray | None = None,
                    group_colours=GROUP_COLOURS) -> np.ndarray:
    """(224, 224, 3) uint8 policy-plane image, (16, 16, 2) flow, (16, 16) mask -> (224u, 224u, 3) uint8 picture.

    An arrow starts at each valid patch centre and ends where that robot surface is at frame t (times `gain`);
    masked patches get no arrow, valid patches with sub-pixel motion a dot. `patch_group` (16, 16) int: colour each
    patch's arrow by group (`group_colours[g]`, e.g. which arm of a bimanual robot); -1 keeps `colour`.
    """
    import cv2

    if plane_image.shape != (POLICY_IMAGE_SIZE, POLICY_IMAGE_SIZE, 3):
        raise ValueError(f"plane_image: expected (224, 224, 3), got {plane_image.shape}")
    if flow.shape != (FLOW_GRID, FLOW_GRID, 2) or mask.shape != (FLOW_GRID, FLOW_GRID):
        raise ValueError(f"flow/mask: expected (16, 16, 2)/(16, 16), got {flow.shape}/{mask.shape}")
    S = POLICY_IMAGE_SIZE * upscale
    img = cv2.resize(np.ascontiguousarray(plane_image), (S, S), interpolation=cv2.INTER_NEAREST)
    img = (0.6 * img).astype(np.uint8)  # dim the frame so the arrows read
    for gy, gx in zip(*np.nonzero(mask > 0.5)):
        g = -1 if patch_group is None else int(patch_group[gy, gx])
        col = colour if g < 0 else group_colours[g % len(group_colours)]
        c = np.array([gx + 0.5, gy + 0.5]) * PATCH_SIZE * upscale  # patch centre, (x, y) on the upscaled plane
        d = flow[gy, gx] * POLICY_IMAGE_SIZE * upscale * gain  # normalized by 224 -> pixels
        p0, p1 = tuple(int(round(v)) for v in c), tuple(int(round(v)) for v in c + d)
        if np.hypot(*d) < 1.5:
            cv2.circle(img, p0, 2, col, -1)
        else:
            cv2.arrowedLine(img, p0, p1, col, 1, tipLength=0.3)
    return img


def patch_link_groups(embodiment, q_src: np.ndarray, link_groups: dict[str, tuple[str, ...]]) -> np.ndarray:
    """(16, 16) int: per policy-plane patch, the index of the `link_groups` entry (name -> link-name prefixes) owning
    most of its robot pixels in the render at joint positions q_src (dof,); -1 where the robot is not seen. The
    labels' own renderer and camera (one link-id space for the whole robot, e.g. both arms of gym-aloha)."""
    from lerobot_temporalflow.flow.render import Renderer

    robot, cam = embodiment.robot, embodiment.camera()
    link = Renderer(robot, cam.plane_size).render_camera(cam, robot.fk(q_src[None])[0]).link  # (224, 224)
    prefixes = list(link_groups.values())
    of_link = np.array([next((i for i, p in enumerate(prefixes) if n.startswith(tuple(p))), -1)
                        for n in robot.link_names] + [-1])  # index -1 (background) -> -1
    grp = of_link[link]  # (224, 224)
    G = FLOW_GRID
    votes = np.stack([(grp == i).reshape(G, PATCH_SIZE, G, PATCH_SIZE).sum(axis=(1, 3)) for i in range(len(prefixes))])
    return np.where(votes.max(0) > 0, votes.argmax(0), -1)  # (n_groups, 16, 16) -> (16, 16)


def draw_dataset_flow(dataset_root, out_png, *, rho: int = 8, frame: int | None = None, camera_key: str | None = None,
                      gain: float = 1.0, embodiment=None, link_groups: dict[str, tuple[str, ...]] | None = None) -> Path:
    """Picture of `observation.temporal_flow.{rho}` from a labelled dataset's sidecar over its source frame t-rho.

    frame: the target frame t (global index); default: the frame with the most valid patches. The camera image goes
    through the same policy-plane transform as the labels (`flow.policy_plane.transform_image`).
    link_groups (with the labels' `embodiment`, a path or Embodiment): colour the arrows by robot part, e.g.
    {"left arm": ("vx300s_left",), "right arm": ("vx300s_right",)}; the default frame is then the one (of 48
    covered frames) whose least-moving part moves most, and a legend names the colours.
    """
    import cv2
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.data.label_store import LabelStore
    from lerobot_temporalflow.flow.policy_plane import ImageTransform, transform_image
    from lerobot_temporalflow.video_backend import choose_video_backend

    root = Path(dataset_root)
    store = LabelStore.open(root)
    arrays = store.arrays()
    if f"flow_{rho}" not in arrays:
        raise ValueError(f"{store.dir} has labels for intervals {store.intervals}, not {rho}")
    emb = store.manifest["embodiment"]  # the labels' own camera and image ops, whatever YAML is on disk now
    camera_key = camera_key or emb["camera_key"]
    flow, mask = arrays[f"flow_{rho}"], arrays[f"mask_{rho}"]
    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend=choose_video_backend())
    groups_of = None
    if link_groups is not None:
        from lerobot_temporalflow.data.embodiment import Embodiment
        from lerobot_temporalflow.data.scenes import load_embodiment

        if embodiment is None:
            raise ValueError("draw_dataset_flow: link_groups needs the labels' embodiment")
        emb = embodiment if isinstance(embodiment, Embodiment) else load_embodiment(embodiment)
        cols = sorted({s.key for s in emb.joints.values() if s.key is not None})
        table = {k: np.asarray(ds.hf_dataset[k], dtype=np.float64).reshape(len(ds), -1) for k in cols}
        q_all = emb.joint_positions(table, ds.meta.features)  # (N, dof); the frames' own episodes do not matter

        def groups_of(t):
            return patch_link_groups(emb, q_all[t], link_groups)
    if frame is None:
        per_frame = mask.reshape(len(mask), -1).sum(1)
        if groups_of is not None:  # among 48 well-covered frames, the one whose least-moving group moves most
            covered = np.nonzero(per_frame > 0)[0]
            cand = [int(t) for t in covered[np.linspace(0, len(covered) - 1, min(48, len(covered))).astype(int)]]
            speed = np.linalg.norm(flow, axis=-1) * mask  # (N, 16, 16)
            score = [min((speed[t] * (groups_of(t - rho) == g)).sum() for g in range(len(link_groups))) for t in cand]
            frame = cand[int(np.argmax(score))]
        else:
            frame = int(np.argmax(per_frame))
    src = frame - rho
    if src < 0 or ds[src]["episode_index"] != ds[frame]["episode_index"]:
        raise ValueError(f"frame {frame}: its source frame {src} is not in the same episode (no {rho}-step label)")
    img = ds[src][camera_key][None]  # (1, 3, H, W) float in [0, 1]
    # The stored frame already has the embodiment's image ops applied (they map the pinhole image to the dataset
    # frame), so only the policy-plane resize remains: the same plane the labels live on.
    plane = transform_image(img, ImageTransform(()))[0]  # (3, 224, 224)
    plane = (plane.clamp(0, 1) * 255).to(torch.uint8).permute(1, 2, 0).numpy()
    patch_group = groups_of(src) if groups_of is not None else None
    pic = draw_flow_field(plane, np.asarray(flow[frame]), np.asarray(mask[frame]), gain=gain, patch_group=patch_group)
    if link_groups is not None:
        for i, name in enumerate(link_groups):
            n = int(((patch_group == i) & (np.asarray(mask[frame]) > 0.5)).sum())
            cv2.putText(pic, f"{name}: {n} patches", (6, 18 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        GROUP_COLOURS[i % len(GROUP_COLOURS)], 1, cv2.LINE_AA)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
    return out_png


def draw_flow_comparison(rows: list[dict], *, upscale: int = 2, gain: float = 1.0, title: str | None = None
                         ) -> np.ndarray:
    """Label vs predicted flow side by side (the paper's teaser, right): one row per frame, per interval a
    [label | predicted] pair over that interval's source frame t-rho, both drawn on the label's valid patches.

    rows: [{"frame": global index, "panels": [{"rho", "image" (224, 224, 3) uint8, "label" (16, 16, 2),
    "pred" (16, 16, 2), "mask" (16, 16)}, ...]}, ...], every row with the same intervals. -> (H, W, 3) uint8."""
    import cv2

    if not rows or not rows[0]["panels"]:
        raise ValueError("draw_flow_comparison: no rows (no evaluated frame had a valid patch)")
    rhos = [p["rho"] for p in rows[0]["panels"]]
    side = POLICY_IMAGE_SIZE * upscale
    grid = []
    for row in rows:
        if [p["rho"] for p in row["panels"]] != rhos:
            raise ValueError(f"draw_flow_comparison: frame {row['frame']} has intervals "
                             f"{[p['rho'] for p in row['panels']]}, the first row {rhos}")
        tiles = []
        for p in row["panels"]:
            for name, flow, colour in (("label", p["label"], (255, 40, 40)), ("predicted", p["pred"], (40, 230, 40))):
                tile = draw_flow_field(p["image"], np.asarray(flow), np.asarray(p["mask"]), upscale=upscale,
                                       gain=gain, colour=colour)
                cv2.putText(tile, f"frame {row['frame']}, t-{p['rho']} -> t, {name}", (6, 18),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
                tiles.append(tile)
        grid.append(np.concatenate(tiles, axis=1))  # (side, 2 * len(rhos) * side, 3)
    pic = np.concatenate(grid, axis=0)  # (rows * side, ..., 3)
    if title:
        band = np.zeros((28, pic.shape[1], 3), dtype=np.uint8)
        cv2.putText(band, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        pic = np.concatenate([band, pic], axis=0)
    return pic


def write_flow_comparison(rows: list[dict], out_png, **kwargs) -> Path:
    """draw_flow_comparison written as a PNG (lerobot-temporalflow-diagnose's flow_fields.png)."""
    import cv2

    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), cv2.cvtColor(draw_flow_comparison(rows, **kwargs), cv2.COLOR_RGB2BGR))
    return out_png
