"""lerobot-temporalflow-diagnose: does a checkpoint's temporal pathway carry history? (paper §IV, Fig. 2 and the
history-order figure, "matched windows and diffusion noise").

    lerobot-temporalflow-diagnose --checkpoint outputs/run/checkpoints/last/pretrained_model \\
        --dataset-root data/so101_heldout --out outputs/diagnose/run

On a (held-out) labelled dataset, for the same frames and the same flow-matching noise and time per frame:
- history perturbations: the action flow-matching loss with the correct history, with the history removed (every
  past frame replaced by the current frame and marked padded, exactly what an episode's first frame gets: LeRobot
  clamps to that frame and sets ``_is_pad``), swapped (the past frames in reverse order: t-15 <-> t-8), and taken
  from another episode at the same phase; mean +- 95 % interval and the paired relative change against correct;
- flow quality: end-point error of D8/D15 against the labels on valid patches, in pixels of the 224 policy plane,
  next to the zero-flow and mean-flow baselines (on a dataset without labels for the checkpoint's queries: one line
  saying the section was skipped and why, and "flow": {"skipped": why} in diagnostics.json);
- a PNG of predicted vs label flow fields on sampled frames (viz.flow_field.draw_flow_comparison).
Prints a table, writes diagnostics.json and flow_fields.png. Errors end with one line on stderr and exit status 2.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import Tensor  # noqa: E402

from .constants import FLOW_GRID, POLICY_IMAGE_SIZE  # noqa: E402

CONDITIONS = ("correct", "removed", "swapped", "other_episode")
Z95 = 1.959964


# ------------------------------------------------------------------------------------------------ statistics
def mean_ci(values) -> dict:
    """Mean and its normal-approximation 95 % half-width over samples."""
    v = np.asarray(values, dtype=np.float64)
    half = Z95 * v.std(ddof=1) / math.sqrt(len(v)) if len(v) > 1 else float("nan")
    return {"mean": float(v.mean()), "ci95": float(half), "n": int(len(v))}


def paired_relative_change(values, reference) -> dict:
    """(mean(values) - mean(reference)) / mean(reference) with the 95 % half-width of the paired differences (the
    conditions share frames, noise and time, so the per-frame difference is the right unit)."""
    v, r = np.asarray(values, np.float64), np.asarray(reference, np.float64)
    d = mean_ci(v - r)
    base = r.mean()
    return {"rel": float(d["mean"] / base), "ci95": float(d["ci95"] / abs(base))}


def flow_epe(pred: Tensor, target: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Per-sample mean end-point error over valid patches, in pixels of the 224 policy plane.

    pred, target (B, N, 2) in the label unit (normalised by 224); mask (B, N) in {0, 1}. Returns (epe (B,), number of
    valid patches (B,)); a sample without a valid patch has epe NaN (it says nothing about flow)."""
    err = torch.linalg.vector_norm(pred.float() - target.float(), dim=-1) * POLICY_IMAGE_SIZE  # (B, N) pixels
    m = mask.float()
    n = m.sum(-1)
    epe = (err * m).sum(-1) / n
    return torch.where(n > 0, epe, torch.full_like(epe, float("nan"))), n


# ------------------------------------------------------------------------------------------------ conditions
def history_keys(batch: dict, camera_keys) -> list[str]:
    """Cameras that carry past frames in this batch: a (B, T, C, H, W) time axis, the current frame last (the
    history camera for our modes, every camera for MEM)."""
    return [k for k in camera_keys if k in batch and isinstance(batch[k], Tensor) and batch[k].ndim == 5]


