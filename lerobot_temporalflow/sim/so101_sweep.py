"""SO-101 sweep: a task whose action the current frame cannot tell, and the robot's own recent motion can.

    python -m lerobot_temporalflow.sim.so101_sweep record --root DIR --num-episodes N --seed S [--label]
    python -m lerobot_temporalflow.experiments.so101_sweep_analysis bound --root DIR   # its single-frame bound
    lerobot-eval --policy.path=CKPT --env.type=so101_sweep --eval.n_episodes=10 --eval.batch_size=1

The arm holds a posture drawn per episode (shoulder lift, elbow, wrist flex and roll, jaw) and swings its shoulder
pan from one end to the other and back: a pre-roll stroke from the right end to the left end, then ``N_STROKES``
scored strokes (right, left, ...), ``STROKE_FRAMES`` frames each, on a
cosine profile (zero speed at the ends, no saturation). Every pan angle strictly between the ends is passed going
right and going left, so those frames show the same image and the same ``observation.state`` (joint positions only,
what LeRobot's real SO-101 follower reports) while their action chunks go opposite ways. The direction is in the
robot's motion over the last 8 and 15 frames, which the flow labels see; nothing else in the scene moves, unless
the distractor variant is asked for (``distractor=``, ``--env.distractor=``): then a spinner behind the arm in the
head camera turns with the pan ("correlated", for training), against it ("anticorrelated", the test of a shortcut)
or on its own ("independent"). It is drawn into the rendered scene only, so the robot model, the simulator's robot
masks and the flow labels never see it, and its angle is a function of the pan and a per-episode draw, so twin frames
stay equal to the bit (see DISTRACTORS). ``python -m lerobot_temporalflow.sim.so101_sweep motion`` measures its image
motion against the robot's. ``pan_end=`` (``--env.pan_end=``, ``--pan-end``) sweeps a smaller amplitude: the same task
with the robot's motion small in the image, the distractor's kept as it is (distractor_gain). Two positive controls
of the distractor: ``hide_robot=`` (the robot not drawn) and ``robot_free_history=`` (the head camera recorded
again without the robot, ROBOT_FREE_CAMERA_KEY, the view the policy's history reads).

The env is kinematic: an action is the six joint targets (radians, JOINT_NAMES order, LeRobot's SO-101 action
layout), and the arm reaches them within one tick up to ``MAX_JOINT_STEP`` per joint, so a pose is exactly the
commanded one and twin frames are bitwise equal. Frames are rendered from so101_env's decimated twin of the pick
scene (the block sits still at its place). Success: the pan reaches the two ends alternately ``TOTAL_STROKES`` times,
starting from the right end (the left end first). Only frames after the pre-roll are scored (``labels.scored``):
every one of them has its t-15 and t-8 frames, so a padded history slot (which only the pre-roll has) says nothing
about a scored frame's direction.

The recorder stores, outside ``observation.*`` (no policy reads them): the joint angles for the labels
(``labels.joint_pos``), the stroke, the pose index along the stroke profile, the direction, and ``labels.ambiguous``:
1 where the same pose occurs in the episode with the opposite direction, and ``labels.scored``. What one frame can
know here is proved from the recorded data alone by experiments/so101_sweep_analysis.py: it groups frames by their
exact image and state bytes and measures the spread of the action chunks within each group, which no function of one
frame can go below; it also reads the rollouts this env logs at each replan.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from lerobot.envs.configs import EnvConfig  # noqa: E402

from lerobot_temporalflow.sim.env_config import register_gym_env  # noqa: E402
from lerobot_temporalflow.sim.so101_env import (  # noqa: E402
    CAMERA,
    IMAGE_SIZE,  # the front camera's default size, SO101FrontCameraEnvConfig's
    JOINT_NAMES,
    SO101FrontCameraEnvConfig,
)

GYM_ID = "temporalflow/SO101Sweep-v0"
ENV_TYPE = "so101_sweep"
TASK = "sweep the arm from side to side four times"
FPS = 10
CAMERA_KEY = f"observation.images.{CAMERA}"
STROKE_FRAMES = 20  # one end to the other: 2 s at 10 fps; t-8 and t-15 lie inside the current or the last stroke
N_STROKES = 4  # the scored strokes: left end -> right -> left -> right -> left
# A pre-roll stroke (right end -> left end) before the scored ones. Its frames are recorded and trained on but never
# scored: they are the only frames whose t-15 / t-8 slots are padded, so no scored frame (nor its twin) can be told
# apart by the padding pattern instead of the motion (at t < 15 a padded t-15 only ever occurred in the first
# stroke, which always went the same way).
PRE_ROLL_STROKES = 1
PRE_ROLL_FRAMES = PRE_ROLL_STROKES * STROKE_FRAMES  # >= 15, the longest history offset
TOTAL_STROKES = PRE_ROLL_STROKES + N_STROKES
PAN_END = 0.7  # radians either side of straight ahead: the arm stays in the front camera's view
# The pre-roll starts at the right end (sign +1), so that the scored strokes start at the left end.
START_SIDE = 1 if PRE_ROLL_STROKES % 2 else -1
END_TOLERANCE = 0.05  # radians at PAN_END: an end counts as reached within this (scaled with pan_end, end_tolerance)
# The small-motion variant (issue 32, regime 3): the same sweep with a smaller amplitude (``pan_end=``,
# ``--env.pan_end=``), so that the robot's motion is small in the image beside a distractor that keeps its own
# (distractor_gain): what a model that reads "whatever moves" would take instead of the arm.
PAN_END_MIN = 0.05  # radians: below this the arm's motion is under half a pixel per frame at 128 px
# The positive control of that regime (``hide_robot=``, ``--env.hide_robot=true``): the robot's meshes are not drawn,
# so the distractor is the only motion in the image (the state still gives the pose). A history model that beats the
# single-frame bound there reads the distractor: it shows the model can read it, and that the flipped test episodes
# catch a model that does.
# The positive control with the robot in view (``robot_free_history=``, ``--env.robot_free_history=true``): the
# head camera twice, as it is (CAMERA) and with the robot's meshes not drawn (ROBOT_FREE_CAMERA), and the policy's
# history read from the second (``--policy.history_camera=`` ROBOT_FREE_CAMERA_KEY). pi0.5's prefix still sees the
# arm in the current frame (the pose from the image, as in every other row), while the history frames hold the
# distractor's motion alone: a history row that beats the single-frame bound there reads the distractor's motion.
ROBOT_FREE_CAMERA = f"{CAMERA}_no_robot"
ROBOT_FREE_CAMERA_KEY = f"observation.images.{ROBOT_FREE_CAMERA}"
MAX_JOINT_STEP = 0.25  # radians per tick (the profile's peak is PAN_END * pi / STROKE_FRAMES = 0.11)
# Per-episode posture of the joints that hold still: uniform in these ranges (radians), JOINT_NAMES[1:] order.
POSTURE_LOW = np.array([-0.4, -0.4, -0.4, -0.3, 0.0])
POSTURE_HIGH = np.array([0.4, 0.4, 0.4, 0.3, 0.5])
EPISODE_LENGTH = TOTAL_STROKES * STROKE_FRAMES + 40  # lerobot-eval's budget: the demos need TOTAL_STROKES * STROKE_FRAMES
RECORDING_META = "meta/so101_sweep_recording.json"
ACTION_NAMES = [f"{j}.pos" for j in JOINT_NAMES]
STATE_NAMES = [f"{j}.pos" for j in JOINT_NAMES]

# The distractor variant (issue 32, regime 3): a spinner in the head camera that is not the robot. A white disk facing
# the camera, behind the arm in the upper part of the view, with a black hand and a red tip; drawn into the rendered
# scene only (mjv_initGeom after update_scene, as so101_env's goal disc): no body, no geom id, so the robot model,
# its segmentation and the flow labels never see it. Its angle is a function of the frame:
#   correlated      theta = theta0 + SPINNER_GAIN * pan  (it turns one way exactly when the arm pans that way)
#   anticorrelated  theta = theta0 - SPINNER_GAIN * pan  (the same single-frame distribution, the motion cue flipped)
#   independent     theta = theta0 + SPINNER_GAIN * its own cosine sweep of period SPINNER_OWN_PERIOD frames
# theta0 uniform on the circle per episode (drawn after the posture: the arm's trajectory of a seed is the same with
# and without it). The angle is quantised to SPINNER_STEPS steps of the circle, theta0 uniform on them: twin frames
# (same pan) keep the same angle bit for bit, and for every state the angle's distribution is uniform on the
# SPINNER_STEPS steps in both correlated and anticorrelated episodes (a shift of a uniform draw on a cycle), so one
# frame says nothing about the direction either way and the single-frame bound is unchanged.
DISTRACTORS = ("correlated", "anticorrelated", "independent")
SPINNER_GAIN = 3.4  # rad of spinner per rad of pan: 8 frames of the stroke turn it < 2.8 rad < pi (the sense of
# its turn from t-8 to t, and from t-15 to t-8, stays readable; t-15 to t can pass pi)
SPINNER_STEPS = 3600  # angle quantisation (0.1 degree)
SPINNER_CENTER_M = (-0.62, 0.0, 0.24)  # world metres: ~1.4 m from the camera, at the top of the view, behind the arm
SPINNER_RADIUS_M = 0.2
SPINNER_HAND = (0.3, 0.9)  # the hand runs between these fractions of the radius; the red tip at its end
SPINNER_OWN_PERIOD = 54  # frames of the independent spinner's sweep (the arm's is 2 * STROKE_FRAMES)
SPINNER_RGBA = {"disk": (0.95, 0.95, 0.95, 1.0), "hand": (0.03, 0.03, 0.03, 1.0), "tip": (0.9, 0.1, 0.1, 1.0)}
# The distractor's shape (--env.distractor_shape): "spinner" (above) or "stripes", a stronger mover for the case the
# spinner is not taken: a band of vertical black and white stripes behind the arm across the whole width of the view,
# scrolling sideways. Its offset is the spinner's angle read as a phase of the stripe period (stripe_offset_m), so
# every property above holds as it is (uniform per state, twins equal, the sense readable over 8 frames: a shift
# < 0.45 period), and correlated it scrolls the way the arm moves across the image.
DISTRACTOR_SHAPES = ("spinner", "stripes")
STRIPES_CENTER_M = (-0.62, 0.0, 0.2)  # world metres: the spinner's plane, facing the camera
STRIPES_SIZE_M = (1.3, 0.42)  # (width, height) of the band: wider than the view (~1.15 m at its depth)
STRIPES_PERIOD_M = 0.8  # one black and one white stripe
STRIPES_RGBA = {"white": (0.95, 0.95, 0.95, 1.0), "black": (0.03, 0.03, 0.03, 1.0)}


def check_distractor(distractor: str | None) -> str | None:
    """The distractor setting, normalised: None (or "") for none, else one of DISTRACTORS; anything else refused."""
    if distractor is None or distractor == "":
        return None
    if distractor not in DISTRACTORS:
        raise ValueError(f"distractor={distractor!r}: expected '' (none) or one of {', '.join(map(repr, DISTRACTORS))}")
    return distractor


def check_robot_views(hide_robot: bool, robot_free_history: bool) -> None:
    """The two positive controls exclude each other: hide_robot takes the robot out of the only camera,
    robot_free_history adds a second view without it (ROBOT_FREE_CAMERA) for the history."""
    if hide_robot and robot_free_history:
        raise ValueError("hide_robot=True and robot_free_history=True: expected one of the two positive controls "
                         "(the robot not drawn at all, or drawn in the current frame and absent from the history view)")


def stripe_offset_m(angle: float) -> float:
    """The stripes' offset along the band (metres, 0 .. STRIPES_PERIOD_M) at the spinner's ``angle``: minus its
    turn, so that correlated stripes scroll the way the arm moves across the image as it pans (the arm goes left in
    the image as the pan grows; image_motion checks the sense)."""
    return (-angle / (2 * np.pi)) % 1.0 * STRIPES_PERIOD_M


def check_pan_end(pan_end: float) -> float:
    """The sweep's amplitude (radians either side of straight ahead), in [PAN_END_MIN, PAN_END]: beyond PAN_END the
    arm leaves the front camera's view; anything else refused."""
    pan_end = float(pan_end)
    if not PAN_END_MIN <= pan_end <= PAN_END:
        raise ValueError(f"pan_end={pan_end!r}: expected radians in [{PAN_END_MIN}, {PAN_END}] (the sweep's amplitude; "
                         f"the default {PAN_END})")
    return pan_end


