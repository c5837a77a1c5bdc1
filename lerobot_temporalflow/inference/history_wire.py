"""The history a chunk request carries when the policy runs in another process (remote deployment).

LeRobot 0.7's chunk runners (``lerobot-policy-server``'s ``PolicyRunner``, local RTC) see one observation per
chunk, so a server-side history cache would miss every tick in between. Instead the robot side keeps the history
(it sees every control tick) and each request carries, next to the current observation, the history camera's
frame at t-rho for every history offset rho (t-15 and t-8 for the paper's) as more RGB features, plus one bool
feature marking frames before the episode start (as LeRobotDataset's ``_is_pad``). The observation is then self-contained: the chunk depends on nothing the
server remembers, so repeated, idle or lost requests cannot corrupt the history.

    <camera>.history.15, <camera>.history.8   (H, W, 3) uint8, the camera's own shape (one per offset)
    <camera>.history_is_pad                   (H,) bool, one per offset, prefix order (long offset first)
"""

from dataclasses import replace

import torch

HISTORY_SEMANTICS = "temporalflow/history-frame"  # FeatureSpec.semantics of the history features
PAD_SEMANTICS = "temporalflow/history-is-pad"


def source_step(t: int, rho: int) -> tuple[int, bool]:
    """Frame step read for offset rho at step t, and whether it is padding (before the episode start): LeRobotDataset
    clamps t - rho to the episode's first frame and flags it ``_is_pad``. The one rule the robot-side history
    (remote_client) and the policy's history cache both follow."""
    return (t - rho, False) if t - rho >= 0 else (0, True)


def history_frame_key(camera: str, rho: int) -> str:
    return f"{camera}.history.{rho}"


def history_pad_key(camera: str) -> str:
    return f"{camera}.history_is_pad"


def history_feature_names(camera: str, offsets: tuple[int, ...]) -> list[str]:
    """Wire names of the history features, frames in prefix order then the pad flags."""
    return [history_frame_key(camera, rho) for rho in offsets] + [history_pad_key(camera)]


def history_feature_specs(camera_spec, offsets: tuple[int, ...]) -> list:
    """FeatureSpecs (lerobot.utils.feature_spec) of the history features for a camera's own RGB spec."""
    from lerobot.utils.feature_spec import FeatureSpec

    if camera_spec.kind != "rgb":
        raise ValueError(f"history camera {camera_spec.name!r}: expected an rgb feature, got kind={camera_spec.kind!r}")
    frames = [replace(camera_spec, name=history_frame_key(camera_spec.name, rho), semantics=HISTORY_SEMANTICS)
              for rho in offsets]
    pad = FeatureSpec(history_pad_key(camera_spec.name), (len(offsets),), "bool", semantics=PAD_SEMANTICS)
    return [*frames, pad]


def as_time_axis(batch: dict, camera: str, offsets: tuple[int, ...]) -> dict:
    """A request's history features -> the one history format the policy reads, training's: the camera as a time axis
    (B, H+1, C, H', W') at t-rho..., t (prefix order, then the current frame) and ``<camera>_is_pad`` (B, H+1), as
    LeRobotDataset writes them for delta timestamps. A batch without history features is returned as it is."""
    wire = history_feature_names(camera, offsets)
    if not any(key in batch for key in wire):
        return batch
    missing = [key for key in wire if key not in batch]
    if missing:
        raise KeyError(f"history features {missing} missing from the batch (a remote request carries {wire})")
    current = batch[camera]
    if current.dim() != 4:
        raise ValueError(f"{camera}: a request with history features carries one (B, C, H, W) current frame, got "
                         f"{tuple(current.shape)}")
    frames = torch.stack([batch[history_frame_key(camera, rho)] for rho in offsets] + [current], dim=1)
    is_pad = batch[history_pad_key(camera)].bool().reshape(current.shape[0], len(offsets))  # (B, H)
    is_pad = torch.cat([is_pad, is_pad.new_zeros(current.shape[0], 1)], dim=1)  # the current frame is real
    return {**{k: v for k, v in batch.items() if k not in wire}, camera: frames, f"{camera}_is_pad": is_pad}