def perturb_history(batch: dict, condition: str, keys: list[str], partner: dict | None = None) -> dict:
    """A copy of a raw collated batch whose past frames (all but the last along the time axis) follow `condition`.

    removed: the current frame in every past slot, marked padded (an episode's first frame as LeRobot builds it);
    swapped: the past frames in reverse order (t-15 <-> t-8), their pad flags with them;
    other_episode: the past frames (and pad flags) of `partner`, a batch of other episodes' frames at the same
    phase. The current frame, state, language and actions are untouched."""
    if condition == "correct":
        return batch
    out = dict(batch)
    for key in keys:
        frames = batch[key]  # (B, T, C, H, W)
        pad = batch.get(f"{key}_is_pad")
        pad = torch.zeros(frames.shape[:2], dtype=torch.bool) if pad is None else pad.bool()  # (B, T)
        past, past_pad = frames[:, :-1], pad[:, :-1]
        if condition == "removed":
            past = frames[:, -1:].expand_as(past)
            past_pad = torch.ones_like(past_pad)
        elif condition == "swapped":
            if past.shape[1] < 2:
                raise ValueError(f"{key}: 'swapped' needs at least two past frames, the batch has {past.shape[1]}")
            past, past_pad = past.flip(1), past_pad.flip(1)
        elif condition == "other_episode":
            if partner is None:
                raise ValueError("'other_episode' needs a partner batch (frames of other episodes)")
            past = partner[key][:, :-1]
            partner_pad = partner.get(f"{key}_is_pad")
            past_pad = torch.zeros_like(past_pad) if partner_pad is None else partner_pad[:, :-1].bool()
        else:
            raise ValueError(f"condition={condition!r}: expected one of {CONDITIONS}")
        out[key] = torch.cat([past, frames[:, -1:]], dim=1)
        out[f"{key}_is_pad"] = torch.cat([past_pad, pad[:, -1:]], dim=1)
    return out


def conditions_for(config) -> tuple[str, ...]:
    """The perturbations a history mode admits: none (pi0.5) has no history; one past frame cannot be swapped."""
    if config.uses_history:
        n_past = len(config.history_frame_offsets)
    elif config.uses_memory:
        n_past = config.memory_frames - 1
    else:
        return ("correct",)
    return tuple(c for c in CONDITIONS if c != "swapped" or n_past >= 2)


@dataclass
class Frames:
    """The evaluated frames: positions in the dataset (ds[i]) and, per frame, another episode's frame at the same phase."""

    index: list[int]
    partner: list[int | None]


def pick_frames(ds, min_frame: int, max_frames: int) -> Frames:
    """Up to max_frames positions ds[i] spread evenly over the dataset, each with its full history (frame_index >= the
    longest offset, so 'removed' really removes something); the partner of a frame of episode e is the frame at the
    same phase (frame / episode length) of the next episode, also with a full history."""
    episode = np.asarray(ds.hf_dataset["episode_index"])  # (N,) per position ds[i], episodes contiguous
    order, starts_at, counts = np.unique(episode, return_index=True, return_counts=True)
    starts = {int(e): int(s) for e, s in zip(order, starts_at, strict=True)}
    lengths = {int(e): int(n) for e, n in zip(order, counts, strict=True)}
    order = [int(e) for e in order]
    eligible = [(e, f) for e in order for f in range(min_frame, lengths[e])]
    if not eligible:
        raise ValueError(f"{ds.root}: no frame has {min_frame} frames of history (episodes {lengths})")
    pick = np.unique(np.linspace(0, len(eligible) - 1, min(max_frames, len(eligible))).round().astype(int))
    index, partner = [], []
    for i in pick:
        e, f = eligible[i]
        index.append(starts[e] + f)
        if len(order) < 2:
            partner.append(None)
            continue
        e2 = order[(order.index(e) + 1) % len(order)]
        phase = f / max(1, lengths[e] - 1)
        f2 = int(round(phase * (lengths[e2] - 1)))
        partner.append(starts[e2] + min(max(f2, min_frame), lengths[e2] - 1))
    return Frames(index, partner)


def matched_noise_time(model, indices: list[int], seed: int, shape: tuple[int, int], device) -> tuple[Tensor, Tensor]:
    """(B, chunk, A) noise and (B,) time drawn from pi05's own distributions (PI05Pytorch.sample_noise /
    sample_time), seeded by (seed, global frame index): every condition and every model sees the same draw for a
    frame."""
    noise, time = [], []
    with torch.random.fork_rng(devices=[]):
        for i in indices:
            torch.manual_seed(seed * 1_000_003 + int(i))
            noise.append(model.sample_noise((1, *shape), "cpu"))
            time.append(model.sample_time(1, "cpu"))
    return torch.cat(noise).to(device), torch.cat(time).to(device)


# ------------------------------------------------------------------------------------------------ evaluation
@torch.no_grad()
def evaluate_batch(policy, batch: dict, noise: Tensor, time: Tensor) -> tuple[Tensor, dict, object]:
    """Per-sample action flow-matching loss (B,) of a preprocessed batch at the given noise and time (the action
    term of TemporalFlowPolicy.forward, without training-time RTC's random prefix), the predicted flow {rho: (B, N,
    2)} and the History the model saw. TemporalFlowPolicy.losses computes them: the flow is decoded whatever the
    checkpoint's lambda and never scored here (the EPE below needs no Huber term, and a dataset may have no labels)."""
    terms = policy.losses(batch, noise, time, sample_rtc_prefix=False, flow_loss=False, decode_flow=True)
    return terms.action_per_sample, terms.predicted_flow, terms.history


