"""Scripted LIBERO demonstrations: a privileged-state waypoint policy driving LIBERO's own OSC controller, recorded
as a LeRobotDataset v3 in LeRobot's LIBERO conventions.

    python -m lerobot_temporalflow.sim.libero_demos record --root DIR --tasks libero_spatial:0,libero_10:0 \\
        --num-episodes 5 --seed 0
    python -m lerobot_temporalflow.sim.libero_demos record --dry-run --tasks libero_10:0 --num-episodes 20  # physics

The policy reads object poses from the sim (body positions LIBERO's predicates use), plans pick-and-place stages
(above -> down -> close -> lift -> carry -> lower -> open -> retreat) and emits LIBERO's 7-d relative OSC_POSE action
(dx, dy, dz, dax, day, daz scaled by the controller's output_max 0.05 m / 0.5 rad; gripper -1 open, +1 closed).
Success is the env's own `check_success()` (the BDDL goal), which also ends the episode as in `lerobot-eval`.

What is stored per frame t (the observation before action t, and action t), so that a policy trained on it sees at
evaluation exactly what `lerobot-eval --env.type=libero` feeds it (LeRobot 0.7: LiberoEnv -> LocalVectorEnv, which
applies `lerobot.sim.integrations.libero.canonical_observation` -> prepare_canonical_observation; the recorder
calls the same `canonical_observation`):
- `observation.images.image` / `.image2`: agentview / eye-in-hand, 256x256, raw render rotated 180° (raw[::-1, ::-1]);
- `observation.state` (8): eef pos (3) + axis-angle of eef quat (3, LeRobot's own conversion) + gripper qpos (2);
- `action` (7): the command sent to the env;
- `observation.joint_pos` (7 arm angles, robot_state.joints.pos): what the embodiment YAML poses the robot with.
  It is an `observation.*` key, so LeRobot lists it among a policy's STATE input features, and LeRobot 0.7's
  `lerobot-eval` refuses a checkpoint whose inputs the sim does not give (`validate_checkpoint`): train with
  `policy_input_features(...)` as `--policy.input_features` (examples/libero_end_to_end.py does);
- outside `observation.*`, so no policy takes them as inputs: `labels.T_agentview_from_base` and
  `labels.T_eye_in_hand_from_base` (16 each, row-major base->camera, OpenCV axes; the agentview one is what
  configs/embodiments/libero_panda_agentview_column.yaml reads, needed when a dataset mixes LIBERO scene classes,
  whose camera and base poses differ, e.g. libero_spatial tabletop + libero_10 living room) and `labels.stage`
  (index of the scripted stage).
Episodes are written to a sibling temp dir and renamed, so `root` is either absent or complete.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lerobot_temporalflow.data.label_store import atomic_directory
from lerobot_temporalflow.shipped_configs import shipped_config
from lerobot_temporalflow.sim.libero import ensure_setup, task_bddl

FPS = 20  # LIBERO's control_freq; lerobot's LiberoEnv config fps (must match robosuite's 20 Hz)
IMAGE_SIZE = 256
SETTLE_STEPS = 10  # LeRobot's LiberoEnv.num_steps_wait: no-op steps after set_init_state
ARM_JOINTS = tuple(f"robot0_joint{i}" for i in range(1, 8))
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_qpos_0", "gripper_qpos_1"]
ACTION_NAMES = ["dx", "dy", "dz", "dax", "day", "daz", "gripper"]
OPEN, CLOSED = -1.0, 1.0


# ------------------------------------------------------------------------------------------------- task plans
@dataclass(frozen=True)
class PickPlace:
    """Pick `obj` and release it over `target`.

    grasp_offset: where the fingertips go relative to the object's body origin. Bowls are wider than the gripper's
    8 cm stroke, so they are pinched at the rim: offset along world y, which is the fingers' closing axis in
    LIBERO's default top-down hand orientation (so the rim wall sits between the fingers).
    place_height: fingertip height above the target's body origin at release."""

    obj: str
    target: str
    grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    place_height: float = 0.1
    lift_height: float = 0.2  # fingertip height above the table-level object origin while carrying


TASK_PLANS: dict[str, tuple[PickPlace, ...]] = {
    # "pick up the black bowl between the plate and the ramekin and place it on the plate"
    "libero_spatial:0": (PickPlace("akita_black_bowl_1", "plate_1", grasp_offset=(0.0, 0.045, 0.035), place_height=0.07),),
    # "put both the alphabet soup and the tomato sauce in the basket"
    "libero_10:0": (
        PickPlace("alphabet_soup_1", "basket_1", grasp_offset=(0.0, 0.0, 0.01), place_height=0.2, lift_height=0.3),
        PickPlace("tomato_sauce_1", "basket_1", grasp_offset=(0.0, 0.0, 0.01), place_height=0.2, lift_height=0.3),
    ),
}


