"""Embodiment files (configs/embodiments/*.yaml): which robot, how dataset columns become its joint vector, which
camera the labels align with and how that camera is calibrated. Validated on load; errors name the file and field."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from lerobot_temporalflow.data.pose_joints import CONVENTIONS, FRAMES, POSTURE_WEIGHTS, PoseJointSolver, PoseSource
from lerobot_temporalflow.flow.camera import Camera, check_intrinsics, check_rigid, fovy_intrinsics
from lerobot_temporalflow.flow.labels import LabelParams
from lerobot_temporalflow.flow.policy_plane import IMAGE_OPS, ImageTransform
from lerobot_temporalflow.flow.robot import RobotModel
from lerobot_temporalflow.shipped_configs import ShippedConfigError, resolve_config

ROBOT_SOURCES = ("urdf", "mjcf", "robosuite")
# Every key each section of the YAML may hold; anything else is refused (a typo such as `image_op` must not be
# ignored: it would label without the flip).
TOP_FIELDS = ("name", "robot", "joints", "joints_from_pose", "camera", "labels", "notes")
ROBOT_FIELDS = {"urdf": ("urdf", "package_dirs"), "mjcf": ("mjcf", "base_body", "visual_groups"), "robosuite": ("robosuite",)}
ROBOSUITE_FIELDS = ("robot", "gripper", "idn")
JOINT_FIELDS = ("key", "index", "name", "scale", "offset", "value")
CAMERA_FIELDS = ("key", "width", "height", "K", "fovy_deg", "T_cam_from_base", "extrinsics_key", "image_ops")
LABEL_FIELDS = ("max_residual_m", "min_coverage", "cull")
POSE_FIELDS = ("key", "position", "rotation", "convention", "frame", "T_world_base", "position_link", "rotation_link",
               "posture", "posture_weight", "max_position_error_m", "max_rotation_error_deg", "max_limit_violation_rad")


class EmbodimentError(ValueError):
    pass


def read_embodiment_file(path) -> tuple[Path, object]:
    """(the file, its parsed YAML) of `path`: a file, or a shipped embodiment's file name
    (shipped_configs.resolve_config)."""
    try:
        path = resolve_config(path, "embodiments")
    except ShippedConfigError as e:
        raise EmbodimentError(str(e)) from None
    try:
        return path, yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise EmbodimentError(f"{path}: not valid YAML: {e}") from e


def is_scene_set(raw) -> bool:
    """A parsed file that is a scene set (data/scenes.py): one embodiment file per scene, picked per episode."""
    return isinstance(raw, dict) and "scenes" in raw


@dataclass(frozen=True)
class JointSource:
    """q[joint] = scale * dataset[key][..., index] + offset (or a constant `value`)."""

    key: str | None = None
    index: int | None = None
    name: str | None = None  # element name in the feature's `names`, instead of index
    scale: float = 1.0
    offset: float = 0.0
    value: float | None = None


@dataclass
class Embodiment:
    path: Path
    name: str
    robot_spec: dict
    joints: dict[str, JointSource]
    camera_key: str
    width: int
    height: int
    K: np.ndarray
    T_cam_from_base: np.ndarray | None
    extrinsics_key: str | None
    image_ops: tuple[str, ...]
    params: LabelParams
    raw: dict = field(repr=False, default_factory=dict)
    pose: PoseSource | None = None  # `joints_from_pose:`: the arm joints are solved from an end-effector pose
    _robot: RobotModel | None = field(default=None, repr=False)
    _solver: PoseJointSolver | None = field(default=None, repr=False)
    # per-frame IK residuals of the episodes solved by this instance (labelling summary percentiles)
    pose_residuals: list = field(default_factory=list, repr=False)

    # --------------------------------------------------------------------------------------------------- loading
    @classmethod
    def load(cls, path) -> "Embodiment":
        """One embodiment file of this class. `path`: a file, or a shipped embodiment's file name
        (shipped_configs.resolve_config). Either kind of file, an embodiment or a scene set: scenes.load_embodiment."""
        path, raw = read_embodiment_file(path)
        if cls is Embodiment and is_scene_set(raw):
            raise EmbodimentError(f"{path} is a scene set (`scenes:`): load it with "
                                  f"lerobot_temporalflow.data.scenes.load_embodiment, which reads either kind of file")
        return cls.from_dict(raw, path)

    @classmethod
    def from_dict(cls, raw: dict, path: Path) -> "Embodiment":
        def err(fieldname, msg):
            return EmbodimentError(f"{path}: field `{fieldname}`: {msg}")

        def known(section: str, mapping: dict, allowed):
            """Refuse keys outside `allowed`, naming the first (sorted) with its path and the allowed names."""
            bad = sorted((k for k in mapping if k not in allowed), key=str)
            if bad:
                where = f"{section}.{bad[0]}" if section else str(bad[0])
                raise err(where, f"unknown field; allowed: {', '.join(allowed)}")

        def number(fieldname, v) -> float:
            if isinstance(v, bool):  # YAML `yes`/`true`: float() would take it as 1.0
                raise err(fieldname, f"expected a number, got {v!r}")
            try:
                x = float(v)  # numbers, and strings YAML 1.1 leaves unparsed such as `1e-3`
            except (TypeError, ValueError):
                raise err(fieldname, f"expected a number, got {v!r}") from None
            if not math.isfinite(x):
                raise err(fieldname, f"expected a finite number, got {v!r}")
            return x

        def integer(fieldname, v) -> int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise err(fieldname, f"expected an integer, got {v!r}")
            return v

        def matrix(fieldname, v) -> np.ndarray:
            try:
                return np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError) as e:  # e.g. could not convert string to float: 'abc'
                raise err(fieldname, f"expected a matrix of numbers, got {v!r} ({e})") from None

        if not isinstance(raw, dict):
            raise EmbodimentError(f"{path}: expected a mapping at top level")
        known("", raw, TOP_FIELDS)
        robot = raw.get("robot")
        if isinstance(robot, dict):  # a typo (`urdff`) is named before it reads as a missing source
            known("robot", robot, tuple(f for fs in ROBOT_FIELDS.values() for f in fs))
        if not isinstance(robot, dict) or len(set(robot) & set(ROBOT_SOURCES)) != 1:
            raise err("robot", f"needs exactly one of {ROBOT_SOURCES}")
        source = next(s for s in ROBOT_SOURCES if s in robot)
        for k in robot:
            if k not in ROBOT_FIELDS[source]:
                raise err(f"robot.{k}", f"not used by a `{source}` robot; allowed with `{source}`: "
                                        f"{', '.join(ROBOT_FIELDS[source])}")
        if source == "robosuite":
            rs = robot["robosuite"]
            if rs is not None and not isinstance(rs, dict):
                raise err("robot.robosuite", f"expected a mapping with {', '.join(ROBOSUITE_FIELDS)}, got {rs!r}")
            known("robot.robosuite", rs or {}, ROBOSUITE_FIELDS)
            if "idn" in (rs or {}):
                integer("robot.robosuite.idn", rs["idn"])
        if "package_dirs" in robot and not isinstance(robot["package_dirs"] or {}, dict):
            raise err("robot.package_dirs", f"expected a mapping package name -> directory, got {robot['package_dirs']!r}")
        if "base_body" in robot:
            bb = robot["base_body"]
            # a list: sibling subtrees as one robot in their parent's frame (gym-aloha's two arms)
            if not (isinstance(bb, str) or (isinstance(bb, list) and bb and all(isinstance(b, str) for b in bb))):
                raise err("robot.base_body", f"expected a body name or a list of body names, got {bb!r}")
        if "visual_groups" in robot:
            vg = robot["visual_groups"]
            if not isinstance(vg, list):
                raise err("robot.visual_groups", f"expected a list of integers, got {vg!r}")
            for i, g in enumerate(vg):
                integer(f"robot.visual_groups[{i}]", g)

        pose = _pose_section(raw.get("joints_from_pose"), err, known, number, matrix) if "joints_from_pose" in raw else None
        joints_raw = raw.get("joints")
        if pose is not None and joints_raw is None:
            joints_raw = {}  # every joint solved from the pose
        if not isinstance(joints_raw, dict) or (not joints_raw and pose is None):
            raise err("joints", "expected a mapping robot joint name -> {key, index | name, scale, offset} or {value}")
        joints = {}
        for jn, spec in joints_raw.items():
            if not isinstance(spec, dict):
                raise err(f"joints.{jn}", "expected a mapping")
            known(f"joints.{jn}", spec, JOINT_FIELDS)
            if "value" in spec:
                also = [k for k in spec if k != "value"]
                if also:  # they would be ignored: the joint is the constant
                    raise err(f"joints.{jn}.{also[0]}", "a constant `value` takes no other field")
                joints[jn] = JointSource(value=number(f"joints.{jn}.value", spec["value"]))
                continue
            if "key" not in spec or (("index" in spec) == ("name" in spec)):
                raise err(f"joints.{jn}", "needs `key` and exactly one of `index` / `name` (or a constant `value`)")
            joints[jn] = JointSource(
                key=str(spec["key"]),
                index=integer(f"joints.{jn}.index", spec["index"]) if "index" in spec else None,
                name=str(spec["name"]) if "name" in spec else None,
                scale=number(f"joints.{jn}.scale", spec.get("scale", 1.0)),
                offset=number(f"joints.{jn}.offset", spec.get("offset", 0.0)),
            )

        cam = raw.get("camera")
        if not isinstance(cam, dict):
            raise err("camera", "expected a mapping with key, width, height, K | fovy_deg, T_cam_from_base | extrinsics_key")
        known("camera", cam, CAMERA_FIELDS)
        for k in ("key", "width", "height"):
            if k not in cam:
                raise err(f"camera.{k}", "missing")
        W, H = cam["width"], cam["height"]
        if not (isinstance(W, int) and isinstance(H, int) and W > 0 and H > 0):
            raise err("camera.width/height", f"positive integers expected, got {W!r} x {H!r}")
        if ("K" in cam) == ("fovy_deg" in cam):
            raise err("camera", "needs exactly one of `K` (3x3) or `fovy_deg`")
        try:
            if "K" in cam:
                K = check_intrinsics(matrix("camera.K", cam["K"]), f"{path}: field `camera.K`")
            else:
                fovy = number("camera.fovy_deg", cam["fovy_deg"])
                if not 0 < fovy < 180:
                    raise err("camera.fovy_deg", f"must be in (0, 180), got {fovy}")
                K = fovy_intrinsics(fovy, W, H)
        except EmbodimentError:
            raise
        except (ValueError, TypeError) as e:
            raise EmbodimentError(str(e)) from e
        if ("T_cam_from_base" in cam) == ("extrinsics_key" in cam):
            raise err("camera", "needs exactly one of `T_cam_from_base` (4x4, OpenCV axes) or `extrinsics_key`")
        T = None
        if "T_cam_from_base" in cam:
            try:
                T = check_rigid(matrix("camera.T_cam_from_base", cam["T_cam_from_base"]),
                                f"{path}: field `camera.T_cam_from_base`")
            except EmbodimentError:
                raise
            except (ValueError, TypeError) as e:
                raise EmbodimentError(str(e)) from e
            if T.shape != (4, 4):
                raise err("camera.T_cam_from_base", f"expected 4x4, got {T.shape}")
        if not isinstance(cam.get("image_ops") or [], list):
            raise err("camera.image_ops", f"expected a list such as [flip_h], got {cam['image_ops']!r}")
        ops = tuple(cam.get("image_ops", ()) or ())
        for op in ops:
            if op not in IMAGE_OPS:
                raise err("camera.image_ops", f"unknown op {op!r}; allowed: {', '.join(IMAGE_OPS)}")
        lab = raw.get("labels", {}) or {}
        if not isinstance(lab, dict):
            raise err("labels", f"expected a mapping with {', '.join(LABEL_FIELDS)}, got {lab!r}")
        known("labels", lab, LABEL_FIELDS)
        lab = dict(lab)
        for k in [k for k in lab if k != "cull"]:
            x = number(f"labels.{k}", lab[k])
            if not isinstance(lab[k], (int, float)):  # a YAML number stays as it is (part of the embodiment hash)
                lab[k] = x
        if not isinstance(lab.get("cull", True), bool):
            raise err("labels.cull", f"expected true or false, got {lab['cull']!r}")
        try:
            params = LabelParams(**lab)
        except ValueError as e:
            raise err("labels", str(e)) from e
        return cls(
            path=path,
            name=str(raw.get("name", path.stem)),
            robot_spec=robot,
            joints=joints,
            camera_key=str(cam["key"]),
            width=W,
            height=H,
            K=K,
            T_cam_from_base=T,
            extrinsics_key=cam.get("extrinsics_key"),
            image_ops=ops,
            params=params,
            raw=raw,
            pose=pose,
        )

    # --------------------------------------------------------------------------------------------------- robot
    def resolve_path(self, p: str) -> Path:
        """`pkg://module/rel/path` -> inside an installed package; relative paths are relative to the YAML file."""
        if p.startswith("pkg://"):
            mod, _, rel = p[len("pkg://") :].partition("/")
            spec = importlib.util.find_spec(mod)
            if spec is None or not spec.submodule_search_locations:
                raise EmbodimentError(f"{self.path}: field `robot`: package {mod!r} is not installed (from {p!r})")
            return Path(list(spec.submodule_search_locations)[0]) / rel
        q = Path(p).expanduser()
        return q if q.is_absolute() else (self.path.parent / q)

    @property
    def robot(self) -> RobotModel:
        if self._robot is None:
            self._robot = self._load_robot()
            self._check_joints(self._robot)
        return self._robot

    def _load_robot(self) -> RobotModel:
        r = self.robot_spec
        if "urdf" in r:
            pkgs = {k: str(self.resolve_path(v)) for k, v in (r.get("package_dirs") or {}).items()}
            return RobotModel.from_urdf(self.resolve_path(r["urdf"]), package_dirs=pkgs)
        if "mjcf" in r:
            return RobotModel.from_mjcf(
                self.resolve_path(r["mjcf"]), base_body=r.get("base_body"), visual_groups=tuple(r.get("visual_groups", [1]))
            )
        spec = r["robosuite"] or {}
        return RobotModel.from_robosuite(spec.get("robot", "Panda"), spec.get("gripper", "PandaGripper"), spec.get("idn", 0))

    @property
    def pose_solver(self) -> PoseJointSolver:
        """The IK of `joints_from_pose` (built on first use: pytorch-kinematics parses the robot's MJCF/URDF)."""
        if self._solver is None:
            self._solver = self._load_solver()
        return self._solver

    def _load_solver(self) -> PoseJointSolver:
        r = self.robot_spec
        try:
            if "urdf" in r:
                import pytorch_kinematics as pk

                return PoseJointSolver(self.pose, chain=pk.build_chain_from_urdf(self.resolve_path(r["urdf"]).read_bytes()))
            if "mjcf" in r:
                return PoseJointSolver(self.pose, xml=self.resolve_path(r["mjcf"]).read_text(), base=r.get("base_body"))
            from lerobot_temporalflow.flow.robot import robosuite_robot_xml

            spec = r["robosuite"] or {}
            idn = spec.get("idn", 0)
            return PoseJointSolver(self.pose, xml=robosuite_robot_xml(spec.get("robot", "Panda"),
                                                                       spec.get("gripper", "PandaGripper"), idn),
                                   base=f"robot{idn}_base")
        except ValueError as e:  # the link / posture names do not fit the robot
            raise EmbodimentError(f"{self.path}: field `joints_from_pose`: {e}") from e

    def _check_joints(self, robot: RobotModel):
        solved = self.pose_solver.joint_names if self.pose is not None else []
        both = [j for j in solved if j in self.joints]
        if both:
            raise EmbodimentError(f"{self.path}: field `joints.{both[0]}`: this joint is solved from the pose "
                                  f"(joints_from_pose covers {solved}); remove it from `joints`")
        extra = [j for j in self.joints if j not in robot.joint_names]
        if extra:
            raise EmbodimentError(
                f"{self.path}: field `joints.{extra[0]}`: the robot ({robot.source}) has no joint {extra[0]!r}; "
                f"its joints are {robot.joint_names}"
            )
        missing = [j for j in robot.joint_names if j not in self.joints and j not in solved]
        if missing:
            raise EmbodimentError(
                f"{self.path}: field `joints`: robot joints {missing} are not mapped (dof mismatch: the robot has "
                f"{robot.dof} joints {robot.joint_names}); map each or give it a constant `value`"
            )

    # --------------------------------------------------------------------------------------------------- dataset
    def source_keys(self) -> list[str]:
        keys = sorted({s.key for s in self.joints.values() if s.key is not None} | ({self.pose.key} if self.pose else set()))
        if self.extrinsics_key:
            keys.append(self.extrinsics_key)
        return keys

    def check_dataset_features(self, features: dict, where: str):
        """Fail early if the dataset lacks a column or the camera, or indices/names do not fit."""
        if self.camera_key not in features:
            cams = [k for k, v in features.items() if v.get("dtype") in ("video", "image")]
            raise EmbodimentError(
                f"{self.path}: field `camera.key`: {self.camera_key!r} is not a feature of {where}; cameras there: {cams}"
            )
        ft = features[self.camera_key]
        shape, names = list(ft.get("shape", [])), ft.get("names") or []
        if len(shape) == 3:
            hw = (shape[names.index("height")], shape[names.index("width")]) if "height" in names else tuple(shape[:2])
            if tuple(hw) != (self.height, self.width):
                raise EmbodimentError(
                    f"{self.path}: field `camera.width/height`: {self.width}x{self.height}, but {where} stores "
                    f"{self.camera_key} at {hw[1]}x{hw[0]} (the intrinsics must be for the stored image)"
                )
        for jn, s in self.joints.items():
            if s.key is None:
                continue
            if s.key not in features:
                raise EmbodimentError(f"{self.path}: field `joints.{jn}.key`: {s.key!r} is not a feature of {where}")
            dim = int(np.prod(features[s.key].get("shape", [1])))
            if s.name is not None:
                fnames = features[s.key].get("names") or []
                if isinstance(fnames, dict):
                    fnames = next(iter(fnames.values()), [])
                if s.name not in fnames:
                    raise EmbodimentError(
                        f"{self.path}: field `joints.{jn}.name`: {s.name!r} is not among {s.key}'s names {fnames}"
                    )
            elif not 0 <= s.index < dim:
                raise EmbodimentError(
                    f"{self.path}: field `joints.{jn}.index`: {s.index} is out of range for {s.key} of size {dim}"
                )
        if self.pose is not None:
            if self.pose.key not in features:
                raise EmbodimentError(f"{self.path}: field `joints_from_pose.key`: {self.pose.key!r} is not a feature of "
                                      f"{where}; features there: {sorted(features)}")
            dim = int(np.prod(features[self.pose.key].get("shape", [1])))
            for part in ("position", "rotation"):
                a, b = getattr(self.pose, part)
                if b > dim:
                    raise EmbodimentError(f"{self.path}: field `joints_from_pose.{part}`: [{a}, {b}] does not fit "
                                          f"{self.pose.key} of size {dim}")
        if self.extrinsics_key and self.extrinsics_key not in features:
            raise EmbodimentError(f"{self.path}: field `camera.extrinsics_key`: {self.extrinsics_key!r} not in {where}")

    def joint_positions(self, columns: dict[str, np.ndarray], features: dict, *, episode=None,
                        first_index: int = 0) -> np.ndarray:
        """Dataset columns {key: (N, d)} of one episode -> (N, dof) in robot.joint_names order. With
        `joints_from_pose`, the arm joints are solved from the pose (PoseSolveError names the episode and frame of
        the first frame over a threshold)."""
        n = len(next(iter(columns.values())))
        q = np.empty((n, self.robot.dof))
        for c, jn in enumerate(self.robot.joint_names):
            if jn not in self.joints:  # solved from the pose, below
                continue
            s = self.joints[jn]
            if s.value is not None:
                q[:, c] = s.value
                continue
            idx = s.index
            if s.name is not None:
                fnames = features[s.key].get("names") or []
                if isinstance(fnames, dict):
                    fnames = next(iter(fnames.values()), [])
                idx = list(fnames).index(s.name)
            col = np.asarray(columns[s.key], dtype=np.float64).reshape(n, -1)
            q[:, c] = s.scale * col[:, idx] + s.offset
        if self.pose is not None:
            solver, names = self.pose_solver, self.robot.joint_names
            other = {jn: q[:, c] for c, jn in enumerate(names) if jn in self.joints}
            sol = solver.solve(np.asarray(columns[self.pose.key], np.float64).reshape(n, -1), q_other=other)
            self.pose_residuals.append((sol.position_error_m, sol.rotation_error_deg))
            solver.check(sol, episode=episode, first_index=first_index, where=f"{self.path}: ")
            q[:, [names.index(j) for j in solver.joint_names]] = sol.q
        return q

    def camera(self, extrinsics: np.ndarray | None = None, first_index: int = 0) -> Camera:
        """The calibrated camera; per-frame extrinsics come as (N, 16) row-major base->camera (OpenCV axes)."""
        if self.extrinsics_key:
            if extrinsics is None:
                raise EmbodimentError(f"{self.path}: camera extrinsics come from column {self.extrinsics_key!r}")
            T = np.asarray(extrinsics, dtype=np.float64).reshape(-1, 4, 4)
            try:
                check_rigid(T, f"column {self.extrinsics_key!r}")
            except ValueError as e:  # the frame in the message is local to this episode: say which global frame
                raise EmbodimentError(f"{e} (episode frames start at global index {first_index})") from e
        else:
            T = self.T_cam_from_base
        return Camera(self.K, self.width, self.height, T, ImageTransform(self.image_ops))

    # --------------------------------------------------------------------------------------------------- hashing
    def config_dict(self) -> dict:
        return {
            "robot": self.robot_spec,
            "joints": {k: vars(v) for k, v in sorted(self.joints.items())},
            "camera_key": self.camera_key,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "T_cam_from_base": None if self.T_cam_from_base is None else self.T_cam_from_base.tolist(),
            "extrinsics_key": self.extrinsics_key,
            "image_ops": list(self.image_ops),
            "labels": vars(self.params),
            **({"joints_from_pose": vars(self.pose)} if self.pose is not None else {}),
        }

    def hash(self) -> str:
        """Config (canonical JSON, not the YAML text: comments do not matter) + robot geometry/kinematics."""
        h = hashlib.sha256(json.dumps(self.config_dict(), sort_keys=True).encode())
        h.update(self.robot.fingerprint().encode())
        return h.hexdigest()


def _pose_section(sec, err, known, number, matrix) -> PoseSource:
    """`joints_from_pose:` -> PoseSource; every field checked here, the links and posture joints against the robot
    when the solver is built."""
    if not isinstance(sec, dict):
        raise err("joints_from_pose", f"expected a mapping with {', '.join(POSE_FIELDS)}, got {sec!r}")
    known("joints_from_pose", sec, POSE_FIELDS)
    for k in ("key", "position", "rotation", "convention", "frame", "position_link", "posture"):
        if k not in sec:
            raise err(f"joints_from_pose.{k}", "missing")
    conv = sec["convention"]
    if conv not in CONVENTIONS:
        raise err("joints_from_pose.convention", f"unknown {conv!r}; allowed: {', '.join(CONVENTIONS)}")

    def span(name, size):
        v = sec[name]
        if (not isinstance(v, list) or len(v) != 2 or not all(isinstance(i, int) and not isinstance(i, bool) for i in v)
                or v[0] < 0 or v[1] - v[0] != size):
            raise err(f"joints_from_pose.{name}", f"expected [start, stop] with stop - start = {size} (0-based, stop "
                                                  f"exclusive), got {v!r}")
        return (v[0], v[1])

    frame = sec["frame"]
    if frame not in FRAMES:
        raise err("joints_from_pose.frame", f"unknown {frame!r}; allowed: {', '.join(FRAMES)}")
    T = None
    if frame == "world":
        if "T_world_base" not in sec:
            raise err("joints_from_pose.T_world_base", "missing: frame `world` needs the robot base pose in the world "
                                                       "(4x4)")
        try:
            T = check_rigid(matrix("joints_from_pose.T_world_base", sec["T_world_base"]), "joints_from_pose.T_world_base")
        except EmbodimentError:
            raise
        except (ValueError, TypeError) as e:
            raise err("joints_from_pose.T_world_base", str(e)) from e
        if T.shape != (4, 4):
            raise err("joints_from_pose.T_world_base", f"expected 4x4, got {T.shape}")
        T = tuple(T.reshape(-1).tolist())
    elif "T_world_base" in sec:
        raise err("joints_from_pose.T_world_base", "only with frame `world` (the pose is already in the base frame)")
    post = sec["posture"]
    if not isinstance(post, dict) or not post:
        raise err("joints_from_pose.posture", f"expected a mapping joint -> angle (rad), got {post!r}")
    weight = sec.get("posture_weight", "inertia")
    if weight not in POSTURE_WEIGHTS:
        raise err("joints_from_pose.posture_weight", f"unknown {weight!r}; allowed: {', '.join(POSTURE_WEIGHTS)}")
    limits = {}
    for k in ("max_position_error_m", "max_rotation_error_deg", "max_limit_violation_rad"):
        if k in sec:
            limits[k] = number(f"joints_from_pose.{k}", sec[k])
            if limits[k] <= 0:
                raise err(f"joints_from_pose.{k}", f"must be > 0, got {sec[k]!r}")
    return PoseSource(
        key=str(sec["key"]), position=span("position", 3), rotation=span("rotation", CONVENTIONS[conv]),
        convention=conv, frame=frame, T_world_base=T, position_link=str(sec["position_link"]),
        rotation_link=str(sec.get("rotation_link", sec["position_link"])),
        posture=tuple((str(j), number(f"joints_from_pose.posture.{j}", v)) for j, v in post.items()),
        posture_weight=weight, **limits)


# --------------------------------------------------------------------------------------------------- writing
def yaml_number(v) -> str:
    """A number as every generated embodiment file writes it: 12 significant digits (a calibration read from a
    simulator is exact to ~1e-16, the checks of these files ask 1e-9), integers without a point, no negative zero,
    a point before any exponent (YAML 1.1, PyYAML's, reads `1e-05` as a string)."""
    if isinstance(v, (bool, np.bool_)):
        raise TypeError(f"yaml_number: {v!r} is a bool, not a number")
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if not math.isfinite(v):
        raise ValueError(f"yaml_number: {v!r} is not a finite number")
    s = f"{float(v) + 0.0:.12g}"
    return s.replace("e", ".0e") if "e" in s and "." not in s else s


def _yaml_scalar(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, float, np.integer, np.floating)):
        return yaml_number(v)
    s = str(v)
    # plain where YAML reads it back as this string in both block and flow context, else JSON's quoting (valid YAML)
    try:
        plain = bool(s) and yaml.safe_load(f"k: {s}") == {"k": s} and yaml.safe_load(f"[{s}]") == [s]
    except yaml.YAMLError:
        plain = False
    return s if plain else json.dumps(s)