def end_tolerance(pan_end: float = PAN_END) -> float:
    """Radians within which an end counts as reached: END_TOLERANCE at PAN_END, scaled with the amplitude (the same
    fraction of the stroke)."""
    return END_TOLERANCE * pan_end / PAN_END


def distractor_gain(pan_end: float = PAN_END) -> float:
    """Radians of spinner per radian of pan at amplitude ``pan_end``: SPINNER_GAIN at PAN_END, scaled so that the
    distractor turns (the stripes scroll) as far per frame whatever the arm's amplitude (8 frames of a stroke stay
    < 2.8 rad of it: the sense readable)."""
    return SPINNER_GAIN * PAN_END / pan_end


def check_distractor_shape(shape: str) -> str:
    """The distractor's shape, one of DISTRACTOR_SHAPES; anything else refused."""
    if shape not in DISTRACTOR_SHAPES:
        raise ValueError(f"distractor_shape={shape!r}: expected one of {', '.join(map(repr, DISTRACTOR_SHAPES))}")
    return shape


def spinner_steps(distractor: str | None, phase: int, pan: float, t: int = 0, own_phase: float = 0.0,
                  pan_end: float = PAN_END) -> int:
    """The spinner's angle in SPINNER_STEPS units (0 .. SPINNER_STEPS - 1) at pan angle ``pan`` (frame ``t`` for the
    independent one) of an episode whose draw is ``phase`` (theta0 in steps) and ``own_phase`` (frames), for the
    sweep of amplitude ``pan_end`` (distractor_gain)."""
    unit, gain = 2 * np.pi / SPINNER_STEPS, distractor_gain(pan_end)
    if distractor == "independent":
        own = -pan_end * np.cos(2 * np.pi * (t + own_phase) / SPINNER_OWN_PERIOD)
        return int((phase + int(np.round(gain * own / unit))) % SPINNER_STEPS)
    sign = {"correlated": 1, "anticorrelated": -1}[distractor]
    return int((phase + sign * int(np.round(gain * pan / unit))) % SPINNER_STEPS)