class WaypointPolicy:
    """Stage machine over privileged sim state. `__call__(env) -> (action (7,), stage index)`; `done` after the last
    stage. Waypoints are computed when a stage starts, from the objects' poses at that moment."""

    POS_TOL = 0.01  # m: a motion stage ends within this of its waypoint (or after max_steps)
    GRIP_STEPS = 12  # steps to hold while the fingers close/open (~0.6 s at 20 Hz)

    def __init__(self, plan: tuple[PickPlace, ...]):
        self.plan = plan
        self.stages = [(i, s) for i in range(len(plan)) for s in
                       ("above", "down", "close", "lift", "carry", "lower", "open", "retreat")]
        self.k = 0
        self.t_stage = 0
        self.goal = None
        self.R0 = None
        self.grip = OPEN
        self.hold = None  # object origin - fingertip, measured at grasp

    @property
    def done(self) -> bool:
        return self.k >= len(self.stages)

    @staticmethod
    def _eef(env):
        r = env.robots[0]
        return np.array(env.sim.data.site_xpos[r.eef_site_id]), np.array(env.sim.data.site_xmat[r.eef_site_id]).reshape(3, 3)

    @staticmethod
    def _body(env, name):
        return np.array(env.sim.data.body_xpos[env.obj_body_id[name]])

    def _start(self, env, pp: PickPlace, stage: str, eef: np.ndarray):
        obj = self._body(env, pp.obj)
        grasp = obj + np.asarray(pp.grasp_offset)
        if stage == "above":
            return np.r_[grasp[:2], grasp[2] + 0.1]
        if stage == "down":
            return grasp
        if stage in ("close", "open"):
            return eef
        if stage == "lift":
            self.hold = obj - eef
            return np.r_[eef[:2], obj[2] - pp.grasp_offset[2] + pp.lift_height]
        tgt = self._body(env, pp.target)
        if stage == "carry":
            return np.r_[tgt[:2] - self.hold[:2], eef[2]]
        if stage == "lower":
            return np.r_[eef[:2], tgt[2] + pp.place_height]
        if stage == "retreat":
            return np.r_[eef[:2], eef[2] + 0.08]
        raise ValueError(stage)

    def __call__(self, env) -> tuple[np.ndarray, int]:
        eef, R = self._eef(env)
        if self.R0 is None:
            self.R0 = R  # keep the initial top-down hand orientation throughout
        while not self.done:
            i, stage = self.stages[self.k]
            if self.goal is None:
                self.goal = self._start(env, self.plan[i], stage, eef)
                self.t_stage = 0
                if stage == "close":
                    self.grip = CLOSED
                elif stage == "open":
                    self.grip = OPEN
            timed = stage in ("close", "open")
            reached = np.linalg.norm(self.goal - eef) < self.POS_TOL
            if (timed and self.t_stage >= self.GRIP_STEPS) or (not timed and (reached or self.t_stage >= 80)):
                self.k += 1
                self.goal = None
                continue
            break
        if self.done:
            return np.r_[np.zeros(6), self.grip].astype(np.float32), len(self.stages) - 1
        self.t_stage += 1
        ctrl = env.robots[0].controller
        dpos = np.clip((self.goal - eef) / ctrl.output_max[:3], -1.0, 1.0)
        # world-frame axis-angle R0 R^T: robosuite's set_goal_orientation left-multiplies the delta
        from robosuite.utils.transform_utils import mat2quat, quat2axisangle

        drot = np.clip(quat2axisangle(mat2quat(self.R0 @ R.T)) / ctrl.output_max[3:], -1.0, 1.0)
        return np.r_[dpos, drot, self.grip].astype(np.float32), self.k


# ------------------------------------------------------------------------------------------------- rollouts
def _parse_task(task: str) -> tuple[str, int]:
    if task not in TASK_PLANS:
        raise ValueError(f"no scripted plan for {task!r}; scripted tasks: {sorted(TASK_PLANS)}")
    suite, tid = task.split(":")
    return suite, int(tid)