def load(checkpoint, dataset_root, device: str = "cpu"):
    """(policy, preprocessor, dataset at the checkpoint's delta timestamps, the label sidecar its items read their
    labels from (a LabelStore) or None, and whether the dataset has flow labels for the checkpoint's queries).

    With labels, the dataset is training's: data.training_labels.join_training_labels checks them as the plugin's
    make_dataset hook does (freshness, offsets, camera) and joins them to every item."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    import lerobot_policy_temporalflow  # noqa: F401  registers the policy type

    from .data.attach import FlowLabelDataset
    from .data.label_store import read_info
    from .data.training_labels import has_flow_labels, join_training_labels
    from .dataset_hooks import training_delta_timestamps
    from .video_backend import choose_video_backend

    checkpoint, root = Path(checkpoint), Path(dataset_root).resolve()
    if not (checkpoint / "config.json").is_file():
        raise FileNotFoundError(f"--checkpoint {checkpoint}: no config.json (expected a pretrained_model directory)")
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"--dataset-root {root}: no meta/info.json (expected a LeRobotDataset root)")
    fps = read_info(root).get("fps")  # the history offsets become timestamps with it (training_delta_timestamps)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise ValueError(f"--dataset-root {root}: meta/info.json has fps={fps!r}, expected the dataset's frame rate "
                         "in Hz (a positive number, as LeRobot writes it)")
    cfg = PreTrainedConfig.from_pretrained(str(checkpoint))
    if cfg.type != "temporalflow":
        raise ValueError(f"--checkpoint {checkpoint}: policy type {cfg.type!r}, expected 'temporalflow'")
    cfg.device = device
    meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    check_dataset_features(cfg, meta, checkpoint)
    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend=choose_video_backend(),
                        delta_timestamps=training_delta_timestamps(cfg, meta))
    policy = get_policy_class(cfg.type).from_pretrained(str(checkpoint), config=cfg)
    policy.eval()
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    has_labels = has_flow_labels(meta, cfg.query_offsets)
    if has_labels:  # training's checks and join, whatever lambda the checkpoint trained with
        ds = join_training_labels(ds, cfg)
    store = ds.store if isinstance(ds, FlowLabelDataset) else None  # None for copied labels: plain columns
    return policy, pre, ds, store, has_labels


def check_dataset_features(cfg, meta, checkpoint) -> None:
    """The dataset gives the state and action the checkpoint was trained on (same keys, same sizes): another robot's
    dataset would otherwise fail inside the model with a tensor-size error."""
    from lerobot.configs.types import FeatureType

    expected = {k: ft for k, ft in {**cfg.input_features, **cfg.output_features}.items()
                if ft.type in (FeatureType.STATE, FeatureType.ACTION)}
    for key, ft in expected.items():
        got = meta.features.get(key)
        if got is None:
            raise ValueError(f"--dataset-root {meta.root}: no feature {key!r} (meta/info.json), but checkpoint "
                             f"{checkpoint} reads it with shape {tuple(ft.shape)} (config.json)")
        if tuple(got["shape"]) != tuple(ft.shape):
            raise ValueError(f"--dataset-root {meta.root}: {key!r} has shape {tuple(got['shape'])} (meta/info.json) "
                             f"but checkpoint {checkpoint} was trained with {tuple(ft.shape)} (config.json): diagnose "
                             "needs a dataset of the checkpoint's robot")


def diagnose(checkpoint, dataset_root, *, out_dir=None, max_frames: int = 128, batch_size: int = 8, seed: int = 0,
             pictures: int = 4, device: str = "cpu") -> dict:
    """Run the diagnostics (module docstring); returns what diagnostics.json holds. Without labels for the
    checkpoint's queries the flow section is {"skipped": why}."""
    from lerobot.utils.constants import ACTION

    for name, v in (("--max-frames", max_frames), ("--batch-size", batch_size)):
        if v < 1:
            raise ValueError(f"{name} {v}: must be >= 1")
    policy, pre, ds, _, has_labels = load(checkpoint, dataset_root, device)  # ds's items carry the labels
    cfg = policy.config
    offsets = cfg.history_frame_offsets if cfg.uses_history else (
        tuple(cfg.memory_stride * k for k in range(cfg.memory_frames - 1, 0, -1)) if cfg.uses_memory else ())
    frames = pick_frames(ds, max(offsets, default=0), max_frames)
    conditions = conditions_for(cfg)
    if frames.partner[0] is None:
        conditions = tuple(c for c in conditions if c != "other_episode")  # one episode: no other episode
    losses = {c: [] for c in conditions}
    epe = {rho: {"model": [], "zero": [], "n_valid": []} for rho in (cfg.query_offsets if has_labels else ())}
    label_sum = {rho: torch.zeros(2, dtype=torch.float64) for rho in epe}
    kept = {rho: [] for rho in epe}  # (pred, target, mask) for the mean-flow baseline and the pictures
    picture_rows = []
    shape = (cfg.chunk_size, cfg.max_action_dim)
    collate = torch.utils.data.default_collate
    for a in range(0, len(frames.index), batch_size):
        idx = frames.index[a: a + batch_size]
        raw = collate([ds[i] for i in idx])
        keys = history_keys(raw, ds.meta.camera_keys)
        partner = collate([ds[j] for j in frames.partner[a: a + batch_size]]) if "other_episode" in conditions else None
        noise, time = matched_noise_time(policy.model, idx, seed, shape, device)
        for c in conditions:
            batch = pre(dict(perturb_history(raw, c, keys, partner)))
            per_sample, preds, history = evaluate_batch(policy, batch, noise, time)
            losses[c] += per_sample.cpu().tolist()
            if c != "correct" or not epe:
                continue
            for rho in epe:
                target, mask = policy.flow_target(batch, rho, history)
                pred = preds[rho].float()
                e_model, n = flow_epe(pred, target, mask)
                e_zero, _ = flow_epe(torch.zeros_like(target), target, mask)
                epe[rho]["model"] += e_model.cpu().tolist()
                epe[rho]["zero"] += e_zero.cpu().tolist()
                epe[rho]["n_valid"] += n.cpu().tolist()
                label_sum[rho] += (target.double() * mask[..., None].double()).sum((0, 1)).cpu()
                kept[rho].append((pred.cpu(), target.cpu(), mask.cpu()))
            if len(picture_rows) < pictures and cfg.uses_history:
                picture_rows += _picture_rows(raw, batch, preds, kept, cfg, idx, pictures - len(picture_rows))

    report = {"checkpoint": str(checkpoint), "dataset_root": str(Path(dataset_root).resolve()),
              "history_mode": cfg.history_mode, "flow_loss_weight": cfg.flow_loss_weight, "seed": seed,
              "frames": len(frames.index), "history_offsets": list(offsets), "action_dim":
              cfg.output_features[ACTION].shape[0], "loss": {}, "flow": {}}
    for c in conditions:
        report["loss"][c] = mean_ci(losses[c])
        if c != "correct":
            report["loss"][c]["relative_change"] = paired_relative_change(losses[c], losses["correct"])
    for rho in epe:
        valid = np.asarray(epe[rho]["n_valid"]) > 0
        if not valid.any():
            report["flow"][rho] = {"valid_frames": 0}
            continue
        mean_flow = (label_sum[rho] / max(1.0, float(np.sum(epe[rho]["n_valid"])))).float()  # (2,)
        e_mean = torch.cat([flow_epe(mean_flow.expand_as(t), t, m)[0] for _, t, m in kept[rho]]).numpy()
        pick = lambda v: np.asarray(v)[valid]  # noqa: E731
        report["flow"][rho] = {
            "valid_frames": int(valid.sum()), "mean_valid_patches": float(pick(epe[rho]["n_valid"]).mean()),
            "epe_px": mean_ci(pick(epe[rho]["model"])), "zero_flow_epe_px": mean_ci(pick(epe[rho]["zero"])),
            "mean_flow_epe_px": mean_ci(e_mean[valid]), "mean_flow_px": (mean_flow * POLICY_IMAGE_SIZE).tolist(),
        }
    if cfg.query_offsets and not has_labels:
        report["flow"] = {"skipped": f"no flow labels found for the checkpoint's queries {tuple(cfg.query_offsets)} "
                                     f"at {report['dataset_root']} (neither label features nor a label sidecar)"}
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        if picture_rows:
            from .viz.flow_field import write_flow_comparison

            report["picture"] = str(write_flow_comparison(picture_rows, out_dir / "flow_fields.png",
                                                          title=f"{cfg.history_mode}, lambda={cfg.flow_loss_weight}"))
        (out_dir / "diagnostics.json").write_text(json.dumps(report, indent=1))
        report["json"] = str(out_dir / "diagnostics.json")
    return report