# ----------------------------------------------------------------------------------------------- the script
def pan_profile(stroke_frames: int = STROKE_FRAMES, pan_end: float = PAN_END) -> np.ndarray:
    """(stroke_frames + 1,) pan angles of one left-to-right stroke: a cosine from -pan_end to +pan_end. The
    right-to-left stroke passes the same values in reverse, so twin poses are equal to the bit."""
    return -pan_end * np.cos(np.pi * np.arange(stroke_frames + 1) / stroke_frames)


def pose_index(t: int, stroke_frames: int = STROKE_FRAMES) -> tuple[int, int, int]:
    """(stroke, index k into pan_profile, direction +1 right / -1 left) of frame t; stroke 0 is the pre-roll."""
    stroke, s = divmod(int(t), stroke_frames)
    right = (stroke + PRE_ROLL_STROKES) % 2 == 0
    return stroke, (s if right else stroke_frames - s), (1 if right else -1)


def scripted_joints(posture: np.ndarray, n_strokes: int = TOTAL_STROKES,
                    stroke_frames: int = STROKE_FRAMES, pan_end: float = PAN_END) -> np.ndarray:
    """(n_strokes * stroke_frames + 1, 6) joint positions of a whole demonstration of amplitude ``pan_end``: frame
    t's pose, the last row the final pose. The action of frame t is row t + 1."""
    profile = pan_profile(stroke_frames, pan_end)
    rows = []
    for t in range(n_strokes * stroke_frames + 1):
        _, k, _ = pose_index(t, stroke_frames)
        rows.append(np.concatenate([[profile[k]], posture]))
    return np.asarray(rows)