def init_state_ids(seed: int, n: int, n_states: int = 50) -> list[int]:
    """Episode k starts from LIBERO's init state (seed + k) mod 50, the fixed per-task layouts lerobot-eval also
    uses (its episode k uses init state k)."""
    return [(seed + k) % n_states for k in range(n)]


def dry_run(task: str, init_ids: list[int], max_steps: int | None = None) -> list[dict]:
    """Physics-only rollouts (no cameras) of the scripted policy: the same sim, controller and reset sequence as the
    recorder without rendering (the recorder's cost), for measuring the policy's success rate over many layouts."""
    ensure_setup()
    from lerobot.sim.integrations.libero import (
        TASK_SUITE_MAX_STEPS,
        _get_suite,
        get_libero_dummy_action,
        get_task_init_states,
    )
    from libero.libero.envs import OffScreenRenderEnv

    suite, tid = _parse_task(task)
    max_steps = max_steps or TASK_SUITE_MAX_STEPS[suite]
    bddl, _ = task_bddl(suite, tid)
    states = get_task_init_states(_get_suite(suite), tid)
    env = OffScreenRenderEnv(bddl_file_name=str(bddl), use_camera_obs=False, camera_heights=64, camera_widths=64)
    out = []
    try:
        for i in init_ids:
            env.reset()
            env.set_init_state(states[i])
            for _ in range(SETTLE_STEPS):
                env.step(get_libero_dummy_action())
            pol, ok, t = WaypointPolicy(TASK_PLANS[task]), False, 0
            for t in range(1, max_steps + 1):
                a, _ = pol(env.env)
                env.step(a)
                if env.check_success():
                    ok = True
                    break
            out.append({"init_state": i, "success": ok, "steps": t, "stage_reached": pol.k})
    finally:
        env.close()
    return out


LAYOUTS = ("ours", "lerobot")
# LeRobot's public LIBERO datasets (lerobot/libero, HuggingFaceVLA/libero; LeRobot docs/source/libero.mdx "Policy
# inputs and outputs"): the two cameras, the 8-d eef state and the 7-d action, nothing else: no joints, no camera pose
LEROBOT_LIBERO_KEYS = ("observation.images.image", "observation.images.image2", "observation.state", "action")


def dataset_features(size: int = IMAGE_SIZE, video: bool = False, layout: str = "ours") -> dict:
    """layout="ours": LeRobot's LIBERO layout plus the joints, the camera poses and the scripted stage (what the
    recorder knows); layout="lerobot": exactly the keys of LeRobot's public LIBERO datasets (label those with
    configs/embodiments/libero_panda_agentview_eef_scenes.yaml: joints from the pose, scene from the task)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout={layout!r}: expected one of {LAYOUTS}")
    img = {"dtype": "video" if video else "image", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
    ours = {
        "observation.images.image": img,
        "observation.images.image2": dict(img),
        "observation.state": {"dtype": "float32", "shape": (8,), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES},
        "observation.joint_pos": {"dtype": "float32", "shape": (7,), "names": list(ARM_JOINTS)},
        "labels.T_agentview_from_base": {"dtype": "float32", "shape": (16,), "names": None},
        "labels.T_eye_in_hand_from_base": {"dtype": "float32", "shape": (16,), "names": None},
        "labels.stage": {"dtype": "int64", "shape": (1,), "names": ["stage"]},
    }
    return ours if layout == "ours" else {k: ours[k] for k in LEROBOT_LIBERO_KEYS}


def policy_input_features(dataset_features: dict, suite: str = "libero_spatial", task_id: int = 0) -> dict:
    """A recording's policy inputs that `lerobot-eval --env.type=libero` provides, as the JSON
    `--policy.input_features` takes: LeRobot's dataset->policy features (images channel first) restricted to the
    sim's observation keys, so `observation.joint_pos` (labelling only) is not one. Flow labels are not inputs
    either (the temporalflow config drops them itself)."""
    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_temporalflow.sim.libero import sim_observation_keys

    sim = sim_observation_keys(suite, task_id)
    feats = dataset_to_policy_features(dataset_features)
    out = {k: {"type": ft.type.value, "shape": list(ft.shape)} for k, ft in feats.items()
           if ft.type is not FeatureType.ACTION and k in sim}
    missing = sim - set(out)
    if missing:
        raise ValueError(f"the dataset lacks sim observations {sorted(missing)}")
    return out


def _frame(obs: dict, env) -> dict:
    """One LeRobot-convention frame from LeRobot LiberoEnv's raw observation (before the action): images and state
    are LeRobot's own `canonical_observation` of it, what LocalVectorEnv hands lerobot-eval."""
    from lerobot.sim.integrations.libero import canonical_observation
    from robosuite.utils.camera_utils import get_camera_extrinsic_matrix

    rs = obs["robot_state"]
    canon = canonical_observation(obs)
    sim = env.sim
    b = sim.model.body_name2id(env.robots[0].robot_model.root_body)
    T_world_base = np.eye(4)
    T_world_base[:3, :3], T_world_base[:3, 3] = sim.data.body_xmat[b].reshape(3, 3), sim.data.body_xpos[b]
    T_agent = np.linalg.inv(get_camera_extrinsic_matrix(sim, "agentview")) @ T_world_base
    T_wrist = np.linalg.inv(get_camera_extrinsic_matrix(sim, "robot0_eye_in_hand")) @ T_world_base
    return {
        # canonical_observation flips H and W of the raw (bottom-up) render; the HF LIBERO datasets store the same
        "observation.images.image": canon["observation.images.image"],
        "observation.images.image2": canon["observation.images.image2"],
        "observation.state": canon["observation.state"],
        "observation.joint_pos": np.asarray(rs["joints"]["pos"], dtype=np.float32),
        "labels.T_agentview_from_base": T_agent.reshape(16).astype(np.float32),
        "labels.T_eye_in_hand_from_base": T_wrist.reshape(16).astype(np.float32),
    }