def _picture_rows(raw, batch, preds, kept, cfg, idx, n: int) -> list[dict]:
    """Rows for viz.flow_field.write_flow_comparison: the source frame t-rho on the policy plane with the label and
    the prediction on its valid patches, for the first n frames of this batch that have a valid patch."""
    from .flow.policy_plane import ImageTransform, transform_image

    cam = cfg.history_camera
    rows = []
    for b in range(len(idx)):
        panels = []
        for rho in cfg.query_offsets:
            pred, target, mask = (x[b] for x in kept[rho][-1])
            if mask.sum() == 0:
                break
            src = raw[cam][b, cfg.history_frame_offsets.index(rho)]  # (C, H, W) frame t-rho in [0, 1]
            plane = transform_image(src[None].float(), ImageTransform(()))[0]  # (3, 224, 224)
            plane = (plane.clamp(0, 1) * 255).to(torch.uint8).permute(1, 2, 0).numpy()  # -> (224, 224, 3)
            panels.append({"rho": rho, "image": plane,
                           "label": target.reshape(FLOW_GRID, FLOW_GRID, 2).numpy(),  # (256, 2) -> (16, 16, 2)
                           "pred": pred.reshape(FLOW_GRID, FLOW_GRID, 2).numpy(),
                           "mask": mask.reshape(FLOW_GRID, FLOW_GRID).numpy()})
        else:
            rows.append({"frame": int(idx[b]), "panels": panels})
        if len(rows) >= n:
            break
    return rows