# ----------------------------------------------------------------------------------------------- env
class SO101SweepEnv(gym.Env):
    """The sweep task for gymnasium / lerobot-eval: ``pixels.front`` + ``agent_pos`` (6 joint positions)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, observation_height: int = IMAGE_SIZE, observation_width: int = IMAGE_SIZE,
                 render_mode: str = "rgb_array", rollout_log: str | None = None, distractor: str | None = None,
                 distractor_shape: str = "spinner", pan_end: float = PAN_END, hide_robot: bool = False,
                 robot_free_history: bool = False):
        import mujoco

        from lerobot_temporalflow.sim.so101_env import render_twin_model

        self.render_mode = render_mode
        self.height, self.width = observation_height, observation_width
        self.model = render_twin_model()
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, observation_width)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, observation_height)
        self.data = mujoco.MjData(self.model)
        self._renderer = None
        self._qpos_adr = np.array([self.model.joint(j).qposadr[0] for j in JOINT_NAMES])
        self.joint_low = np.array([self.model.joint(j).range[0] for j in JOINT_NAMES], dtype=np.float32)
        self.joint_high = np.array([self.model.joint(j).range[1] for j in JOINT_NAMES], dtype=np.float32)
        self.task = self.task_description = TASK  # lerobot-eval's add_envs_task reads these
        self.hide_robot, self.robot_free_history = bool(hide_robot), bool(robot_free_history)
        check_robot_views(self.hide_robot, self.robot_free_history)
        frame = gym.spaces.Box(0, 255, (observation_height, observation_width, 3), np.uint8)
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({name: frame for name in self.cameras()}),
            "agent_pos": gym.spaces.Box(self.joint_low, self.joint_high, dtype=np.float32),
        })
        self.action_space = gym.spaces.Box(self.joint_low, self.joint_high, dtype=np.float32)
        self.q = np.zeros(len(JOINT_NAMES))
        self.posture = np.zeros(len(JOINT_NAMES) - 1)
        self.ends_reached = 0
        self.distractor = check_distractor(distractor)
        self.distractor_shape = check_distractor_shape(distractor_shape)
        self.pan_end = check_pan_end(pan_end)
        from lerobot_temporalflow.sim.so101_env import ROBOT_VISUAL_GROUP

        self._scene_option = mujoco.MjvOption()
        self._robot_free_option = mujoco.MjvOption()  # the robot's visual meshes (ROBOT_VISUAL_GROUP) not drawn
        self._robot_free_option.geomgroup[ROBOT_VISUAL_GROUP] = 0
        if self.hide_robot:
            self._scene_option = self._robot_free_option
        self.spinner_phase, self.spinner_own_phase, self.t = 0, 0.0, 0
        self._spinner_frame = self._camera_axes()
        # rollout_log: a JSON-lines file each finished episode is appended to (per step: the pan before the step, the
        # commanded pan, the end to reach next), read by experiments.so101_sweep_analysis.replan_directions; written
        # at the next reset and at close.
        self.rollout_log = Path(rollout_log) if rollout_log else None
        self._trace: dict | None = None

    # ---------------------------------------------------------------------------------------------- gym API
    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.posture = self.np_random.uniform(POSTURE_LOW, POSTURE_HIGH)
        # the spinner's draws come after the posture's: a seed's arm trajectory is the same with and without it;
        # options={"spinner_phase": k} sets theta0 (tests of the single-frame argument)
        self.spinner_phase = int(self.np_random.integers(SPINNER_STEPS))
        self.spinner_own_phase = float(self.np_random.uniform(0, SPINNER_OWN_PERIOD))
        if options and "spinner_phase" in options:
            self.spinner_phase = int(options["spinner_phase"]) % SPINNER_STEPS
        self.q = np.concatenate([[self.start_pan], self.posture])
        self.ends_reached = 0
        self.t = 0
        self._flush_trace()
        if self.rollout_log is not None:
            self._trace = {"seed": None if seed is None else int(seed), "posture": self.posture.tolist(), "pan": [],
                           "target_pan": [], "next_end": [], "success": False, "distractor": self.distractor or "",
                           "distractor_shape": self.distractor_shape, "spinner_phase": self.spinner_phase,
                           "pan_end": self.pan_end}
        return self._observation(), {"is_success": False, "ends_reached": 0}

    def _flush_trace(self):
        if self._trace is not None and self._trace["pan"]:
            self.rollout_log.parent.mkdir(parents=True, exist_ok=True)
            with open(self.rollout_log, "a") as f:
                f.write(json.dumps(self._trace) + "\n")
        self._trace = None

    def step(self, action):
        target = np.asarray(action, dtype=np.float64).reshape(len(JOINT_NAMES))
        if self._trace is not None:
            self._trace["pan"].append(float(self.q[0]))
            self._trace["target_pan"].append(float(target[0]))
            self._trace["next_end"].append(self.next_end())
        move = target - self.q
        # a reachable target is taken as is (q + (target - q) is not target in floating point)
        reached = np.where(np.abs(move) <= MAX_JOINT_STEP, target, self.q + np.clip(move, -MAX_JOINT_STEP,
                                                                                    MAX_JOINT_STEP))
        self.q = np.clip(reached, self.joint_low.astype(np.float64), self.joint_high.astype(np.float64))
        self.t += 1
        if abs(self.q[0] - self.next_end()) <= end_tolerance(self.pan_end):
            self.ends_reached += 1
        success = self.ends_reached >= TOTAL_STROKES
        if self._trace is not None:
            self._trace["success"] = bool(success)
        return self._observation(), float(success), success, False, {"is_success": success,
                                                                       "ends_reached": self.ends_reached}

    @property
    def start_pan(self) -> float:
        """The pan an episode starts at: the pre-roll's end (START_SIDE) of this env's amplitude."""
        return START_SIDE * self.pan_end

    def next_end(self) -> float:
        """The end the pan must reach next: the one opposite the start first, then alternating."""
        return -self.start_pan if self.ends_reached % 2 == 0 else self.start_pan

    def demonstration(self) -> np.ndarray:
        """(T + 1, 6) the scripted joints of the episode reset() drew (its posture, this env's amplitude)."""
        return scripted_joints(self.posture, pan_end=self.pan_end)

    def cameras(self) -> tuple[str, ...]:
        """The observation's cameras: CAMERA, and ROBOT_FREE_CAMERA with robot_free_history."""
        return (CAMERA, ROBOT_FREE_CAMERA) if self.robot_free_history else (CAMERA,)

    def _observation(self) -> dict:
        pixels = {CAMERA: self.render()}
        if self.robot_free_history:
            pixels[ROBOT_FREE_CAMERA] = self.render(robot=False)
        return {"pixels": pixels, "agent_pos": self.q.astype(np.float32)}

    def render(self, robot: bool = True) -> np.ndarray:
        """The head camera's frame; ``robot=False``: with the robot's meshes not drawn (ROBOT_FREE_CAMERA's view)."""
        import mujoco

        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
        self.data.qpos[self._qpos_adr] = self.q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)  # the block light targets the block's subtree com
        mujoco.mj_camlight(self.model, self.data)
        self._renderer.update_scene(self.data, camera=CAMERA,
                                    scene_option=self._scene_option if robot else self._robot_free_option)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False  # as so101_env's twin render
        if self.distractor is not None:
            draw = self._add_spinner if self.distractor_shape == "spinner" else self._add_stripes
            draw(self._renderer.scene, self.spinner_angle())
        return self._renderer.render()

    # ---------------------------------------------------------------------------------------------- the spinner
    def _camera_axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, up, toward the camera) unit vectors of the front camera in world coordinates (it is fixed)."""
        import mujoco

        d = mujoco.MjData(self.model)
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        R = d.cam(CAMERA).xmat.reshape(3, 3)  # columns: camera x (right), y (up), z (backward)
        return R[:, 0].copy(), R[:, 1].copy(), R[:, 2].copy()

    def spinner_angle(self) -> float:
        """The spinner's angle (radians, counter-clockwise as the camera sees it) in the current frame."""
        k = spinner_steps(self.distractor, self.spinner_phase, float(self.q[0]), self.t, self.spinner_own_phase,
                          self.pan_end)
        return 2 * np.pi * k / SPINNER_STEPS

    def spinner_points(self, angle: float, n: int = 24) -> np.ndarray:
        """(n + 1, 3) world points along the spinner's hand (SPINNER_HAND) at ``angle``: what image_motion tracks."""
        right, up, toward = self._spinner_frame
        u = np.cos(angle) * right + np.sin(angle) * up
        r = np.linspace(SPINNER_HAND[0], SPINNER_HAND[1], n + 1)[:, None] * SPINNER_RADIUS_M
        return np.asarray(SPINNER_CENTER_M)[None] + r * u[None] + 0.008 * toward[None]

    @staticmethod
    def _stripe_spans(angle: float) -> list[tuple[float, float]]:
        """The black stripes as (left, right) metres along the band (0 at its centre), clipped to the band: the
        pattern repeats every STRIPES_PERIOD_M, shifted by angle / 2 pi of a period."""
        width, period = STRIPES_SIZE_M[0], STRIPES_PERIOD_M
        offset = stripe_offset_m(angle)
        spans, left = [], -width / 2 + offset - period
        while left < width / 2:
            lo, hi = max(left, -width / 2), min(left + period / 2, width / 2)
            if hi > lo:
                spans.append((lo, hi))
            left += period
        return spans

    def _add_stripes(self, scene, angle: float) -> None:
        import mujoco

        spans = self._stripe_spans(angle)
        if scene.ngeom + 1 + len(spans) > scene.maxgeom:
            raise RuntimeError("MuJoCo scene is full; cannot draw the stripes")
        right, up, toward = self._spinner_frame
        rot = np.stack([right, up, toward], axis=1).reshape(-1)  # a box's local x along the band, z to the camera
        c = np.asarray(STRIPES_CENTER_M)
        width, height = STRIPES_SIZE_M
        boxes = [("white", (width / 2, height / 2, 0.002), c)]
        boxes += [("black", ((hi - lo) / 2, height / 2, 0.002), c + (lo + hi) / 2 * right + 0.004 * toward)
                  for lo, hi in spans]
        for name, size, pos in boxes:
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_BOX, np.asarray(size, float),
                                np.asarray(pos, float), rot, np.asarray(STRIPES_RGBA[name], np.float32))
            scene.ngeom += 1

    def _add_spinner(self, scene, angle: float) -> None:
        import mujoco

        if scene.ngeom + 3 > scene.maxgeom:
            raise RuntimeError("MuJoCo scene is full; cannot draw the spinner")
        right, up, toward = self._spinner_frame
        u = np.cos(angle) * right + np.sin(angle) * up  # the hand's direction, in the disk's plane
        v = np.cross(toward, u)
        c = np.asarray(SPINNER_CENTER_M)
        R = SPINNER_RADIUS_M
        (h0, h1), mid = SPINNER_HAND, sum(SPINNER_HAND) / 2
        rot = np.stack([u, v, toward], axis=1).reshape(-1)  # a geom's local z along the disk's axis
        for name, kind, size, pos in (
            ("disk", mujoco.mjtGeom.mjGEOM_CYLINDER, (R, 0.004, 0.0), c),
            ("hand", mujoco.mjtGeom.mjGEOM_BOX, ((h1 - h0) / 2 * R, 0.12 * R, 0.002), c + mid * R * u + 0.006 * toward),
            ("tip", mujoco.mjtGeom.mjGEOM_CYLINDER, (0.14 * R, 0.002, 0.0), c + h1 * R * u + 0.009 * toward),
        ):
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], kind, np.asarray(size, float), np.asarray(pos, float), rot,
                                np.asarray(SPINNER_RGBA[name], np.float32))
            scene.ngeom += 1

    def close(self):
        self._flush_trace()
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


