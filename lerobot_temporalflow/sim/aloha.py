"""gym-aloha (LeRobot's bimanual sim, `--env.type=aloha`): scripted demonstrations, the `top` camera's calibration
and the embodiment file that labels them.

    python -m lerobot_temporalflow.sim.aloha record --root DIR --task transfer_cube --num-episodes N --seed S [--label]
    python -m lerobot_temporalflow.sim.aloha dry-run --task insertion --num-episodes 20      # physics only, success
    python -m lerobot_temporalflow.sim.aloha calibration                                    # the YAML camera block

How a demo is made (ACT's recipe, Zhao et al. 2023): the scripted waypoint policy (`aloha_scripted.py`) drives
gym-aloha's end-effector task (`TransferCubeEndEffectorTask` / `InsertionEndEffectorTask`: mocap bodies welded to
the grippers) from the object layout of seed s; the joint positions that run reaches become the actions of a replay
in gym-aloha's joint-controlled task (`TransferCubeTask` / `InsertionTask`, the env `lerobot-eval --env.type=aloha`
builds), started from the same layout; the replay is what is recorded, and kept only if it succeeds (gym-aloha's
reward 4, as `AlohaEnv.step` reports `is_success`). Seed s places the objects as `AlohaEnv.reset(seed=s)` does
(gym-aloha's `sample_box_pose(s)` / `sample_insertion_pose(s)`), so a recorded episode and a `lerobot-eval` episode
with the same seed share their layout: keep evaluation seeds disjoint from the recorded ones.

What is stored per frame t, in the layout of LeRobot's public ALOHA sim datasets (lerobot/aloha_sim_transfer_cube_*,
lerobot/aloha_sim_insertion_*: fps 50, `observation.images.top` 480x640x3, `observation.state` and `action` 14
float32 in gym-aloha's JOINTS order: left 6 joints (rad), left gripper (normalized, 0 closed - 1 open), right 6,
right gripper): the observation before step t, mapped to LeRobot keys by LeRobot's own `canonical_observation` (what
lerobot-eval's env wrapper applies to gym-aloha's `pixels_agent_pos` observation), and the action of step t. The
task string is LeRobot's reference instruction of the task (AlohaEnvConfig's, what lerobot-eval prompts with).

Rendering is the cost on a CPU (software GL draws each 640x480 frame, and gym-aloha's own task renders three
cameras per step); the recorder's tasks render only `top`, and only in the recorded replay. `fast_render` turns
MuJoCo's 4x multisampling off (offsamples=0: faster, and the frames differ from gym-aloha's only at edges): used by
the CI test and the quickstart, not by default. The costs, with their command: docs/results.md, "Simulators".
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import numpy as np

from lerobot_temporalflow.data.embodiment import camera_entries, dump_embodiment
from lerobot_temporalflow.data.label_store import atomic_directory
from lerobot_temporalflow.flow.camera import mujoco_camera_calibration
from lerobot_temporalflow.shipped_configs import shipped_config
from lerobot_temporalflow.sim.aloha_scripted import SCRIPTS

EMBODIMENT = shipped_config("aloha_top.yaml")
FPS = 50  # gym_aloha.constants.FPS (DT = 0.02 s); LeRobot's AlohaEnvConfig.fps
DURATION = 400  # control steps per scripted demo: ACT's episode length, LeRobot's AlohaEnvConfig.episode_length
WIDTH, HEIGHT = 640, 480  # gym-aloha's observation size (the public datasets' top camera)
CAMERA = "top"
CAMERA_KEY = f"observation.images.{CAMERA}"
# lerobot/aloha_sim_* `names` of observation.state / action (gym_aloha.constants.JOINTS, "arm_" dropped)
MOTORS = [f"{side}_{j}" for side in ("left", "right") for j in
          ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]
RECORDING_META = "meta/aloha_recording.json"


@dataclass(frozen=True)
class AlohaTask:
    ee_xml: str  # gym_aloha/assets: the end-effector (mocap) variant the script drives
    joint_xml: str  # the joint-controlled variant lerobot-eval runs, replayed and recorded
    objects: tuple[str, ...]  # free joints of the objects, in gym-aloha's env_state order
    lerobot_task: str  # --env.task of lerobot-eval --env.type=aloha


TASKS = {
    "transfer_cube": AlohaTask("bimanual_viperx_end_effector_transfer_cube.xml", "bimanual_viperx_transfer_cube.xml",
                               ("red_box_joint",), "AlohaTransferCube-v0"),
    "insertion": AlohaTask("bimanual_viperx_end_effector_insertion.xml", "bimanual_viperx_insertion.xml",
                           ("red_peg_joint", "blue_socket_joint"), "AlohaInsertion-v0"),
}


def _task(name: str) -> AlohaTask:
    if name not in TASKS:
        raise ValueError(f"unknown ALOHA task {name!r}; scripted tasks: {sorted(TASKS)}")
    return TASKS[name]


def assets_dir() -> Path:
    from gym_aloha.constants import ASSETS_DIR

    return Path(ASSETS_DIR)


def instruction(task: str) -> str:
    """The prompt lerobot-eval gives a language-conditioned policy on this task (LeRobot's AlohaEnvConfig)."""
    from lerobot.envs.configs import AlohaEnvConfig

    return AlohaEnvConfig(task=_task(task).lerobot_task).sim_settings()["kwargs"]["instruction"]


def object_poses(task: str, seed: int) -> np.ndarray:
    """The objects' free-joint poses (7 each) that `gym_aloha.env.AlohaEnv.reset(seed=seed)` places."""
    from gym_aloha.utils import sample_box_pose, sample_insertion_pose

    if task == "transfer_cube":
        return sample_box_pose(seed)
    _task(task)
    return np.concatenate(sample_insertion_pose(seed))


# ----------------------------------------------------------------------------------------------- gym-aloha tasks
def load_triton_before_egl() -> None:
    """Import triton (torch._dynamo does, e.g. through LeRobot's dataset code) before dm_control loads EGL.

    Mesa's software EGL and triton each load their own LLVM; importing triton after dm_control has loaded EGL (its
    import does, with MUJOCO_GL=egl) segfaults the process (reproduced here: dm_control, a render, then
    `import triton` -> SIGSEGV); triton first works. Call it before the first gym-aloha / dm_control import."""
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def _physics(xml: str, fast_render: bool):
    load_triton_before_egl()
    from dm_control import mujoco

    physics = mujoco.Physics.from_xml_path(str(assets_dir() / xml))
    if fast_render:
        physics.model.vis.quality.offsamples = 0  # read when the offscreen buffer is made, at the first render
    return physics


def _place(physics, task: str, poses: np.ndarray) -> None:
    for i, joint in enumerate(_task(task).objects):
        a = physics.model.jnt_qposadr[physics.model.name2id(joint, "joint")]
        physics.data.qpos[a: a + 7] = poses[7 * i: 7 * i + 7]


def _ee_task(task: str, poses: np.ndarray):
    """gym-aloha's end-effector task, objects placed at `poses` (its own initialize_episode draws them from an
    unseeded RandomState) and no camera rendered (the script needs only poses)."""
    from dm_control.suite import base
    from gym_aloha.tasks.sim_end_effector import InsertionEndEffectorTask, TransferCubeEndEffectorTask

    parent = TransferCubeEndEffectorTask if task == "transfer_cube" else InsertionEndEffectorTask

    class SeededEndEffectorTask(parent):
        def initialize_episode(self, physics):
            self.initialize_robots(physics)
            _place(physics, task, poses)
            base.Task.initialize_episode(self, physics)

        def get_observation(self, physics):
            return collections.OrderedDict(
                qpos=self.get_qpos(physics), env_state=self.get_env_state(physics),
                mocap_pose_left=np.r_[physics.data.mocap_pos[0], physics.data.mocap_quat[0]],
                mocap_pose_right=np.r_[physics.data.mocap_pos[1], physics.data.mocap_quat[1]])

    return SeededEndEffectorTask()


def _joint_task(task: str, cameras: tuple[str, ...]):
    """gym-aloha's joint-controlled task (the one lerobot-eval steps) rendering only `cameras` at 640x480."""
    from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask

    parent = TransferCubeTask if task == "transfer_cube" else InsertionTask

    class RecordedJointTask(parent):
        def get_observation(self, physics):
            return collections.OrderedDict(
                qpos=self.get_qpos(physics), env_state=self.get_env_state(physics),
                images={c: physics.render(height=HEIGHT, width=WIDTH, camera_id=c) for c in cameras})

    return RecordedJointTask()


def _environment(physics, task_obj):
    from dm_control.rl import control
    from gym_aloha.constants import DT

    # as gym_aloha.env.AlohaEnv._make_env_task: the episode length is the caller's
    return control.Environment(physics, task_obj, float("inf"), control_timestep=DT, n_sub_steps=None,
                               flat_observation=False)


@dataclass
class ScriptedRollout:
    seed: int
    ee_success: bool  # the end-effector run reached reward 4
    success: bool  # the joint replay reached reward 4 (what is kept)
    ee_max_reward: float
    max_reward: float
    actions: np.ndarray  # (T, 14) joint actions of the replay
    frames: list = field(default_factory=list, repr=False)  # LeRobot frames of the replay (record only)


def scripted_rollout(task: str, seed: int, *, duration: int = DURATION, render: bool = False,
                     fast_render: bool = False) -> ScriptedRollout:
    """Script in the end-effector task, then replay its joint trajectory in the joint task (see module doc)."""
    load_triton_before_egl()
    import gym_aloha.tasks.sim as joint_sim
    from gym_aloha.constants import normalize_puppet_gripper_position
    from lerobot.sim.integrations.gym import canonical_observation

    spec = _task(task)
    poses = object_poses(task, seed)
    ee_physics = _physics(spec.ee_xml, False)
    # gym-aloha's welds (solimp .25 .25) are soft against the arms' joint frictionloss (30-60): the grippers trail the
    # mocap targets by 1.6-1.8 cm on average, up to 6 cm, and no scripted grasp holds (seed 0: both tasks reward 0;
    # seeds 0-2: 0/3 cube transfers, 0/3 insertions). With MuJoCo's default weld impedance (0.9 -> 0.95) they trail
    # by 1.7 mm (max 6 mm). Only the scripted run changes; the recorded replay is gym-aloha's own joint task.
    ee_physics.model.eq_solimp[:, :2] = (0.9, 0.95)
    env = _environment(ee_physics, _ee_task(task, poses))
    ts = env.reset()
    script = SCRIPTS[task](ts.observation["mocap_pose_left"], ts.observation["mocap_pose_right"],
                           ts.observation["env_state"], duration)
    joints, ee_rewards = [], []
    for k in range(duration):
        ts = env.step(script(k))
        q = ts.observation["qpos"].copy()
        # the replay commands the grippers as the script did (the EE task's ctrl, normalized back), not the opening
        # the fingers reached against the object: a grasp squeezes harder than its contact position
        ctrl = env.physics.data.ctrl
        q[6], q[13] = normalize_puppet_gripper_position(ctrl[0]), normalize_puppet_gripper_position(ctrl[2])
        joints.append(q)
        ee_rewards.append(ts.reward)
    actions = np.asarray(joints, dtype=np.float32)  # action t = where the EE run was after its step t

    joint_sim.BOX_POSE[0] = poses  # gym-aloha's joint tasks read the layout from this global at reset
    env = _environment(_physics(spec.joint_xml, fast_render), _joint_task(task, (CAMERA,) if render else ()))
    ts = env.reset()
    frames, rewards, prompt = [], [], instruction(task) if render else None
    for a in actions:
        if render:
            obs = canonical_observation({"pixels": dict(ts.observation["images"]), "agent_pos": ts.observation["qpos"]})
            frames.append({**obs, "action": a, "task": prompt})
        ts = env.step(a)
        rewards.append(ts.reward)
    return ScriptedRollout(seed, max(ee_rewards) == 4, max(rewards) == 4, float(max(ee_rewards)), float(max(rewards)),
                           actions, frames)


def dry_run(task: str, seeds, duration: int = DURATION) -> list[dict]:
    """Physics-only scripted rollouts (no camera): the success of the end-effector run and of its joint replay."""
    rows = []
    for s in seeds:
        r = scripted_rollout(task, s, duration=duration)
        rows.append({"seed": s, "ee_success": r.ee_success, "success": r.success, "ee_max_reward": r.ee_max_reward,
                     "max_reward": r.max_reward})
    return rows


# ----------------------------------------------------------------------------------------------- calibration
def top_camera_calibration(task: str = "transfer_cube") -> dict:
    """fovy, K and T_cam_from_base (OpenCV axes) of gym-aloha's `top` camera, read from the compiled joint-task model
    (flow.camera.mujoco_camera_calibration).

    The robot's frame is the world: the two arms' bases (`vx300s_left`, `vx300s_right`) are children of the world
    body. `top` is a targetbody camera, so its orientation exists only after MuJoCo's camlight pass."""
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(assets_dir() / _task(task).joint_xml))
    return mujoco_camera_calibration(m, CAMERA, WIDTH, HEIGHT)