@dataclass
class RecordingReport:
    root: str
    tasks: dict = field(default_factory=dict)  # task -> {attempts, successes, init_states, lengths, ...}
    num_episodes: int = 0
    env_seconds: float = 0.0
    write_seconds: float = 0.0


def record(root, tasks=tuple(TASK_PLANS), num_episodes: int = 5, seed: int = 0, *, video: bool = False,
           keep_failures: bool = False, overwrite: bool = False, progress: bool = True, repo_id: str | None = None,
           max_attempts: int | None = None, max_steps: int | None = None, layout: str = "ours") -> RecordingReport:
    """`num_episodes` successful scripted episodes per task into a new LeRobotDataset v3 at `root`.

    Attempts walk init states seed, seed+1, ... (mod 50) and stop after `max_attempts` (default 2 * num_episodes)
    per task; failed attempts are dropped unless keep_failures, and every attempt's outcome is in
    meta/libero_recording.json. max_steps caps an episode (default: LeRobot's suite limit, e.g. 280 for
    libero_spatial); a capped unfinished episode is a failure. layout: see dataset_features."""
    ensure_setup()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_temporalflow.video_backend import choose_video_backend
    from tqdm.auto import tqdm

    from lerobot_temporalflow.sim.libero import make_lerobot_env, robosuite_env

    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    for t in tasks:
        _parse_task(t)
    root = Path(root).expanduser().resolve()
    max_attempts = max_attempts or 2 * num_episodes
    report = RecordingReport(str(root))
    with atomic_directory(root, overwrite) as tmp:
        ds = LeRobotDataset.create(repo_id=repo_id or f"local/{root.name}", fps=FPS, root=tmp, robot_type="panda",
                                   features=(features := dataset_features(IMAGE_SIZE, video, layout)), use_videos=video,
                                   video_backend=choose_video_backend())
        bar = tqdm(total=num_episodes * len(tasks), unit="ep", desc=f"libero demos {root.name}", disable=not progress)
        for task in tasks:
            suite, tid = _parse_task(task)
            rep = report.tasks[task] = {"attempts": 0, "successes": 0, "attempt_init_states": [], "attempt_success": [],
                                        "attempt_steps": [], "episode_init_states": []}
            for init_id in init_state_ids(seed, max_attempts):
                if len(rep["episode_init_states"]) == num_episodes:
                    break
                # LeRobot's LiberoEnv with episode_index=init_id resets to exactly that init state (+10 settle steps)
                env = make_lerobot_env(suite, tid, IMAGE_SIZE, episode_index=init_id)
                t0 = time.perf_counter()
                obs, _ = env.reset(seed=init_id)
                renv = robosuite_env(env)
                lang = env.task_description
                pol, frames, ok = WaypointPolicy(TASK_PLANS[task]), [], False
                for _ in range(min(env._max_episode_steps, max_steps or env._max_episode_steps)):
                    a, stage = pol(renv)
                    f = _frame(obs, renv)
                    obs, _, term, _, info = env.step(a)
                    frames.append({**f, "action": a, "labels.stage": np.array([stage], np.int64), "task": lang})
                    if info["is_success"]:
                        ok = True
                        break
                env.close()
                report.env_seconds += time.perf_counter() - t0
                rep["attempts"] += 1
                rep["successes"] += ok
                rep["attempt_init_states"].append(init_id)
                rep["attempt_success"].append(ok)
                rep["attempt_steps"].append(len(frames))
                bar.set_postfix(task=task, ok=ok, steps=len(frames))
                if not (ok or keep_failures):
                    continue
                t1 = time.perf_counter()
                for f in frames:
                    ds.add_frame({k: v for k, v in f.items() if k in features or k == "task"})
                ds.save_episode()
                report.write_seconds += time.perf_counter() - t1
                rep["episode_init_states"].append(init_id)
                report.num_episodes += 1
                bar.update(1)
            if len(rep["episode_init_states"]) < num_episodes:
                raise RuntimeError(f"{task}: only {len(rep['episode_init_states'])}/{num_episodes} successful episodes "
                                   f"in {rep['attempts']} attempts (init states {rep['attempt_init_states']})")
        bar.close()
        ds.finalize()
        (tmp / "meta" / "libero_recording.json").write_text(json.dumps(
            {**asdict(report), "seed": seed, "fps": FPS, "plans": {t: [asdict(p) for p in TASK_PLANS[t]] for t in tasks},
             "conventions": "images raw[::-1, ::-1] (lerobot canonical_observation); state eef pos + axis-angle + gripper qpos; "
                            "labels.* are not policy inputs"}, indent=1))
    return report