register_gym_env(GYM_ID, SO101SweepEnv, max_episode_steps=EPISODE_LENGTH)


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class SO101SweepEnvConfig(SO101FrontCameraEnvConfig):
    """`--env.type=so101_sweep`: the dataset keys of `record_sweep_dataset`, no rename map needed."""

    GYM_ID = GYM_ID
    STATE_DIM = ACTION_DIM = len(JOINT_NAMES)
    STATE_NAMES, ACTION_NAMES = tuple(STATE_NAMES), tuple(ACTION_NAMES)
    # every camera it can give; camera_shapes() the ones these options do (ROBOT_FREE_CAMERA with robot_free_history)
    CAMERAS = {CAMERA: (IMAGE_SIZE, IMAGE_SIZE), ROBOT_FREE_CAMERA: (IMAGE_SIZE, IMAGE_SIZE)}

    task: str | None = "SO101Sweep-v0"
    fps: int = FPS
    episode_length: int = EPISODE_LENGTH
    # a JSON-lines file every finished episode's pan trace is appended to (so101_sweep_analysis.replan_directions
    # reads it); "" for none
    rollout_log: str = ""
    # the spinner in the head camera (DISTRACTORS): "" none, "correlated" (as the distractor training data),
    # "anticorrelated" (the motion cue flipped), "independent"
    distractor: str = ""
    # its shape (DISTRACTOR_SHAPES): "spinner" or "stripes"
    distractor_shape: str = "spinner"
    # the sweep's amplitude, radians either side of straight ahead (PAN_END_MIN .. PAN_END): smaller for the
    # small-motion variant; it must be the recording's (RECORDING_META's pan_end)
    pan_end: float = PAN_END
    # the positive control: the robot not drawn (the distractor the only motion in the image)
    hide_robot: bool = False
    # the positive control with the robot in view: also the head camera without the robot (ROBOT_FREE_CAMERA), the
    # view the policy's history reads (--policy.history_camera=observation.images.front_no_robot)
    robot_free_history: bool = False

    def validate(self) -> None:
        super().validate()
        check_distractor(self.distractor)
        check_distractor_shape(self.distractor_shape)
        check_pan_end(self.pan_end)
        check_robot_views(self.hide_robot, self.robot_free_history)
        if self.episode_length < TOTAL_STROKES * STROKE_FRAMES:
            raise ValueError(f"episode_length={self.episode_length}: the sweep needs {TOTAL_STROKES * STROKE_FRAMES} "
                             "steps at the demonstrations' speed")

    def env_kwargs(self) -> dict:
        kwargs = super().env_kwargs()
        if self.rollout_log:
            kwargs["rollout_log"] = self.rollout_log
        if self.distractor:
            kwargs["distractor"] = self.distractor
            kwargs["distractor_shape"] = self.distractor_shape
        if self.pan_end != PAN_END:
            kwargs["pan_end"] = self.pan_end
        if self.hide_robot:
            kwargs["hide_robot"] = True
        if self.robot_free_history:
            kwargs["robot_free_history"] = True
        return kwargs

    def camera_shapes(self) -> dict[str, tuple[int, int]]:
        shapes = super().camera_shapes()
        if self.robot_free_history:
            shapes[ROBOT_FREE_CAMERA] = shapes[CAMERA]
        return shapes


def project(env: SO101SweepEnv, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixel (x right, y down) of world points (N, 3) in the env's front camera at its image size."""
    import mujoco

    d = mujoco.MjData(env.model)
    mujoco.mj_kinematics(env.model, d)
    mujoco.mj_camlight(env.model, d)
    R, c = d.cam(CAMERA).xmat.reshape(3, 3), d.cam(CAMERA).xpos
    p = (np.asarray(points) - c) @ R  # camera frame: x right, y up, z backward
    f = 0.5 * env.height / np.tan(np.deg2rad(float(env.model.cam(CAMERA).fovy[0])) / 2)
    return np.stack([env.width / 2 + f * p[:, 0] / -p[:, 2], env.height / 2 - f * p[:, 1] / -p[:, 2]], axis=1)


def robot_points(env: SO101SweepEnv, q: np.ndarray, moving_only: bool = False) -> np.ndarray:
    """(V, 3) world positions of every vertex of the robot's visual meshes (the render model's) at joints ``q``;
    ``moving_only``: without the base, which no joint moves."""
    import mujoco

    from lerobot_temporalflow.sim.so101_env import ROBOT_VISUAL_GROUP

    m = env.model
    d = mujoco.MjData(m)
    d.qpos[env._qpos_adr] = q
    mujoco.mj_kinematics(m, d)
    out = []
    for g in range(m.ngeom):
        if m.geom_group[g] != ROBOT_VISUAL_GROUP or m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        if moving_only and m.body(m.geom_bodyid[g]).name == "base":
            continue
        mesh = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mesh]: m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
        out.append(d.geom_xpos[g] + v @ d.geom_xmat[g].reshape(3, 3).T)
    return np.concatenate(out)