def _yaml_flow(v) -> str:
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_yaml_scalar(k)}: {_yaml_flow(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_yaml_flow(x) for x in v) + "]"
    return _yaml_scalar(v)


def _is_matrix(v) -> bool:
    return (isinstance(v, np.ndarray) and v.ndim == 2) or (
        isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(r, (list, tuple, np.ndarray)) for r in v))


def _as_read(v):
    """`v` as yaml.safe_load reads back what dump_embodiment writes of it (numbers through yaml_number)."""
    if isinstance(v, dict):
        return {str(k): _as_read(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_as_read(x) for x in v]
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        return v if isinstance(v, (bool, str)) or v is None else str(v)
    return yaml.safe_load(yaml_number(v))


def dump_embodiment(entries: dict, *, header: str = "", comments: dict[str, str] | None = None,
                    trailing: dict[str, str] | None = None) -> str:
    """The text of an embodiment file (or of some of its sections), the one writer of the generated ones.

    ``entries``: the file's top-level entries in order (``name``, ``robot``, ``joints``, ``camera``, ``labels``), a blank
    line apart; a mapping is a block section whose entries are written flow-style, except a 2-D matrix, written as a
    block list of rows. Numbers: yaml_number. ``header``: comment lines at the top. ``comments[path]``: comment lines
    above the entry at ``path`` (``"joints"``, ``"camera.T_cam_from_base"``); ``trailing[path]``: a comment after its
    value. The text is read back before it is returned: what it holds is ``entries`` to 12 digits.
    """
    comments, trailing = comments or {}, trailing or {}

    def comment(text: str, indent: str) -> list[str]:
        return [f"{indent}# {line}".rstrip() for line in text.splitlines()]

    def entry(path: str, key, value, indent: str) -> list[str]:
        out = comment(comments[path], indent) if path in comments else []
        after = f"   # {trailing[path]}" if path in trailing else ""
        if isinstance(value, dict) and not indent:
            out.append(f"{_yaml_scalar(key)}:{after}")
            for k, v in value.items():
                out += entry(f"{path}.{k}", k, v, indent + "  ")
        elif _is_matrix(value):
            out.append(f"{indent}{_yaml_scalar(key)}:{after}")
            out += [f"{indent}  - {_yaml_flow(row)}" for row in value]
        else:
            out.append(f"{indent}{_yaml_scalar(key)}: {_yaml_flow(value)}{after}")
        return out

    blocks = ["\n".join(entry(str(k), k, v, "")) for k, v in entries.items()]
    text = "\n".join(comment(header, "")) + "\n" if header else ""
    text += "\n\n".join(blocks) + "\n"
    if yaml.safe_load(text) != _as_read(entries):
        raise ValueError(f"dump_embodiment: the text does not read back as the entries:\n{text}")
    return text


def camera_entries(key: str, calibration: dict, image_ops=()) -> dict:
    """An embodiment file's ``camera:`` section for a calibration with ``width``, ``height``, ``fovy_deg`` and
    ``T_cam_from_base`` (flow.camera.mujoco_camera_calibration's, or a simulator's own readout)."""
    return {"key": key, "width": calibration["width"], "height": calibration["height"],
            "fovy_deg": calibration["fovy_deg"], "T_cam_from_base": calibration["T_cam_from_base"],
            "image_ops": list(image_ops)}