def embodiment_for(tasks) -> Path:
    """The embodiment file that labels a recording of `tasks`: the scene class's static-camera file when all tasks
    share one, else the per-frame-extrinsics variant (the recorder stores `labels.T_agentview_from_base`)."""
    from lerobot_temporalflow.sim.libero import scene_embodiment

    names = {scene_embodiment(*_parse_task(t)) for t in tasks}
    return shipped_config(names.pop() if len(names) == 1 else "libero_panda_agentview_column.yaml")


# ------------------------------------------------------------------------------------------------- CLI
def main(argv=None) -> int:
    top = argparse.ArgumentParser(prog="python -m lerobot_temporalflow.sim.libero_demos",
                                  description=__doc__.split("\n")[0])
    sub = top.add_subparsers(dest="cmd", required=True)
    ap = sub.add_parser("record", description=__doc__.split("\n")[0],
                        help="scripted demonstrations -> LeRobotDataset v3 (or --dry-run: success only)")
    ap.add_argument("--root", help="output dataset directory (required unless --dry-run)")
    ap.add_argument("--tasks", default=",".join(TASK_PLANS), help=f"comma-separated, from {sorted(TASK_PLANS)}")
    ap.add_argument("--num-episodes", type=int, default=5, help="successful episodes per task")
    ap.add_argument("--seed", type=int, default=0, help="first LIBERO init state; episode k uses (seed + k) mod 50")
    ap.add_argument("--max-attempts", type=int, default=None, help="per task (default 2 * num-episodes)")
    ap.add_argument("--video", action="store_true", help="store cameras as video (default: PNG frames)")
    ap.add_argument("--keep-failures", action="store_true")
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--repo-id", default=None)
    ap.add_argument("--layout", choices=LAYOUTS, default="ours",
                    help="lerobot: exactly LeRobot's public LIBERO features (no joints, no camera pose)")
    ap.add_argument("--dry-run", action="store_true", help="physics-only success measurement, writes nothing")
    ap.add_argument("--no-progress", action="store_true")
    args = top.parse_args(argv)
    tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    if args.dry_run:
        res = {}
        for t in tasks:
            t0 = time.perf_counter()
            rows = dry_run(t, init_state_ids(args.seed, args.num_episodes))
            res[t] = {"success": f"{sum(r['success'] for r in rows)}/{len(rows)}", "seconds": round(time.perf_counter() - t0, 1),
                      "episodes": rows}
        print(json.dumps(res, indent=1))
        return 0
    if not args.root:
        ap.error("--root is required (or --dry-run)")
    from lerobot_temporalflow.video_backend import announce_video_backend

    announce_video_backend()
    rep = record(args.root, tasks, args.num_episodes, args.seed, video=args.video, keep_failures=args.keep_failures,
                 overwrite=args.overwrite, progress=not args.no_progress, repo_id=args.repo_id,
                 max_attempts=args.max_attempts, layout=args.layout)
    print(json.dumps(asdict(rep), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