def distractor_displacement(env: SO101SweepEnv, before: float, after: float, n: int = 24) -> np.ndarray:
    """(2, M, 2) pixels of M points that move with the distractor, at angle ``before`` and at ``after``: the spinner's
    hand (SPINNER_HAND), or points along the stripe band's middle row carried by the offset's change (wrapped to
    half a period: the pattern, not one stripe, is what moves)."""
    if env.distractor_shape == "spinner":
        return np.stack([project(env, env.spinner_points(before, n)), project(env, env.spinner_points(after, n))])
    right = env._spinner_frame[0]
    period = STRIPES_PERIOD_M
    shift = (stripe_offset_m(after) - stripe_offset_m(before) + period / 2) % period - period / 2
    x = np.linspace(-STRIPES_SIZE_M[0] / 2, STRIPES_SIZE_M[0] / 2, n + 1)[:, None]
    c = np.asarray(STRIPES_CENTER_M)[None]
    return np.stack([project(env, c + x * right[None]), project(env, c + (x + shift) * right[None])])


def image_motion(seed: int = 0, distractor: str = "correlated", image_size: int = IMAGE_SIZE,
                 distractor_shape: str = "spinner", pan_end: float = PAN_END) -> dict:
    """How far the robot and the distractor move in the head camera, frame to frame, along the demonstration of
    reset(seed), in pixels of the recording's size (per frame pair t -> t + 1, averaged over the episode):

    - ``robot_px_per_frame``: mean displacement over the vertices of the robot's moving links (its visual meshes but
      the base, which no joint moves; occluded vertices too); ``robot_all_px_per_frame`` with the base's;
      ``robot_p90_px_per_frame``: the moving links' 90th percentile (the gripper's end);
    - ``spinner_px_per_frame``: mean displacement over the distractor's points (distractor_displacement);
    - ``ratio``: distractor / robot (moving links);
    - ``spinner_sense``: per frame pair the sign of the distractor's angle change (counter-clockwise +) times the
      sign of the pan's velocity: +1 throughout when correlated, -1 when anticorrelated (0 where the pan rests);
    - ``image_sense``: per frame pair the sign of the distractor's mean horizontal image motion times the robot's
      (moving links): for the stripes +1 throughout when correlated (they scroll the way the arm moves)."""
    env = SO101SweepEnv(image_size, image_size, distractor=distractor, distractor_shape=distractor_shape,
                        pan_end=pan_end)
    try:
        env.reset(seed=int(seed))
        joints = env.demonstration()
        robot, robot_all, p90, spin, sense, image_sense = [], [], [], [], [], []
        prev = None
        for t in range(len(joints)):
            env.q, env.t = joints[t].copy(), t
            now = (project(env, robot_points(env, joints[t], moving_only=True)),
                   project(env, robot_points(env, joints[t])), env.spinner_angle())
            if prev is not None:
                dr = np.linalg.norm(now[0] - prev[0], axis=1)
                robot.append(dr.mean())
                p90.append(np.percentile(dr, 90))
                robot_all.append(np.linalg.norm(now[1] - prev[1], axis=1).mean())
                before, after = distractor_displacement(env, prev[2], now[2])
                spin.append(np.linalg.norm(after - before, axis=1).mean())
                turn = np.angle(np.exp(1j * (now[2] - prev[2])))  # wrapped to (-pi, pi]
                sense.append(int(np.sign(turn) * np.sign(joints[t, 0] - joints[t - 1, 0])))
                image_sense.append(int(np.sign((after - before)[:, 0].mean()) * np.sign((now[0] - prev[0])[:, 0].mean())))
            prev = now
    finally:
        env.close()
    return {"robot_px_per_frame": float(np.mean(robot)), "robot_all_px_per_frame": float(np.mean(robot_all)),
            "robot_p90_px_per_frame": float(np.mean(p90)), "spinner_px_per_frame": float(np.mean(spin)),
            "ratio": float(np.mean(spin) / np.mean(robot)), "spinner_sense": sense, "image_sense": image_sense,
            "image_size": image_size, "distractor": distractor, "distractor_shape": distractor_shape,
            "pan_end": env.pan_end, "gain": distractor_gain(env.pan_end)}


