"""What one frame can know on the SO-101 sweep task, exactly, and how the closed-loop chunks are read.

    python -m lerobot_temporalflow.experiments.so101_sweep_analysis bound --root DIR [--train-root DIR]

On the sweep (lerobot_temporalflow/sim/so101_sweep.py) most scored frames have a twin: the same image and state, byte
for byte, whose action chunk goes the other way. Grouping the scored frames of a recording by those bytes
(observation_key, twin_groups) proves, from the data alone, what no policy that sees one frame can go below:

- ``within_group_error``: the squared chunk error of the best point prediction of a group (its members' mean, each
  step weighted as pi0.5's loss weighs it): no single-frame policy's expected squared chunk error is lower;
- ``flow_matching_bound``: pi0.5's flow-matching loss of the Bayes-optimal single-frame velocity (bayes_velocity) at
  given noise and time draws: on average over the draws no single-frame policy's loss is lower;
- ``sampler_error``: the chunk error of that velocity's own sampler (bayes_sample, LeRobot's Euler loop), measured by
  running it, not by a formula.

``single_frame_bound`` (the ``bound`` command) reads a recording back as LeRobot builds its chunks (load_frames) and
cross-checks the bound with phase_policy_error: a policy fitted on the pose index alone (what one frame shows)
reaches it, one that also knows the direction of motion reaches zero, so the direction is all a frame is missing.

Closed loop: ``replan_directions`` reads the rollouts SO101SweepEnv logs (``--env.rollout_log``) at each replan:
whether the chunk went the way the task needs next, how precisely it followed the demonstration, where it turned;
``single_frame_oracle_success`` is the ceiling of any single-frame policy there, the Bayes single-frame sampler
acting through LeRobot's own eval loop.

The simulator writes what is read here and imports nothing from it (experiments/__init__.py).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from lerobot_temporalflow.sim.so101_env import JOINT_NAMES
from lerobot_temporalflow.sim.so101_sweep import (
    CAMERA_KEY,
    EPISODE_LENGTH,
    PAN_END,
    STROKE_FRAMES,
    SO101SweepEnvConfig,
    end_tolerance,
    pan_profile,
    scripted_joints,
)


# ----------------------------------------------------------------------------------------------- the bound
def observation_key(images: np.ndarray | list[np.ndarray], state: np.ndarray) -> bytes:
    """Exact identity of what a single-frame policy sees: its camera images (one, or a list in the dataset's camera
    order) and the state, byte for byte."""
    images = [images] if isinstance(images, np.ndarray) else list(images)
    return hashlib.sha1(b"".join(np.ascontiguousarray(im).tobytes() for im in images)
                        + np.ascontiguousarray(state).tobytes()).digest()


def twin_groups(keys: list[bytes], include: np.ndarray | None = None) -> list[np.ndarray]:
    """Indices of the frames that share an observation key, for every key held by two frames or more; with
    ``include`` (N,) bool, among those frames only (the scored ones: the distribution a bound is taken over)."""
    groups: dict[bytes, list[int]] = {}
    for i, k in enumerate(keys):
        if include is None or include[i]:
            groups.setdefault(k, []).append(i)
    return [np.asarray(g) for g in groups.values() if len(g) > 1]


def _member_weights(valid: np.ndarray, n_dims: int) -> np.ndarray:
    """(G, chunk) weight of each member's chunk step in the sum of the members' losses: pi0.5 averages a frame's
    squared error over its own valid elements (lerobot.policies.pi05.modeling_pi05._reduce_training_rtc_loss), so a
    step counts valid / (n_valid * A); a padded step (past the episode's end) counts 0."""
    v = valid.astype(np.float64)
    return v / np.maximum(v.sum(1, keepdims=True) * n_dims, 1)


def within_group_error(targets: np.ndarray, valid: np.ndarray, groups: list[np.ndarray]) -> np.ndarray:
    """Per frame of each group: the squared error of the best point prediction for the group, per valid element
    (what no function of the shared observation can go below). The minimiser of the group's summed per-frame errors
    is, per step, the mean of the members' targets weighted by _member_weights, so members whose chunk is padded at a
    step do not pull it. targets (N, chunk, A), valid (N, chunk); returns (N,) with NaN for frames in no group."""
    out = np.full(len(targets), np.nan)
    for g in groups:
        a = targets[g].astype(np.float64)  # (G, chunk, A)
        w = _member_weights(valid[g], a.shape[-1])  # (G, chunk)
        mean = (w[..., None] * a).sum(0) / np.maximum(w.sum(0), 1e-300)[:, None]  # (chunk, A)
        out[g] = (w[..., None] * (a - mean) ** 2).reshape(len(g), -1).sum(1)
    return out


def bayes_velocity(x: np.ndarray, t: float, members: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The Bayes-optimal single-frame velocity E[u | x, t, group] under pi0.5's flow-matching loss
    (lerobot.policies.common.flow_matching, NOISE_AT_ONE: x = t eps + (1 - t) a, u = eps - a, eps ~ N(0, I)).

    The posterior over the group's members uses the whole noisy chunk (the model sees all of x, padded steps too);
    the velocity at each step is the posterior mean of u_j weighted by _member_weights, because only the member's
    valid steps enter its loss. x (chunk, A), members (G, chunk, A), valid (G, chunk); returns (chunk, A)."""
    eps = (x[None] - (1 - t) * members) / t  # (G, chunk, A): the noise each member would need
    log_p = -0.5 * (eps ** 2).reshape(len(members), -1).sum(1)
    p = np.exp(log_p - log_p.max())
    w = p[:, None] * _member_weights(valid, members.shape[-1])  # (G, chunk)
    u = eps - members
    weighted = (w[..., None] * u).sum(0) / np.maximum(w.sum(0), 1e-300)[:, None]
    plain = np.tensordot(p / p.sum(), u, axes=1)  # a step no member counts: the unweighted posterior mean
    return np.where((w.sum(0) > 0)[:, None], weighted, plain)


def flow_matching_loss(u: np.ndarray, v: np.ndarray, valid: np.ndarray) -> float:
    """pi0.5's per-frame loss: the mean of (u - v)^2 over the frame's valid steps and every action dimension.
    u, v (chunk, A), valid (chunk,)."""
    return float(_chunk_error(u[None], v[None], valid[None])[0])


def flow_matching_bound(targets: np.ndarray, noise: np.ndarray, time: np.ndarray, valid: np.ndarray,
                        groups: list[np.ndarray]) -> np.ndarray:
    """Per frame: the flow-matching loss of the Bayes-optimal single-frame velocity (bayes_velocity) at that frame's
    noise and time. A policy that sees only the frame cannot tell the members of its twin group apart; on average
    over the draws no single-frame policy's loss goes below this. It is 0 for a frame in no group (its velocity is
    determined). targets (N, chunk, A) in the policy's normalized units, noise (N, chunk, A) and time (N,) the draws
    the models are evaluated with, valid (N, chunk)."""
    out = np.zeros(len(targets))
    for g in groups:
        a = targets[g].astype(np.float64)  # (G, chunk, A)
        for m, i in enumerate(g):
            t = float(time[i])
            x = t * noise[i] + (1 - t) * a[m]
            out[i] = flow_matching_loss(noise[i] - a[m], bayes_velocity(x, t, a, valid[g]), valid[i])
    return out


def bayes_sample(noise: np.ndarray, members: np.ndarray, valid: np.ndarray, num_steps: int) -> np.ndarray:
    """The chunk the perfect single-frame policy samples from ``noise`` (chunk, A): LeRobot's own Euler integration
    (lerobot.policies.common.flow_matching.euler_integrate, pi0.5's schedule) of bayes_velocity."""
    import torch
    from lerobot.policies.common.flow_matching import euler_integrate

    def velocity(x_t, time):  # (1, chunk, A), (1,)
        v = bayes_velocity(x_t[0].double().numpy(), float(time[0]), members, valid)
        return torch.from_numpy(v).to(x_t.dtype)[None]

    return euler_integrate(velocity, torch.from_numpy(np.asarray(noise, np.float64))[None], num_steps)[0].numpy()


def sampler_error(targets: np.ndarray, noise: np.ndarray, valid: np.ndarray, groups: list[np.ndarray],
                  num_steps: int) -> np.ndarray:
    """Per frame of each group: the squared error (per valid element) of bayes_sample from the frame's own noise
    against its recorded chunk: what a perfect single-frame sampler reaches with ``num_steps`` Euler steps, measured
    by running it. NaN for frames in no group."""
    out = np.full(len(targets), np.nan)
    for g in groups:
        a = targets[g].astype(np.float64)
        for m, i in enumerate(g):
            out[i] = flow_matching_loss(bayes_sample(noise[i], a, valid[g], num_steps), a[m], valid[i])
    return out


OBSERVATION_KEYS = "meta/so101_sweep_observation_keys.json"  # observation_keys' cache, next to the recording


def observation_keys(root, ds=None) -> list[bytes]:
    """observation_key of every frame of the recording at ``root`` as LeRobot decodes it (``ds``: that
    LeRobotDataset, if open). Decoding every video frame is most of the cost of reading a recording back, so the keys
    are kept in OBSERVATION_KEYS (written whole, by rename) and reused while the video backend and the frame count
    match; a recording written again replaces its whole folder (record_sweep_dataset), cache included."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.video_backend import choose_video_backend

    root = Path(root).resolve()
    backend = choose_video_backend()
    cache = root / OBSERVATION_KEYS
    ds = ds or LeRobotDataset(f"local/{root.name}", root=root, video_backend=backend, return_uint8=True)
    if cache.is_file():
        found = json.loads(cache.read_text())
        if found.get("video_backend") == backend and len(found.get("keys", ())) == len(ds):
            return [bytes.fromhex(k) for k in found["keys"]]
    states = np.asarray(ds.hf_dataset.with_format("numpy")["observation.state"])
    cameras = list(ds.meta.camera_keys)  # CAMERA_KEY, and the robot-free history view where recorded
    if CAMERA_KEY not in cameras:
        raise ValueError(f"{root}: no {CAMERA_KEY} among the recording's cameras {cameras}")
    keys = [observation_key([np.asarray(ds[i][c]) for c in cameras], states[i]) for i in range(len(ds))]
    tmp = cache.with_name(cache.name + ".tmp")
    tmp.write_text(json.dumps({"video_backend": backend, "keys": [k.hex() for k in keys]}))
    os.replace(tmp, cache)
    return keys


def load_frames(root, chunk_size: int = 16, with_keys: bool = True) -> dict:
    """A recording read back from the dataset: ``keys`` (observation_key per frame; left out unless ``with_keys``),
    ``flags`` (labels.ambiguous), ``scored`` (labels.scored: after the pre-roll), ``episode``, ``chunks``
    (N, chunk, A) and ``valid`` (N, chunk) as LeRobot builds action chunks (the episode's last action repeated past
    its end, marked invalid), ``states`` (N, S), ``pose_index`` and ``direction`` (N,)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.video_backend import choose_video_backend

    root = Path(root).resolve()
    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend=choose_video_backend(), return_uint8=True)
    hf = ds.hf_dataset.with_format("numpy")
    episode = np.asarray(hf["episode_index"]).reshape(-1)
    actions = np.asarray(hf["action"])
    states = np.asarray(hf["observation.state"])
    idx = np.arange(len(actions))[:, None] + np.arange(chunk_size)[None]  # (N, chunk)
    ends = np.array([np.flatnonzero(episode == e).max() for e in episode])  # last frame of each frame's episode
    frames = {
        "flags": np.asarray(hf["labels.ambiguous"]).reshape(-1).astype(bool),
        "scored": np.asarray(hf["labels.scored"]).reshape(-1).astype(bool),
        "episode": episode,
        "chunks": actions[np.minimum(idx, ends[:, None])],  # (N, chunk, A)
        "valid": idx <= ends[:, None],
        "states": states,
        "pose_index": np.asarray(hf["labels.pose_index"]).reshape(-1),
        "direction": np.asarray(hf["labels.direction"]).reshape(-1),
    }
    if with_keys:
        frames["keys"] = observation_keys(root, ds)
    return frames


def _chunk_error(pred: np.ndarray, target: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N,) squared error per valid element (pi0.5's loss reduction: padded steps, past the episode's end, left
    out); pred/target (N, chunk, A), valid (N, chunk) with at least one valid step per frame."""
    w = np.broadcast_to(valid[..., None], target.shape).astype(np.float64)
    return ((pred - target) ** 2 * w).reshape(len(target), -1).sum(1) / w.reshape(len(target), -1).sum(1)


def phase_policy_error(train: dict, test: dict, normalize, with_direction: bool) -> np.ndarray:
    """A policy fitted on the scored frames of ``train`` that predicts a chunk as the current joint positions plus the mean offset the
    demonstrations take from them at the same phase: the pose index alone (what one frame shows) or the pose index
    and the direction of motion (the true phase). Per test frame: its squared chunk error, normalized units."""
    def phase(d):
        return list(zip(d["pose_index"], d["direction"])) if with_direction else [(k,) for k in d["pose_index"]]

    sums: dict[tuple, list[np.ndarray]] = {}
    weights = _member_weights(train["valid"], train["chunks"].shape[-1])  # as the bound weighs a member's steps
    for p, chunk, state, w, scored in zip(phase(train), train["chunks"], train["states"], weights, train["scored"],
                                          strict=True):
        if not scored:
            continue
        acc = sums.setdefault(p, [0.0, 0.0])
        acc[0] = acc[0] + (chunk - state[None]) * w[:, None]  # padded steps (past the episode's end) left out
        acc[1] = acc[1] + w[:, None]
    mean_offset = {p: total / np.maximum(count, 1e-300) for p, (total, count) in sums.items()}
    pred = np.stack([state[None] + mean_offset[p] for p, state in zip(phase(test), test["states"], strict=True)])
    return _chunk_error(normalize(pred), normalize(test["chunks"]), test["valid"])


def single_frame_bound(root, train_root=None, normalize=None, chunk_size: int = 16, frames: dict | None = None) -> dict:
    """The ambiguity of a recording, computed from its frames.

    - ``bound``: mean over the flagged scored frames of the within-group squared error (within_group_error over
      groups of byte-identical image + state among the scored frames): no single-frame policy's expected squared
      chunk error on the scored frames goes below it;
    - ``twin_pairs``: frame pairs with the same image and state whose chunks differ;
    - with ``train_root``: phase_policy_error fitted on that recording, given the pose index alone (a single-frame
      policy: it cannot beat the bound) and given the true phase, pose index and direction (it should reach ~0).
    ``normalize``: a function applied to the action chunks first (the policy's action normalization, so the numbers
    are in the units of the policy's loss); None: radians. ``frames``: ``root`` already read by load_frames."""
    norm = normalize or (lambda a: a)
    test = frames if frames is not None else load_frames(root, chunk_size)
    flags, chunks = test["flags"] & test["scored"], test["chunks"]
    groups = twin_groups(test["keys"], test["scored"])
    err = within_group_error(norm(chunks), test["valid"], groups)
    differing = sum(1 for g in groups for a in range(len(g)) for b in range(a + 1, len(g))
                    if not np.array_equal(chunks[g[a]], chunks[g[b]]))
    out = {"frames": len(chunks), "flagged": int(flags.sum()), "groups": len(groups), "twin_pairs": differing,
           "flagged_in_groups": int(np.isfinite(err[flags]).sum()),
           "bound": float(np.nanmean(err[flags])) if flags.any() else float("nan")}
    if train_root is not None:
        train = load_frames(train_root, chunk_size, with_keys=False)  # the phase policies read no image
        for name, with_direction in (("pose_only", False), ("true_phase", True)):
            e = phase_policy_error(train, test, norm, with_direction)
            out[f"phase_policy_{name}"] = float(e[flags].mean())
            out[f"phase_policy_{name}_other"] = float(e[~flags].mean()) if (~flags).any() else float("nan")
    return out


# ----------------------------------------------------------------------------------------------- closed loop
def demo_continuation(here: float, direction: int, n: int, stroke_frames: int = STROKE_FRAMES,
                      pan_end: float = PAN_END) -> tuple[np.ndarray, int]:
    """(n,) the pan targets the demonstration (of amplitude ``pan_end``) takes from the profile pose nearest
    ``here`` going ``direction``: on to that end, then back; and the number of steps until it is at the end."""
    profile = pan_profile(stroke_frames, pan_end)
    k = int(np.argmin(np.abs(profile - here)))
    to_end = (stroke_frames - k) if direction > 0 else k
    path, d = [], direction
    for _ in range(n):
        if not 0 <= k + d <= stroke_frames:
            d = -d  # the end: the next stroke goes back
        k += d
        path.append(profile[k])
    return np.asarray(path), to_end


def demo_roughness(stroke_frames: int = STROKE_FRAMES, pan_end: float = PAN_END) -> float:
    """RMS second difference (radians) of the demonstration's own commanded pans: what a chunk that follows it has
    in replan_directions' ``roughness_rad`` (the cosine profile's curvature, the turns included)."""
    pan = scripted_joints(np.zeros(len(JOINT_NAMES) - 1), stroke_frames=stroke_frames, pan_end=pan_end)[:, 0]
    return float(np.sqrt(np.mean(np.diff(pan, 2) ** 2)))


def replan_directions(rollout_log, n_action_steps: int, stroke_frames: int = STROKE_FRAMES,
                      keep_records: bool = True) -> dict:
    """What the policy did at each replan of the rollouts in ``rollout_log`` (SO101SweepEnv's JSON lines): a chunk
    starts every ``n_action_steps`` steps (LeRobot's action queue). Per replan away from an end (where the frame
    alone does not tell the way):

    - ``right_way``: the executed chunk of commanded pans is nearer (squared distance) to the demonstration's
      continuation toward the end the task needs next than to the continuation the other way (demo_continuation);
      the nearer demo, not the first step's sign, so that sampling noise on one step does not decide it;
    - ``error``: its mean squared distance to the right-way continuation (radians²): how precisely it is executed;
    - where the demonstration turns inside the chunk: ``turn_offset``, the chunk step after its extreme pan toward
      the needed end minus the demonstration's (negative: turns early), and ``reached``, whether the chunk came
      within the env's end tolerance of that end (what success counts).

    Apart from them, the two measures of precision that need no history: ``at_end_rmse_rad``, the same error at the
    replans that start at an end (one way only: any single-frame policy can be exact there), and ``roughness_rad``,
    the RMS second difference of the commanded pans inside every chunk (demo_roughness for the demonstration).
    Each episode is compared with the demonstration of its own amplitude (its trace's ``pan_end``; PAN_END for a
    trace written before the small-motion variant). Returns the summary, with the per-replan ``records`` unless ``keep_records`` is false."""
    records, at_end, curvature = [], [], []
    for episode, line in enumerate(Path(rollout_log).read_text().splitlines()):
        ep = json.loads(line)
        pan, target, next_end = (np.asarray(ep[k], float) for k in ("pan", "target_pan", "next_end"))
        pan_end = float(ep.get("pan_end", PAN_END))
        tolerance = end_tolerance(pan_end)
        for start in range(0, len(pan), n_action_steps):
            chunk = target[start: start + n_action_steps]
            curvature += (np.diff(chunk, 2) ** 2).tolist()  # (len(chunk) - 2,): none for a chunk of < 3 steps
            here, goal = pan[start], next_end[start]
            need = int(np.sign(goal - here))
            right, to_end = demo_continuation(here, need, len(chunk), stroke_frames, pan_end)
            error = float(np.mean((chunk - right) ** 2))
            if abs(here - goal) <= tolerance or abs(here + goal) <= tolerance:
                at_end.append(error)  # at an end: one way only, no history needed
                continue
            wrong, _ = demo_continuation(here, -need, len(chunk), stroke_frames, pan_end)
            rec = {"episode": episode, "step": start, "pan": float(here), "error": error,
                   "right_way": bool(error < np.mean((chunk - wrong) ** 2))}
            if to_end < len(chunk):
                rec["turn_offset"] = int(np.argmax(need * chunk)) + 1 - to_end
                rec["reached"] = bool(np.min(np.abs(chunk - goal)) <= tolerance)
            records.append(rec)
    right = [r["right_way"] for r in records]
    offsets = [r["turn_offset"] for r in records if "turn_offset" in r]

    def rms(values):
        return float(np.sqrt(np.mean(values))) if values else float("nan")

    summary = {"replans": len(records), "right_way": int(sum(right)),
               "chunk_rmse_rad": rms([r["error"] for r in records]),
               "turn_offset_mean": float(np.mean(offsets)) if offsets else float("nan"), "turns": len(offsets),
               "reached": int(sum(r["reached"] for r in records if "reached" in r)),
               "at_end_replans": len(at_end), "at_end_rmse_rad": rms(at_end), "roughness_rad": rms(curvature)}
    if keep_records:
        summary["records"] = records
    return summary


def single_frame_oracle_success(n_episodes: int, n_action_steps: int = 16, seed: int = 100_000,
                                 episode_length: int = EPISODE_LENGTH, rollout_log=None,
                                 pan_end: float = PAN_END) -> dict:
    """The closed-loop ceiling of any single-frame policy: LeRobot's own evaluation loop
    (lerobot.scripts.lerobot_eval.eval_policy_all, what lerobot-eval runs) of SingleFrameOracle on
    ``--env.type=so101_sweep`` (of amplitude ``pan_end``). Returns ``successes``, ``n`` and the rollouts' replan_directions summary."""
    import tempfile

    import torch
    from lerobot.envs.factory import make_env
    from lerobot.policies.pretrained import PreTrainedPolicy
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
    from lerobot.scripts.lerobot_eval import eval_policy_all

    from lerobot_temporalflow.configuration_temporalflow import TemporalFlowConfig

    class SingleFrameOracle(PreTrainedPolicy):
        """The Bayes single-frame sampler, acting: at each replan it finds the demonstration frames whose pose equals
        the current one (what one frame shows: image and state are a function of the pose) and executes the
        following ``n_action_steps`` demonstration targets of one of them, drawn uniformly (each frame of the
        demonstrations equally likely, as in the training data). Away from the ends the draw is the direction."""

        config_class = TemporalFlowConfig
        name = "so101_sweep_single_frame_oracle"

        def __init__(self):
            super().__init__(TemporalFlowConfig(n_action_steps=n_action_steps))
            self.rng = np.random.default_rng(seed)
            # (T + 1,), the same in every episode
            self.pan = scripted_joints(np.zeros(len(JOINT_NAMES) - 1), pan_end=pan_end)[:, 0]
            self.queue: list[np.ndarray] = []

        def reset(self):
            self.queue = []

        def select_action(self, batch, **kwargs):
            state = batch["observation.state"][0].double().numpy()  # (6,)
            if not self.queue:
                frames = np.flatnonzero(np.abs(self.pan[:-1] - state[0]) < 1e-6)
                if len(frames) == 0:
                    raise RuntimeError(f"the oracle's pan {state[0]} is on no demonstration pose")
                t = int(self.rng.choice(frames))
                pans = self.pan[np.minimum(np.arange(t + 1, t + 1 + n_action_steps), len(self.pan) - 1)]
                self.queue = [np.concatenate([[p], state[1:]]) for p in pans]  # the posture held
            return torch.from_numpy(self.queue.pop(0)).float()[None]  # (1, 6)

        def predict_action_chunk(self, batch, **kwargs):
            raise NotImplementedError("the oracle acts through select_action")

        def forward(self, batch):
            raise NotImplementedError("the oracle is not trained")

        def get_optim_params(self):
            return []

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(rollout_log) if rollout_log else Path(tmp) / "rollouts.jsonl"
        cfg = SO101SweepEnvConfig(episode_length=episode_length, rollout_log=str(log), pan_end=pan_end)
        envs = make_env(cfg, n_envs=1)
        env_pre, env_post = cfg.get_env_processors()
        identity = PolicyProcessorPipeline(steps=[])
        post = PolicyProcessorPipeline(steps=[], to_transition=policy_action_to_transition,
                                       to_output=transition_to_policy_action)
        try:
            info = eval_policy_all(envs, SingleFrameOracle(), env_pre, env_post, identity, post, n_episodes,
                                   start_seed=seed)
        finally:
            for tasks in envs.values():
                for vec in tasks.values():
                    vec.close()
        succ = [bool(x) for task in info["per_task"] for x in task["metrics"]["successes"]]
        replans = replan_directions(log, n_action_steps, keep_records=False)
    return {"successes": sum(succ), "n": len(succ), "replans": replans, "n_action_steps": n_action_steps}


# ----------------------------------------------------------------------------------------------- CLI
def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m lerobot_temporalflow.experiments.so101_sweep_analysis",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("cmd", choices=["bound"], help="bound: the single-frame bound of the recording at --root "
                                                   "(radians^2 per chunk element)")
    p.add_argument("--root", required=True, type=Path)
    p.add_argument("--train-root", type=Path, default=None, help="fit the nearest-neighbour policies on this one")
    a = p.parse_args(argv)
    print(json.dumps(single_frame_bound(a.root, a.train_root), indent=1))


if __name__ == "__main__":
    main()
