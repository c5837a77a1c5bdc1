"""A trained checkpoint of the SO-101 sweep experiment on its held-out recording: the measure a row-seed's result
holds (the flow-matching loss and a sampled chunk's error on every frame, next to the exact single-frame bounds of
so101_sweep_analysis at the same noise and time draws) and the picture of one ambiguous moment.

The runner runs ``measure`` in a process of its own (``so101_sweep_runner measure``), one per checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


# ------------------------------------------------------------------------------------------------ measure
NOISE_DRAWS = 4  # flow-matching draws (noise, time) per held-out frame: the per-frame loss is their mean


def measure(checkpoint: Path, heldout: Path, train: Path | None = None, draws: int = NOISE_DRAWS,
            batch_size: int = 8) -> dict:
    """Held-out flow-matching loss (``draws`` noise/time draws per frame, the same for every model) and sampled chunk
    error of a checkpoint on every held-out frame, next to the single-frame bounds in the same normalized units:
    the loss of the Bayes-optimal single-frame velocity at the same draws, and the error of that velocity's own
    Euler sampler from the same noise (so101_sweep_analysis.flow_matching_bound / sampler_error). The bounds are
    taken over the scored frames (after the pre-roll: full history for every member of a twin group). Splits:
    ``primary`` (ambiguous and scored), ``other`` (scored, not ambiguous), ``pre_roll`` (padded history; no
    bound)."""
    import torch
    from lerobot.utils.constants import ACTION

    from lerobot_temporalflow.diagnostics import evaluate_batch, load, matched_noise_time
    from lerobot_temporalflow.experiments import so101_sweep_analysis as analysis

    policy, pre, ds, _, _ = load(checkpoint, heldout)
    cfg = policy.config
    trained_flow_loss_weight = cfg.flow_loss_weight  # as trained: the result keeps it
    policy.config.flow_loss_weight = 0.0  # the action term only (evaluate_batch); no label is read
    frames = ds.hf_dataset.with_format("numpy")
    flags = np.asarray(frames["labels.ambiguous"]).reshape(-1).astype(bool)
    scored = np.asarray(frames["labels.scored"]).reshape(-1).astype(bool)
    episodes = np.asarray(frames["episode_index"]).reshape(-1)
    shape = (cfg.chunk_size, cfg.max_action_dim)
    a_dim = cfg.output_features[ACTION].shape[0]
    fm = np.zeros((draws, len(ds)))
    err, targets, valids, noises, times = [], [], [], [[] for _ in range(draws)], [[] for _ in range(draws)]
    with torch.no_grad():
        for s in range(0, len(ds), batch_size):
            idx = list(range(s, min(len(ds), s + batch_size)))
            batch = pre(torch.utils.data.default_collate([ds[i] for i in idx]))
            for d in range(draws):  # draw d of frame i: seeded by (d, i), the same for every model
                noise, t = matched_noise_time(policy.model, idx, d, shape, "cpu")
                fm[d, idx] = evaluate_batch(policy, batch, noise, t)[0].numpy()
                noises[d].append(noise[:, :, :a_dim].numpy())
                times[d].append(t.numpy())
                if d == 0:  # one sampled chunk per frame, from draw 0's noise
                    pred = policy.predict_action_chunk(batch, noise=noise)[:, :, :a_dim]  # (B, chunk, A), normalized
            target = batch[ACTION][:, :, :a_dim]
            valid = (~batch["action_is_pad"]).float()[..., None].expand_as(target)  # (B, chunk) -> (B, chunk, A)
            err += (((pred - target) ** 2 * valid).flatten(1).sum(1) / valid.flatten(1).sum(1)).tolist()
            targets.append(target.numpy())
            valids.append((~batch["action_is_pad"]).numpy())
    err = np.asarray(err)
    targets, valids = np.concatenate(targets), np.concatenate(valids)
    noises, times = [np.concatenate(n) for n in noises], [np.concatenate(t) for t in times]
    # The bounds, in the units of the policy's loss (its normalized actions, as the batch carries them)
    recording = analysis.load_frames(heldout, cfg.chunk_size)  # read once: the groups and the proof
    if not np.array_equal(recording["scored"], scored) or not np.array_equal(recording["episode"], episodes):
        raise ValueError(f"{heldout}: the recording read back differs from the policy's dataset view")
    groups = analysis.twin_groups(recording["keys"], scored)
    fm_bound = np.mean([analysis.flow_matching_bound(targets, noises[d], times[d], valids, groups)
                        for d in range(draws)], axis=0)
    sampler = analysis.sampler_error(targets, noises[0], valids, groups, cfg.num_inference_steps)
    mse_bound = analysis.within_group_error(targets, valids, groups)
    proof = analysis.single_frame_bound(heldout, train, chunk_size=cfg.chunk_size, frames=recording) \
        if train else None
    loss = fm.mean(0)

    def split(mask, with_bound=True):
        out = {"flow_matching_loss": float(loss[mask].mean()), "sampled_error": float(err[mask].mean()),
               "frames": int(mask.sum())}
        if with_bound:
            out.update(flow_matching_bound=float(fm_bound[mask].mean()),
                       mse_bound=float(np.nan_to_num(mse_bound[mask]).mean()),
                       sampler_error_bound=float(np.nan_to_num(sampler[mask]).mean()))
        return out

    primary = flags & scored
    return {"primary": split(primary), "other": split(~flags & scored), "pre_roll": split(~scored, False),
            "noise_draws": draws, "radians": proof, "history_mode": cfg.history_mode,
            "flow_loss_weight": trained_flow_loss_weight, "tokenizer_max_length": cfg.tokenizer_max_length,
            "per_frame": {"flow_matching_loss": loss.tolist(), "flow_matching_bound": fm_bound.tolist(),
                          "sampled_error": err.tolist(), "sampler_error_bound": np.nan_to_num(sampler).tolist(),
                          "ambiguous": flags.tolist(), "scored": scored.tolist(), "episode": episodes.tolist()}}


# ------------------------------------------------------------------------------------------------ picture
def picture(root: Path, out_png: Path, rows=("pi05", "queries_l1"), seed: int = 0, pose: int = 10) -> Path:
    """One ambiguous moment of the held-out set: the twin frames at pose index ``pose`` going right and going left
    (same image, same state), their t-15 / t-8 history, the queries model's predicted 8-step flow on t-8, and both
    models' pan chunks (normalized) against the recorded one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    from lerobot.utils.constants import ACTION

    from lerobot_temporalflow.diagnostics import evaluate_batch, load, matched_noise_time
    from lerobot_temporalflow.flow.policy_plane import ImageTransform, transform_image
    from lerobot_temporalflow.sim import so101_sweep
    from lerobot_temporalflow.viz.flow_field import draw_flow_field

    heldout = root / "data" / "heldout"
    models = {row: load(root / "runs" / row / f"seed{seed}" / "train" / "checkpoints" / "last" / "pretrained_model",
                        heldout) for row in rows}
    hist_row = next(r for r in rows if models[r][0].config.uses_history)
    policy_h, _, ds_h, _, _ = models[hist_row]  # ds_h's items carry the labels (the training join)
    cam = policy_h.config.history_camera
    hf = ds_h.hf_dataset.with_format("numpy")
    episode = np.asarray(hf["episode_index"]).reshape(-1)
    frame = np.asarray(hf["frame_index"]).reshape(-1)
    k = np.asarray(hf["labels.pose_index"]).reshape(-1)
    direction = np.asarray(hf["labels.direction"]).reshape(-1)
    ok = (episode == episode[0]) & (k == pose) & (frame >= so101_sweep.PRE_ROLL_FRAMES)  # scored: full history
    twins = [int(np.flatnonzero(ok & (direction == d))[0]) for d in (1, -1)]

    def plane(img):  # (C, H, W) in [0, 1] -> (224, 224, 3) uint8 on the policy plane
        p = transform_image(img[None].float(), ImageTransform(()))[0]
        return (p.clamp(0, 1) * 255).to(torch.uint8).permute(1, 2, 0).numpy()

    fig, axes = plt.subplots(2, 4, figsize=(16, 8))
    for r, i in enumerate(twins):
        chunks = {}
        noise, time = matched_noise_time(policy_h.model, [i], seed, (policy_h.config.chunk_size,
                                                                     policy_h.config.max_action_dim), "cpu")
        for row, (policy, pre, ds, _, _) in models.items():
            batch = pre(torch.utils.data.default_collate([ds[i]]))
            with torch.no_grad():
                chunks[row] = policy.predict_action_chunk(batch, noise=noise)[0, :, 0].numpy()
                if row == hist_row:
                    _, flows, history = evaluate_batch(policy, batch, noise, time)
                    _, valid = policy.flow_target(batch, 8, history)  # (1, 256) label mask
                    truth = batch[ACTION][0, :, 0].numpy()
        raw = ds_h[i][cam]  # (3, C, H, W): t-15, t-8, t
        axes[r, 0].imshow(plane(raw[0]))
        axes[r, 0].set_title(f"frame {frame[i]}: t-15")
        flow8 = flows[8][0].reshape(16, 16, 2).numpy()  # (256, 2) -> (16, 16, 2)
        mask = valid[0].reshape(16, 16).numpy()  # (256,) -> (16, 16): the robot's patches
        axes[r, 1].imshow(draw_flow_field(plane(raw[1]), flow8, mask, upscale=1, gain=2.0))
        axes[r, 1].set_title(f"t-8, {hist_row} predicted flow t-8 -> t (x2)")
        axes[r, 2].imshow(plane(raw[2]))
        axes[r, 2].set_title(f"t (going {'right' if direction[i] > 0 else 'left'}, pose {pose})")
        ax = axes[r, 3]
        ax.plot(truth, "k-", lw=2, label="recorded")
        for row, c in chunks.items():
            ax.plot(c, "--" if row == hist_row else ":", lw=2, label=row)
        ax.set_xlabel("chunk step")
        ax.set_ylabel("shoulder pan (normalized)")
        ax.legend()
        for a in axes[r, :3]:
            a.axis("off")
    same = np.array_equal(np.asarray(ds_h[twins[0]][cam][2]), np.asarray(ds_h[twins[1]][cam][2]))
    fig.suptitle(f"Held-out twins: current frames {'identical' if same else 'DIFFERENT'}, same state; "
                 f"seed {seed} models")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=80)
    return out_png
