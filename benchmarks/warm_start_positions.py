"""Warm start under the two RoPE layouts of the temporal block (issue 16): does temporalflow, initialised from a
trained pi0.5 checkpoint, start where pi0.5 is?

At step 0 the temporal parameters are fresh, so any gap to pi0.5's own held-out action loss comes from what the
appended tokens do to the action expert. Two layouts are compared on the same checkpoint, held-out frames, noise
and flow-matching times (so101_runs.offline_action_loss seeds both alike):

  prompt-independent (current)  P_std and actions at pi0.5's positions; V15, V8, q8, q15 at
                                std_prefix_len + slot (TemporalFlowPytorch.position_ids)
  appended (before issue 16)    every token at cumsum(pad) - 1 over [P_std; V15; V8; q8; q15; actions]: the actions
                                shift by the 514 appended tokens, so the warm-started expert sees P_std at relative
                                offsets it was never trained with

Needs a tiny pi0.5 checkpoint trained on SO-101 data (`--policy.type=temporalflow --policy.history_mode=none`, as the
SO-101 experiment's pi0.5 row) and a held-out SO-101 dataset. Without them, `--record` makes both here (record,
then lerobot-train 300 steps: ~10 min on 2 CPU cores).

  python benchmarks/warm_start_positions.py --pi05 CKPT --train-root TRAIN --heldout-root HELDOUT
  python benchmarks/warm_start_positions.py --record --out outputs/warm_start
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import tempfile
from pathlib import Path

import torch


def appended_position_ids(self, std_pad_masks, temporal_slots, suffix_len=0):
    """The layout before issue 16, as TemporalFlowPytorch.forward computed it: cumsum(pad) - 1 over the whole
    sequence (the appended tokens are all real, so they follow P_std's real tokens and push the actions back)."""
    bsize = std_pad_masks.shape[0]
    std = torch.cumsum(std_pad_masks, dim=1) - 1
    real = std_pad_masks.sum(dim=1, keepdim=True)
    temporal = real + torch.arange(len(temporal_slots), device=std.device)[None].expand(bsize, -1)
    actions = real + len(temporal_slots) + torch.arange(suffix_len, device=std.device)[None]
    return torch.cat([std, temporal, actions], dim=1)


@contextlib.contextmanager
def appended_positions():
    from lerobot_temporalflow.temporal_model import TemporalFlowPytorch

    current = TemporalFlowPytorch.position_ids
    TemporalFlowPytorch.position_ids = appended_position_ids
    try:
        yield
    finally:
        TemporalFlowPytorch.position_ids = current


def warm_started_checkpoint(pi05_ckpt: Path, train_root: Path, out: Path) -> Path:
    """A step-0 temporalflow (queries) checkpoint warm-started from ``pi05_ckpt`` with init_from_pi05, written the way
    lerobot-train writes one (config, weights, both processors from the training set's stats)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow import TemporalFlowPolicy, make_temporalflow_pre_post_processors
    from lerobot_temporalflow.video_backend import choose_video_backend

    cfg = PreTrainedConfig.from_pretrained(str(pi05_ckpt))
    if cfg.type != "temporalflow" or cfg.history_mode != "none":
        raise ValueError(f"{pi05_ckpt}: expected a temporalflow history_mode=none (pi0.5) checkpoint, got "
                         f"type={cfg.type!r} history_mode={getattr(cfg, 'history_mode', None)!r}")
    cfg.history_mode, cfg.init_from_pi05, cfg.flow_loss_weight = "queries", str(pi05_ckpt), 0.0
    cfg.pretrained_path = None
    meta = LeRobotDataset(f"local/{train_root.name}", root=train_root, video_backend=choose_video_backend()).meta
    torch.manual_seed(0)
    policy = TemporalFlowPolicy(cfg, dataset_meta=meta)
    pre, post = make_temporalflow_pre_post_processors(cfg, dataset_stats=meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(out)
    policy.close()
    return out


def record_and_train(out: Path) -> tuple[Path, Path, Path]:
    from lerobot_temporalflow.sim.so101 import record_so101_dataset
    from lerobot_temporalflow.experiments.so101_runs import train

    train_root, heldout_root = out / "so101_train", out / "so101_heldout"
    if not train_root.exists():
        record_so101_dataset(train_root, 24, seed=0)
    if not heldout_root.exists():
        record_so101_dataset(heldout_root, 6, seed=10_000)
    run = out / "pi05"
    ckpt = run / "checkpoints" / "last" / "pretrained_model"
    if not (ckpt / "model.safetensors").is_file():
        shutil.rmtree(run, ignore_errors=True)
        train(train_root, run, history_mode="none", steps=300, batch_size=8, seed=0, lr=5e-4)
    return ckpt, train_root, heldout_root


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pi05", type=Path, help="tiny pi0.5 checkpoint dir (pretrained_model)")
    p.add_argument("--train-root", type=Path, help="the dataset it was trained on (normalisation stats)")
    p.add_argument("--heldout-root", type=Path, help="held-out SO-101 episodes")
    p.add_argument("--record", action="store_true", help="record the datasets and train pi0.5 here first")
    p.add_argument("--out", type=Path, default=Path("outputs/warm_start"))
    p.add_argument("--max-frames", type=int, default=256)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    from lerobot_temporalflow.experiments.so101_runs import offline_action_loss

    if args.record:
        args.pi05, args.train_root, args.heldout_root = record_and_train(args.out)
    if not (args.pi05 and args.train_root and args.heldout_root):
        p.error("give --pi05, --train-root and --heldout-root, or --record")
    pi05 = offline_action_loss(args.pi05, args.heldout_root, max_frames=args.max_frames)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = warm_started_checkpoint(args.pi05, args.train_root.resolve(), Path(tmp) / "pretrained_model")
        current = offline_action_loss(ckpt, args.heldout_root, max_frames=args.max_frames)
        with appended_positions():
            appended = offline_action_loss(ckpt, args.heldout_root, max_frames=args.max_frames)
    print(f"\nheld-out action loss at step 0, {args.max_frames} frames of {args.heldout_root}, from {args.pi05}")
    print(f"  pi0.5 itself                              {pi05:.5f}")
    print(f"  temporalflow, prompt-independent (now)    {current:.5f}   ratio to pi0.5 {current / pi05:.3f}")
    print(f"  temporalflow, appended (before issue 16)  {appended:.5f}   ratio to pi0.5 {appended / pi05:.3f}")


if __name__ == "__main__":
    main()