def distractor_picture(out_png, seed: int = 0, t: int = 30, distractor_shape: str = "spinner",
                       pan_end: float = PAN_END, hide_robot: bool = False) -> Path:
    """The head camera's frames t-15, t-8 and t of the demonstration of reset(seed), the distractor correlated (top)
    and anticorrelated (bottom): the arm moves the same way in both, the spinner's hand (the stripes) opposite ways."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(9, 6.4))
    for r, distractor in enumerate(("correlated", "anticorrelated")):
        env = SO101SweepEnv(distractor=distractor, distractor_shape=distractor_shape, pan_end=pan_end,
                            hide_robot=hide_robot)
        try:
            env.reset(seed=int(seed))
            joints = env.demonstration()
            for c, dt in enumerate((15, 8, 0)):
                env.q, env.t = joints[t - dt].copy(), t - dt
                axes[r, c].imshow(env.render(), interpolation="nearest")
                _, _, direction = pose_index(t - dt)
                axes[r, c].set_title(f"{distractor}, t-{dt}" if dt else
                                     f"{distractor}, t (pan going {'right' if direction > 0 else 'left'})",
                                     fontsize=9)
                axes[r, c].axis("off")
        finally:
            env.close()
    fig.suptitle(f"SO-101 sweep of amplitude {pan_end} rad with the {distractor_shape} ({IMAGE_SIZE} px head camera, "
                 f"gain {distractor_gain(pan_end):.2f} rad per rad of pan)", fontsize=10)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return out_png


# ----------------------------------------------------------------------------------------------- recording
def dataset_features(height: int = IMAGE_SIZE, width: int = IMAGE_SIZE, robot_free_history: bool = False) -> dict:
    from lerobot_temporalflow.sim.so101 import front_camera_features

    features = front_camera_features(height, width, STATE_NAMES, ACTION_NAMES)
    if robot_free_history:  # the second view of the head camera (ROBOT_FREE_CAMERA), the same image feature
        features[ROBOT_FREE_CAMERA_KEY] = dict(features[CAMERA_KEY])
    return {
        **features,
        "labels.stroke": {"dtype": "int64", "shape": (1,), "names": ["stroke"]},
        "labels.pose_index": {"dtype": "int64", "shape": (1,), "names": ["k"]},
        "labels.direction": {"dtype": "int64", "shape": (1,), "names": ["direction"]},
        "labels.ambiguous": {"dtype": "int64", "shape": (1,), "names": ["ambiguous"]},
        "labels.scored": {"dtype": "int64", "shape": (1,), "names": ["scored"]},
    }


@dataclass
class SweepRecording:
    root: str
    num_episodes: int
    frames: int
    ambiguous_frames: int
    seconds: float
    episode_seeds: list[int] = field(default_factory=list)

    def __str__(self):
        return (f"{self.root}: {self.num_episodes} episodes, {self.frames} frames ({self.ambiguous_frames} ambiguous), "
                f"{self.seconds:.1f} s")


def scripted_episode(env: SO101SweepEnv, seed: int) -> list[dict]:
    """The demonstration from reset(seed): frames of (observation before the action, action, extras)."""
    obs, _ = env.reset(seed=int(seed))
    joints = env.demonstration()
    directions_at = {}  # pose index -> directions it is passed in (the ambiguity flag)
    for t in range(len(joints) - 1):
        _, k, direction = pose_index(t)
        directions_at.setdefault(k, set()).add(direction)
    frames = []
    for t in range(len(joints) - 1):
        if not np.array_equal(env.q, joints[t]):
            raise RuntimeError(f"seed {seed} frame {t}: the env's pose {env.q} is not the script's {joints[t]}")
        stroke, k, direction = pose_index(t)
        frames.append({
            **{f"observation.images.{name}": image for name, image in obs["pixels"].items()},
            "observation.state": obs["agent_pos"],
            "action": joints[t + 1].astype(np.float32),
            "labels.joint_pos": joints[t].astype(np.float32),
            "labels.stroke": np.array([stroke], dtype=np.int64),
            "labels.pose_index": np.array([k], dtype=np.int64),
            "labels.direction": np.array([direction], dtype=np.int64),
            "labels.ambiguous": np.array([int(len(directions_at[k]) > 1)], dtype=np.int64),
            "labels.scored": np.array([int(t >= PRE_ROLL_FRAMES)], dtype=np.int64),
        })
        obs, _, _, _, info = env.step(joints[t + 1])  # the env counts an end within END_TOLERANCE: it may end early
    if not info["is_success"]:
        raise RuntimeError(f"seed {seed}: the scripted sweep did not succeed ({info})")
    return frames


def record_sweep_dataset(root, num_episodes: int, seed: int = 0, *, image_size: int = IMAGE_SIZE,
                         overwrite: bool = False, progress: bool = True,
                         distractor: str | None = None, distractor_shape: str = "spinner",
                         pan_end: float = PAN_END, hide_robot: bool = False,
                         robot_free_history: bool = False) -> SweepRecording:
    """Record ``num_episodes`` scripted sweeps into a new LeRobotDataset v3 at ``root`` (written to a sibling temp
    dir and renamed: ``root`` is absent or complete). Episode i resets with the i-th draw of
    ``np.random.default_rng(seed)``; the embodiment for this image size and the simulator's robot masks (for
    lerobot-temporalflow-check) travel with the data. ``distractor``: the spinner's setting (DISTRACTORS; None for
    none) and ``distractor_shape`` (DISTRACTOR_SHAPES), kept in RECORDING_META; the joint trajectories, the labels'
    inputs and the robot masks of a seed are the same whatever it is. ``pan_end``: the sweep's amplitude
    (check_pan_end), kept there too, as is ``hide_robot`` (the robot not drawn; its masks and labels are the
    same) and ``robot_free_history`` (a second view of the head camera without the robot, ROBOT_FREE_CAMERA_KEY;
    the labels and masks are then that view's, the camera the policy's history reads)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    from lerobot_temporalflow.data.label_store import atomic_directory
    from lerobot_temporalflow.data.sim_masks import write_robot_masks
    from lerobot_temporalflow.sim.so101 import embodiment_yaml_text, front_camera_calibration
    from lerobot_temporalflow.sim.so101_env import RobotSegmenter, reference_scene_model
    from lerobot_temporalflow.video_backend import choose_video_backend

    distractor = check_distractor(distractor)
    distractor_shape = check_distractor_shape(distractor_shape)
    pan_end = check_pan_end(pan_end)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    root = Path(root).expanduser().resolve()
    seeds = episode_seeds(num_episodes, seed)
    t0 = time.perf_counter()
    frames_total = ambiguous = 0
    with atomic_directory(root, overwrite) as tmp:
        env = SO101SweepEnv(image_size, image_size, distractor=distractor, distractor_shape=distractor_shape,
                            pan_end=pan_end, hide_robot=hide_robot, robot_free_history=robot_free_history)
        labelled_camera = ROBOT_FREE_CAMERA_KEY if robot_free_history else CAMERA_KEY  # the history's camera
        segment = RobotSegmenter(reference_scene_model(), image_size)
        try:
            ds = LeRobotDataset.create(repo_id=f"local/{root.name}", fps=FPS, root=tmp, robot_type="so101",
                                       features=dataset_features(image_size, image_size, robot_free_history),
                                       use_videos=False,
                                       video_backend=choose_video_backend())
            masks = []
            for s in tqdm(seeds, unit="ep", desc=f"so101 sweeps {root.name}", disable=not progress):
                for f in scripted_episode(env, s):
                    ds.add_frame({**f, "task": TASK})
                    masks.append(segment(f["labels.joint_pos"]))
                    frames_total += 1
                    ambiguous += int(f["labels.ambiguous"][0])
                ds.save_episode()
            ds.finalize()
            write_robot_masks(tmp, labelled_camera, np.arange(len(masks)), np.stack(masks))
            calib = front_camera_calibration(env.model, image_size, image_size)
        finally:
            segment.close()
            env.close()
        report = SweepRecording(str(root), num_episodes, frames_total, ambiguous, time.perf_counter() - t0, seeds)
        meta = {"report": asdict(report),
                "env": {"gym_id": GYM_ID, "env_type": ENV_TYPE, "fps": FPS, "image_size": image_size, "task": TASK,
                        "stroke_frames": STROKE_FRAMES, "n_strokes": N_STROKES, "pre_roll_strokes": PRE_ROLL_STROKES,
                        "pan_end": pan_end, **({"hide_robot": True} if hide_robot else {}),
                        **({"robot_free_history": True} if robot_free_history else {}),
                        "distractor": distractor or "",
                        **({"distractor_shape": distractor_shape, **distractor_geometry(distractor_shape, pan_end)}
                           if distractor else {})},
                "calibration": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in calib.items()},
                "joint_names": list(JOINT_NAMES)}
        (tmp / RECORDING_META).write_text(json.dumps(meta, indent=1))
        (tmp / "meta" / "so101_front.yaml").write_text(embodiment_yaml_text(calib, labelled_camera))
    return report


def distractor_geometry(shape: str, pan_end: float = PAN_END) -> dict:
    """The distractor's constants a recording keeps (RECORDING_META's env section)."""
    spinner = {"gain": distractor_gain(pan_end), "steps": SPINNER_STEPS, "center_m": SPINNER_CENTER_M,
               "radius_m": SPINNER_RADIUS_M, "hand": SPINNER_HAND}
    if shape == "spinner":
        return {"spinner": spinner}
    return {"spinner": {k: spinner[k] for k in ("gain", "steps")},
            "stripes": {"center_m": STRIPES_CENTER_M, "size_m": STRIPES_SIZE_M, "period_m": STRIPES_PERIOD_M}}