def calibration_yaml_block() -> str:
    """The `camera:` block of configs/embodiments/aloha_top.yaml, read from gym-aloha's model."""
    return dump_embodiment({"camera": camera_entries(CAMERA_KEY, top_camera_calibration())})


# ----------------------------------------------------------------------------------------------- dataset
def dataset_features(video: bool = True) -> dict:
    return {
        CAMERA_KEY: {"dtype": "video" if video else "image", "shape": (HEIGHT, WIDTH, 3),
                     "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": (len(MOTORS),), "names": {"motors": list(MOTORS)}},
        "action": {"dtype": "float32", "shape": (len(MOTORS),), "names": {"motors": list(MOTORS)}},
    }


@dataclass
class RecordingReport:
    root: str
    task: str
    num_episodes: int = 0
    attempts: int = 0
    attempt_seeds: list = field(default_factory=list)
    attempt_success: list = field(default_factory=list)
    episode_seeds: list = field(default_factory=list)
    env_seconds: float = 0.0
    write_seconds: float = 0.0


def record(root, task: str = "transfer_cube", num_episodes: int = 10, seed: int = 0, *, duration: int = DURATION,
           max_attempts: int | None = None, video: bool = True, fast_render: bool = False, overwrite: bool = False,
           repo_id: str | None = None, progress: bool = True) -> RecordingReport:
    """`num_episodes` successful scripted demos of `task` into a new LeRobotDataset v3 at `root` (seeds seed,
    seed+1, ...; at most `max_attempts`, default 2 * num_episodes). A physics-only pass decides which seeds succeed,
    so only kept episodes pay for rendering."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    from lerobot_temporalflow.video_backend import choose_video_backend

    _task(task)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    root = Path(root).expanduser().resolve()
    max_attempts = max_attempts or 2 * num_episodes
    rep = RecordingReport(str(root), task)
    with atomic_directory(root, overwrite) as tmp:
        ds = LeRobotDataset.create(repo_id=repo_id or f"local/{root.name}", fps=FPS, root=tmp, robot_type="aloha",
                                   features=dataset_features(video), use_videos=video,
                                   video_backend=choose_video_backend())
        bar = tqdm(total=num_episodes, unit="ep", desc=f"aloha {task} demos", disable=not progress)
        for s in range(seed, seed + max_attempts):
            if rep.num_episodes == num_episodes:
                break
            t0 = time.perf_counter()
            ok = scripted_rollout(task, s, duration=duration).success  # physics only: cheap
            if ok:  # the same rollout again (deterministic), rendered
                r = scripted_rollout(task, s, duration=duration, render=True, fast_render=fast_render)
                if not r.success:
                    raise RuntimeError(f"seed {s}: the rendered replay failed where the physics-only one succeeded")
            rep.env_seconds += time.perf_counter() - t0
            rep.attempts += 1
            rep.attempt_seeds.append(s)
            rep.attempt_success.append(bool(ok))
            if not ok:
                continue
            t1 = time.perf_counter()
            for f in r.frames:
                ds.add_frame(f)
            ds.save_episode()
            rep.write_seconds += time.perf_counter() - t1
            rep.episode_seeds.append(s)
            rep.num_episodes += 1
            bar.update(1)
        bar.close()
        if rep.num_episodes < num_episodes:
            raise RuntimeError(f"{task}: only {rep.num_episodes}/{num_episodes} successful scripted episodes in "
                               f"{rep.attempts} attempts (seeds {rep.attempt_seeds})")
        ds.finalize()
        (tmp / RECORDING_META).write_text(json.dumps(
            {**asdict(rep), "seed": seed, "fps": FPS, "duration": duration, "fast_render": fast_render,
             "instruction": instruction(task), "lerobot_task": _task(task).lerobot_task}, indent=1))
    return rep


def label(root, embodiment_yaml=None, **kwargs):
    """label_dataset with configs/embodiments/aloha_top.yaml (both arms, one link-id space, the `top` camera)."""
    from lerobot_temporalflow.data.labelling import label_dataset

    return label_dataset(Path(root), embodiment_yaml or EMBODIMENT, **kwargs)


# ----------------------------------------------------------------------------------------------- CLI
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lerobot_temporalflow.sim.aloha", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="record scripted demonstrations as a LeRobotDataset v3")
    r.add_argument("--root", required=True, type=Path)
    r.add_argument("--task", default="transfer_cube", choices=sorted(TASKS))
    r.add_argument("--num-episodes", type=int, required=True, help="successful episodes to keep")
    r.add_argument("--seed", type=int, default=0, help="first seed; attempts use seed, seed+1, ...")
    r.add_argument("--max-attempts", type=int, default=None)
    r.add_argument("--duration", type=int, default=DURATION, help="control steps per demo (50 Hz)")
    r.add_argument("--images", action="store_true", help="store PNG frames instead of video")
    r.add_argument("--fast-render", action="store_true",
                   help="no 4x multisampling (faster renders; edges differ from gym-aloha's)")
    r.add_argument("--overwrite", action="store_true")
    r.add_argument("--label", action="store_true", help="label with configs/embodiments/aloha_top.yaml afterwards")
    r.add_argument("--no-progress", action="store_true")
    d = sub.add_parser("dry-run", help="physics-only scripted success over seeds (writes nothing)")
    d.add_argument("--task", default="transfer_cube", choices=sorted(TASKS))
    d.add_argument("--num-episodes", type=int, default=20)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--duration", type=int, default=DURATION)
    sub.add_parser("calibration", help="print the top camera block of aloha_top.yaml, read from gym-aloha's model")
    a = p.parse_args(argv)
    if a.cmd == "calibration":
        print(calibration_yaml_block(), end="")
        return 0
    if a.cmd == "dry-run":
        rows = dry_run(a.task, range(a.seed, a.seed + a.num_episodes), a.duration)
        print(json.dumps({"task": a.task, "success": f"{sum(r['success'] for r in rows)}/{len(rows)}",
                          "ee_success": f"{sum(r['ee_success'] for r in rows)}/{len(rows)}", "episodes": rows}, indent=1))
        return 0
    from lerobot_temporalflow.video_backend import announce_video_backend

    announce_video_backend()
    rep = record(a.root, a.task, a.num_episodes, a.seed, duration=a.duration, max_attempts=a.max_attempts,
                 video=not a.images, fast_render=a.fast_render, overwrite=a.overwrite, progress=not a.no_progress)
    print(json.dumps(asdict(rep), indent=1))
    if a.label:
        print(label(a.root))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
