"""Scene sets: one embodiment file for a dataset whose episodes were recorded in different scenes (LeRobot's LIBERO
datasets mix four suites, whose scene classes place the camera and the robot's base differently, and say only the
task of each episode). A scene set names one embodiment file per scene and how an episode's task text picks the
scene; the labeller then labels each episode with its scene's camera and base, in one run, into one sidecar.

    name: libero_panda_agentview_eef_scenes
    scenes:
      from_task: libero        # task text -> LIBERO task (hf-libero's BDDL files) -> its problem class
      embodiments:             # scene -> embodiment file (relative to this file, else a shipped file's name)
        LIBERO_Tabletop_Manipulation: libero_panda_agentview_eef.yaml
        LIBERO_Floor_Manipulation: libero_panda_agentview_floor_eef.yaml
      tasks: {}                # optional: task text -> scene, for tasks the resolver does not know (checked first)

The members may differ only in where the camera and the base are (camera.T_cam_from_base / extrinsics_key,
joints_from_pose.T_world_base): robot, joint mapping, camera key, size, intrinsics, image ops and label thresholds
must agree, or labels of one sidecar would mean different things per episode.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError, is_scene_set, read_embodiment_file
from lerobot_temporalflow.shipped_configs import shipped_config, shipped_names

SCENE_SET_TOP_FIELDS = ("name", "scenes", "notes")
SCENES_FIELDS = ("from_task", "embodiments", "tasks")
RESOLVERS = ("libero", "table")  # table: only the explicit `tasks` mapping
TASK_INDEX = "task_index"
# what may differ between the members of a scene set: where the camera and the base are
PLACEMENT_FIELDS = ("T_cam_from_base", "extrinsics_key")
PLACEMENT_POSE_FIELDS = ("T_world_base",)


def normalize_task(text: str) -> str:
    """Task texts compare case-, space- and final-period-insensitively ('Put the bowl on the plate.' == 'put the
    bowl  on the plate')."""
    return re.sub(r"\s+", " ", str(text)).strip().rstrip(".").strip().lower()


def libero_language(bddl_name: str) -> str:
    """A LIBERO task's text from its BDDL file name, the rule of libero.libero.benchmark.grab_language_from_filename
    (what LIBERO's Task.language, lerobot-eval's task and LeRobot's LIBERO datasets' `task` are): LIBERO-90/10 names
    drop their `<SCENE>_SCENE<k>_` prefix. Not imported from there: importing libero writes a config file
    (~/.libero) as a side effect; tests check the two agree on every shipped file."""
    x = bddl_name
    if x[0].isupper():  # LIBERO-100: KITCHEN_SCENE3_turn_on_the_stove.bddl
        x = x[x.find("SCENE") + (8 if "SCENE10" in x else 7):]
    language = " ".join(x.split("_"))
    return language[: language.find(".bddl")]


@functools.lru_cache(maxsize=None)
def libero_task_scenes() -> dict[str, frozenset[str]]:
    """Normalised LIBERO task text -> the BDDL problem classes (scene classes) of the tasks with that text, from the
    BDDL files the installed hf-libero ships (libero/libero/bddl_files/<suite>/<name>.bddl, `(define (problem
    <class>)`). Located without importing libero (see libero_language)."""
    spec = importlib.util.find_spec("libero")
    roots = list(spec.submodule_search_locations or []) if spec else []
    files = sorted(f for r in roots for f in (Path(r) / "libero" / "bddl_files").glob("*/*.bddl"))
    if not files:
        raise EmbodimentError("scenes.from_task: libero needs LIBERO's task files (hf-libero: "
                              "pip install 'lerobot_policy_temporalflow[libero]'); none found")
    out: dict[str, set[str]] = {}
    for f in files:
        problem = re.search(r"\(define\s+\(problem\s+([A-Za-z_0-9]+)\)", f.read_text())
        if problem:
            out.setdefault(normalize_task(libero_language(f.name)), set()).add(problem.group(1))
    return {k: frozenset(v) for k, v in out.items()}


@dataclass
class SceneSet(Embodiment):
    """An Embodiment whose camera and base depend on the episode's scene. Everything the members share (robot,
    joints, camera key/size/intrinsics, image ops, params) is the first member's; `for_task` gives the member an
    episode is labelled with."""

    members: dict[str, Embodiment] = field(default_factory=dict)  # scene -> embodiment
    from_task: str = "table"
    task_table: dict[str, str] = field(default_factory=dict)  # normalised task text -> scene (explicit)

    @classmethod
    def from_dict(cls, raw: dict, path: Path) -> "SceneSet":
        def err(fieldname, msg):
            return EmbodimentError(f"{path}: field `{fieldname}`: {msg}")

        bad = sorted(k for k in raw if k not in SCENE_SET_TOP_FIELDS)
        if bad:
            raise err(bad[0], f"unknown field in a scene set; allowed: {', '.join(SCENE_SET_TOP_FIELDS)}")
        sec = raw["scenes"]
        if not isinstance(sec, dict):
            raise err("scenes", f"expected a mapping with {', '.join(SCENES_FIELDS)}, got {sec!r}")
        bad = sorted(k for k in sec if k not in SCENES_FIELDS)
        if bad:
            raise err(f"scenes.{bad[0]}", f"unknown field; allowed: {', '.join(SCENES_FIELDS)}")
        resolver = sec.get("from_task", "table")
        if resolver not in RESOLVERS:
            raise err("scenes.from_task", f"expected one of {', '.join(RESOLVERS)}, got {resolver!r}")
        files = sec.get("embodiments")
        if not isinstance(files, dict) or not files:
            raise err("scenes.embodiments", "expected a mapping scene -> embodiment file")
        members = {}
        for scene, rel in files.items():
            q = Path(str(rel)).expanduser()
            p = q if q.is_absolute() else path.parent / q
            if not p.is_file() and len(q.parts) == 1 and q.name in shipped_names("embodiments"):
                p = shipped_config(q.name)  # a user's scene set beside their data may name shipped members
            if not p.is_file():
                raise err(f"scenes.embodiments.{scene}", f"embodiment file {p} does not exist")
            m = load_embodiment(p)
            if isinstance(m, SceneSet):
                raise err(f"scenes.embodiments.{scene}", f"{p} is itself a scene set")
            members[str(scene)] = m
        tasks = sec.get("tasks") or {}
        if not isinstance(tasks, dict):
            raise err("scenes.tasks", f"expected a mapping task text -> scene, got {tasks!r}")
        for t, scene in tasks.items():
            if scene not in members:
                raise err(f"scenes.tasks.{t}", f"scene {scene!r} is not one of scenes.embodiments: {sorted(members)}")
        first_scene, first = next(iter(members.items()))
        shared = _shared_config(first)
        for scene, m in members.items():
            other = _shared_config(m)
            diff = sorted(k for k in set(shared) | set(other) if shared.get(k) != other.get(k))
            if diff:
                raise err(f"scenes.embodiments.{scene}",
                          f"{m.path} differs from {first.path} (scene {first_scene}) in `{diff[0]}`; the members of a "
                          f"scene set may differ only in camera.T_cam_from_base / extrinsics_key and "
                          f"joints_from_pose.T_world_base")
        base = {k: getattr(first, k) for k in Embodiment.__dataclass_fields__ if not k.startswith("_")}
        base.update(path=path, name=str(raw.get("name", path.stem)), raw=raw, pose_residuals=[])
        out = cls(**base, members=members, from_task=resolver,
                  task_table={normalize_task(t): str(s) for t, s in tasks.items()})
        for m in members.values():
            m.pose_residuals = out.pose_residuals  # one list: the summary's percentiles cover every scene
        return out

    # ------------------------------------------------------------------------------------------------ scenes
    def scene_of(self, task: str) -> str | None:
        """The scene of a task text, or None when neither `tasks` nor the resolver places it."""
        t = normalize_task(task)
        if t in self.task_table:
            return self.task_table[t]
        if self.from_task == "libero":
            classes = libero_task_scenes().get(t, frozenset())
            scenes = {c for c in classes if c in self.members}
            if len(scenes) == 1:
                return next(iter(scenes))
            if len(scenes) > 1 and len({_placement_hash(self.members[s]) for s in scenes}) == 1:
                return sorted(scenes)[0]  # same camera and base in each: any of them labels alike
            if len(scenes) > 1:
                raise EmbodimentError(
                    f"{self.path}: task {task!r} is a LIBERO task in scene classes {sorted(scenes)}, whose camera or "
                    f"base differ; name its scene under scenes.tasks")
        return None

    def scenes_of_episodes(self, tasks_by_index: dict[int, str], episode_tasks: dict[int, int],
                           where: str) -> dict[int, str]:
        """episode -> scene for every episode, or one error listing every task that has no scene."""
        scene_of_task, unplaced = {}, []
        for ti in sorted(set(episode_tasks.values())):
            if ti not in tasks_by_index:
                raise EmbodimentError(f"{where}: task_index {ti} is not in meta/tasks.parquet")
            s = self.scene_of(tasks_by_index[ti])
            if s is None:
                unplaced.append(tasks_by_index[ti])
            scene_of_task[ti] = s
        if unplaced:
            how = ("no LIBERO task (hf-libero's BDDL files) has this text" if self.from_task == "libero"
                   else "not in scenes.tasks")
            raise EmbodimentError(
                f"{self.path}: {len(unplaced)} task(s) of {where} have no scene ({how}); add them under scenes.tasks "
                f"(task text: one of {sorted(self.members)}): " + "; ".join(repr(t) for t in unplaced))
        return {e: scene_of_task[ti] for e, ti in episode_tasks.items()}

    def member(self, scene: str) -> Embodiment:
        m = self.members[scene]
        if m._robot is None:  # one robot model for all (validated equal): meshes load once
            m._robot = self.robot
        return m

    # ------------------------------------------------------------------------------------ Embodiment interface
    def source_keys(self) -> list[str]:
        keys = {k for m in self.members.values() for k in m.source_keys()}
        return sorted(keys | {TASK_INDEX})

    def camera(self, extrinsics=None, first_index: int = 0):
        raise EmbodimentError(f"{self.path} is a scene set: the camera depends on the episode's scene; use "
                              f"one of its embodiment files ({', '.join(str(m.path) for m in self.members.values())})")

    def joint_positions(self, *args, **kwargs):
        raise EmbodimentError(f"{self.path} is a scene set: the base depends on the episode's scene; use member()")

    def check_dataset_features(self, features: dict, where: str):
        for m in self.members.values():
            m.check_dataset_features(features, where)
        if TASK_INDEX not in features:
            raise EmbodimentError(f"{self.path}: a scene set picks each episode's scene from its task, but {where} "
                                  f"has no `{TASK_INDEX}` column")

    def config_dict(self) -> dict:
        return {"scenes": {s: m.config_dict() for s, m in sorted(self.members.items())},
                "from_task": self.from_task, "tasks": dict(sorted(self.task_table.items()))}


def load_embodiment(path) -> Embodiment:
    """An embodiment file or a scene set (an Embodiment whose camera and base are per episode), by path or a shipped
    file's name (shipped_configs.resolve_config): how every labelling entry point reads its embodiment argument."""
    path, raw = read_embodiment_file(path)
    return (SceneSet if is_scene_set(raw) else Embodiment).from_dict(raw, path)


def _shared_config(emb: Embodiment) -> dict:
    d = emb.config_dict()
    for k in PLACEMENT_FIELDS:
        d.pop(k, None)
    if "joints_from_pose" in d:
        d["joints_from_pose"] = {k: v for k, v in d["joints_from_pose"].items() if k not in PLACEMENT_POSE_FIELDS}
    return json.loads(json.dumps(d, default=_jsonable))


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, tuple):
        return list(x)
    return str(x)


def _placement_hash(emb: Embodiment) -> str:
    d = emb.config_dict()
    pose = d.get("joints_from_pose") or {}
    placement = {"T_cam_from_base": d.get("T_cam_from_base"), "extrinsics_key": d.get("extrinsics_key"),
                 "T_world_base": pose.get("T_world_base")}
    return hashlib.sha256(json.dumps(placement, sort_keys=True, default=_jsonable).encode()).hexdigest()

__all__ = ["SceneSet", "libero_language", "libero_task_scenes", "load_embodiment", "normalize_task"]