def episode_seeds(num_episodes: int, seed: int) -> list[int]:
    """The reset seed of each episode record_sweep_dataset(num_episodes, seed) records: the first n draws of
    ``np.random.default_rng(seed)``, so a recording of n episodes is the first n episodes of a longer one."""
    return [int(s) for s in np.random.default_rng(seed).integers(0, 2**31 - 1, size=num_episodes)]


def check_recording(root, num_episodes: int, seed: int, distractor: str | None = None,
                    distractor_shape: str = "spinner", pan_end: float = PAN_END, hide_robot: bool = False,
                    robot_free_history: bool = False) -> None:
    """Refuse a recording at ``root`` that is not record_sweep_dataset(num_episodes, seed, distractor=distractor,
    distractor_shape=distractor_shape, pan_end=pan_end, hide_robot=hide_robot,
    robot_free_history=robot_free_history) (an experiment asked for other episodes, another distractor, amplitude,
    robot visibility or views than the ones on disk), naming both."""
    meta_path = Path(root) / RECORDING_META
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path}: not a sweep recording (no {RECORDING_META})")
    meta = json.loads(meta_path.read_text())
    asked, held = check_distractor(distractor) or "", meta["env"].get("distractor", "")  # older recordings: none
    if held != asked:
        raise ValueError(f"{meta_path}: the recording's distractor is {held or 'none'!r}, expected "
                         f"{asked or 'none'!r}; record it again elsewhere or ask for what it holds")
    if asked:  # recordings made before the stripes existed hold a spinner
        held_shape, shape = meta["env"].get("distractor_shape", "spinner"), check_distractor_shape(distractor_shape)
        if held_shape != shape:
            raise ValueError(f"{meta_path}: the recording's distractor shape is {held_shape!r}, expected {shape!r}; "
                             "record it again elsewhere or ask for what it holds")
    held_end = float(meta["env"].get("pan_end", PAN_END))
    if held_end != check_pan_end(pan_end):
        raise ValueError(f"{meta_path}: the recording's sweep amplitude is pan_end={held_end}, expected {pan_end}; "
                         "record it again elsewhere or ask for what it holds")
    held_hidden = bool(meta["env"].get("hide_robot", False))
    if held_hidden != bool(hide_robot):
        raise ValueError(f"{meta_path}: the recording's robot is {'hidden' if held_hidden else 'drawn'}, expected "
                         f"{'hidden' if hide_robot else 'drawn'} (hide_robot); record it again elsewhere or ask for "
                         "what it holds")
    held_free = bool(meta["env"].get("robot_free_history", False))
    if held_free != bool(robot_free_history):
        raise ValueError(f"{meta_path}: the recording {'has' if held_free else 'has no'} robot-free history view "
                         f"({ROBOT_FREE_CAMERA_KEY}), expected {'one' if robot_free_history else 'none'} "
                         "(robot_free_history); record it again elsewhere or ask for what it holds")
    found = meta["report"]["episode_seeds"]
    if found != episode_seeds(num_episodes, seed):
        raise ValueError(f"{meta_path}: the recording holds {len(found)} episodes (first reset seeds {found[:2]}), "
                         f"expected {num_episodes} episodes of data seed {seed} (first reset seeds "
                         f"{episode_seeds(num_episodes, seed)[:2]}); record it again elsewhere or ask for what it holds")


def label_sweep_dataset(root, **kwargs):
    """label_dataset with the embodiment recorded next to the data (the front camera at the recording's size)."""
    from lerobot_temporalflow.data.labelling import label_dataset

    root = Path(root)
    return label_dataset(root, root / "meta" / "so101_front.yaml", **kwargs)


# ----------------------------------------------------------------------------------------------- CLI
def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m lerobot_temporalflow.sim.so101_sweep",
                                description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="record scripted sweeps as a LeRobotDataset v3")
    r.add_argument("--root", required=True, type=Path)
    r.add_argument("--num-episodes", type=int, required=True)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--image-size", type=int, default=IMAGE_SIZE)
    r.add_argument("--overwrite", action="store_true")
    r.add_argument("--label", action="store_true", help="also compute the flow labels (label sidecar)")
    r.add_argument("--distractor", default="", choices=["", *DISTRACTORS],
                   help="the spinner in the head camera (default: none)")
    m = sub.add_parser("motion", help="pixels per frame the robot and the distractor move in the head camera")
    m.add_argument("--seeds", type=int, default=5)
    m.add_argument("--distractor", default="correlated", choices=list(DISTRACTORS))
    pic = sub.add_parser("picture", help="draw the head camera's frames with the distractor, correlated and "
                                         "anticorrelated")
    pic.add_argument("--out", required=True, type=Path)
    pic.add_argument("--seed", type=int, default=0)
    for sp in (r, pic):
        sp.add_argument("--hide-robot", action="store_true", help="do not draw the robot (the positive control)")
    r.add_argument("--robot-free-history", action="store_true",
                   help=f"also record the head camera without the robot ({ROBOT_FREE_CAMERA_KEY}), labelled: the "
                        "history view of the positive control with the robot in view")
    for sp in (r, m, pic):
        sp.add_argument("--distractor-shape", default="spinner", choices=list(DISTRACTOR_SHAPES))
        sp.add_argument("--pan-end", type=float, default=PAN_END,
                        help=f"the sweep's amplitude in radians ({PAN_END_MIN} .. {PAN_END}; default %(default)s)")
    r.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.cmd == "record":
        rep = record_sweep_dataset(a.root, a.num_episodes, a.seed, image_size=a.image_size, overwrite=a.overwrite,
                                   progress=not a.no_progress, distractor=a.distractor or None,
                                   distractor_shape=a.distractor_shape, pan_end=a.pan_end, hide_robot=a.hide_robot,
                                   robot_free_history=a.robot_free_history)
        print(rep)
        if a.label:
            print(label_sweep_dataset(a.root))
    elif a.cmd == "picture":
        print(distractor_picture(a.out, a.seed, distractor_shape=a.distractor_shape, pan_end=a.pan_end,
                                 hide_robot=a.hide_robot))
    else:
        runs = [image_motion(s, a.distractor, distractor_shape=a.distractor_shape, pan_end=a.pan_end)
                for s in episode_seeds(a.seeds, 0)]
        keys = ("robot_px_per_frame", "robot_all_px_per_frame", "robot_p90_px_per_frame", "spinner_px_per_frame",
                "ratio")
        print(json.dumps({"episodes": len(runs), **{k: float(np.mean([r[k] for r in runs])) for k in keys},
                          "ratio_min": float(min(r["ratio"] for r in runs)),
                          "spinner_sense": sorted({v for r in runs for v in r["spinner_sense"]}),
                          "image_sense": sorted({v for r in runs for v in r["image_sense"]})}, indent=1))


if __name__ == "__main__":
    main()