# ------------------------------------------------------------------------------------------------ CLI
def format_report(report: dict) -> str:
    """The stdout table (also what the README quotes)."""
    lines = [f"{report['checkpoint']}: history_mode={report['history_mode']}, lambda={report['flow_loss_weight']}, "
             f"{report['frames']} frames of {report['dataset_root']} (seed {report['seed']})", "",
             "| history | action loss (mean ± 95 %) | vs correct |", "|---|---|---|"]
    for c, r in report["loss"].items():
        rel = r.get("relative_change")
        vs = "" if rel is None else f"{100 * rel['rel']:+.3f} % ± {100 * rel['ci95']:.3f}"
        lines.append(f"| {c} | {r['mean']:.4f} ± {r['ci95']:.4f} | {vs} |")
    if "skipped" in report["flow"]:
        lines += ["", f"flow section skipped: {report['flow']['skipped']}"]
    elif report["flow"]:
        lines += ["", "| interval | valid frames | EPE px (model) | zero flow | mean flow |", "|---|---|---|---|---|"]
        for rho, f in report["flow"].items():
            if not f.get("valid_frames"):
                lines.append(f"| {rho} | 0 | | | |")
                continue
            cell = lambda k: f"{f[k]['mean']:.2f} ± {f[k]['ci95']:.2f}"  # noqa: E731
            lines.append(f"| {rho} | {f['valid_frames']} | {cell('epe_px')} | {cell('zero_flow_epe_px')} | "
                         f"{cell('mean_flow_epe_px')} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lerobot-temporalflow-diagnose", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a temporalflow pretrained_model directory")
    p.add_argument("--dataset-root", required=True, help="LeRobotDataset root (held-out episodes), labelled for EPE")
    p.add_argument("--out", default=None, help="folder for diagnostics.json and flow_fields.png (default: none)")
    p.add_argument("--max-frames", type=int, default=128,
                   help="frames evaluated (>= 1), spread evenly over the dataset")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--seed", type=int, default=0, help="seeds the matched noise/time draw of every frame")
    p.add_argument("--pictures", type=int, default=4, help="frames in flow_fields.png (0: none)")
    p.add_argument("--device", default="cpu")
    return p


def main(argv=None) -> int:
    from .data.label_store import StaleLabelsError

    a = build_parser().parse_args(argv)
    try:
        report = diagnose(a.checkpoint, a.dataset_root, out_dir=a.out, max_frames=a.max_frames,
                          batch_size=a.batch_size, seed=a.seed, pictures=a.pictures, device=a.device)
    except (FileNotFoundError, ValueError, KeyError, StaleLabelsError) as e:
        print(f"lerobot-temporalflow-diagnose: {e}", file=sys.stderr)
        return 2
    print(format_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
