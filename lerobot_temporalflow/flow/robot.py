"""Robot geometry + forward kinematics: the link meshes a robot-only renderer draws, and T_B^l(q) (paper §III-B).

Two sources, one representation (link-frame triangle soup + a batched FK returning base<-link transforms):
- URDF: joints through pytorch-kinematics (mimic joints filled here: pk treats them as free DOFs), every <visual> of
  every link (pk keeps only the first), meshes through trimesh (.stl, .obj with several objects, .dae via pycollada).
- MJCF: compiled by MuJoCo; meshes read from the compiled model (what MuJoCo itself renders), FK re-implemented in
  numpy from the model tree (pk's MJCF builder breaks on recent mujoco; and the MuJoCo oracle must stay independent of
  this FK — it reads body poses from MjData).
"""

from __future__ import annotations

import hashlib
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MESH_EXTENSIONS = (".stl", ".obj", ".dae", ".ply", ".glb", ".gltf", ".off")


# ----------------------------------------------------------------------------------------------------- small maths
def weld(V: np.ndarray, F: np.ndarray):
    """Merge bit-identical vertices (STL and MuJoCo meshes repeat them per face): fewer vertices to project, same
    triangles."""
    U, first, inv = np.unique(V, axis=0, return_index=True, return_inverse=True)
    # keep file order (np.unique sorts by coordinate): faces then touch nearby vertices, which keeps the rasterizer's
    # per-face vertex gathers in cache
    order = np.argsort(first)
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    return U[order], rank[inv.reshape(-1)][F].astype(np.int32)


def rpy_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(y) Ry(p) Rx(r)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def quat_matrix(q) -> np.ndarray:
    """(w, x, y, z) unit quaternion (MuJoCo order) -> (3, 3)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def make_T(R=None, t=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def axis_angle_batch(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Rodrigues, (3,) axis and (N,) angles -> (N, 3, 3)."""
    a = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)


# ----------------------------------------------------------------------------------------------------- model
@dataclass
class RobotModel:
    """Link meshes in link frames + batched FK.

    joint_names: actuated joints, the column order of q.
    link_names: links that carry geometry; link id i in renders is link_names[i].
    vertices (V, 3) float64 in their link's frame; vertex_link (V,) int32; faces (F, 3) int32 into vertices.
    """

    joint_names: list[str]
    link_names: list[str]
    vertices: np.ndarray
    vertex_link: np.ndarray
    faces: np.ndarray
    _fk: object = field(repr=False)
    source: str = ""

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def num_links(self) -> int:
        return len(self.link_names)

    @property
    def face_link(self) -> np.ndarray:
        return self.vertex_link[self.faces[:, 0]]

    def fk(self, q) -> np.ndarray:
        """(N, dof) joint positions -> (N, L, 4, 4) float64 base<-link transforms T_B^l(q)."""
        q = np.asarray(q, dtype=np.float64)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise ValueError(
                f"joint positions: expected shape (N, {self.dof}) for joints {self.joint_names}, got {q.shape}"
            )
        return self._fk(q)

    def fingerprint(self) -> str:
        """Content hash of geometry and kinematics (FK at fixed probe configurations), for stale-label detection."""
        h = hashlib.sha256()
        h.update(repr((self.joint_names, self.link_names)).encode())
        for a in (self.vertices, self.vertex_link, self.faces):
            h.update(np.ascontiguousarray(a).tobytes())
        probes = np.random.default_rng(0).uniform(-1.0, 1.0, size=(3, self.dof)) * 0.5
        probes = np.concatenate([np.zeros((1, self.dof)), probes])
        h.update(np.round(self.fk(probes), 9).tobytes())  # rounding: FK bits may differ across BLAS builds
        return h.hexdigest()

    # ------------------------------------------------------------------------------------------------- URDF
    @classmethod
    def from_urdf(cls, path, package_dirs: dict[str, str] | None = None) -> "RobotModel":
        return _load_urdf(Path(path), package_dirs or {})

    # ------------------------------------------------------------------------------------------------- MJCF
    @classmethod
    def from_mjcf(
        cls, path=None, *, xml: str | None = None, base_body: str | list[str] | None = None, visual_groups=(1,)
    ) -> "RobotModel":
        """A robot from an MJCF file (or XML string): the subtree under `base_body` (default: the only child of the
        world body), geoms of `visual_groups` only (robosuite/LIBERO: group 1 = visual, 0 = collision).

        `base_body` may list sibling bodies (e.g. the two arms of gym-aloha's bimanual scene, whose world also holds
        free objects): the robot is the union of their subtrees, in the frame of their common parent, with one link
        id space across them."""
        import mujoco

        try:
            if xml is not None:
                m = mujoco.MjModel.from_xml_string(xml)
                src = "<mjcf string>"
            else:
                m = mujoco.MjModel.from_xml_path(str(path))
                src = str(path)
        except Exception as e:  # MuJoCo's message already names the missing mesh / bad element
            raise ValueError(f"MJCF {path or '<string>'}: MuJoCo could not compile it: {e}") from e
        return _model_from_mj(m, src, base_body, tuple(visual_groups))

    @classmethod
    def from_robosuite(cls, robot: str = "Panda", gripper: str | None = "PandaGripper", idn: int = 0) -> "RobotModel":
        """robosuite arm + gripper composed as LIBERO does (libero MountedPanda = robots/panda/robot.xml + PandaGripper,
        names prefixed robot{idn}_ / gripper{idn}_). The mount is not part of the robot-only render."""
        xml = robosuite_robot_xml(robot, gripper, idn)
        return cls.from_mjcf(xml=xml, base_body=f"robot{idn}_base")


def robosuite_robot_xml(robot: str = "Panda", gripper: str | None = "PandaGripper", idn: int = 0) -> str:
    from robosuite.models.grippers import gripper_factory
    from robosuite.models.robots.manipulators.manipulator_model import ManipulatorModel
    from robosuite.utils.mjcf_utils import xml_path_completion

    xml_path = xml_path_completion(f"robots/{robot.lower()}/robot.xml")
    if not os.path.exists(xml_path):
        raise ValueError(f"robosuite robot {robot!r}: no {xml_path}")

    class _Arm(ManipulatorModel):  # the geometry of libero's MountedPanda, without importing libero (writes ~/.libero)
        @property
        def default_mount(self):
            return None

        @property
        def default_gripper(self):
            return gripper

        @property
        def default_controller_config(self):
            return "default_panda"

        @property
        def init_qpos(self):
            return np.zeros(self.dof)

        @property
        def base_xpos_offset(self):
            return {}

        @property
        def top_offset(self):
            return np.zeros(3)

        @property
        def _horizontal_radius(self):
            return 0.5

        @property
        def arm_type(self):
            return "single"

    arm = _Arm(xml_path, idn=idn)
    if gripper:
        arm.add_gripper(gripper_factory(gripper, idn=idn))
    if arm.root.find("compiler") is None:
        # robosuite's robot.xml states joint ranges in radians but has no <compiler>: robosuite only ever compiles it
        # merged into an arena that sets angle="radian". Alone, MuJoCo's default (degrees) would read the Panda's
        # +-2.8973 as +-0.0506 rad: FK and rendering do not look at ranges, joint-limit checks and IK do.
        arm.root.insert(0, ET.Element("compiler", angle="radian"))
    return arm.get_xml()


class _LinkMeshes:
    """Concatenates posed visual meshes into one vertex/face buffer; link ids in first-seen order."""

    def __init__(self):
        self.links: list = []
        self._verts, self._vlink, self._faces, self._nv = [], [], [], 0

    def add(self, link, V: np.ndarray, F: np.ndarray) -> None:
        if link not in self.links:
            self.links.append(link)
        self._verts.append(V)
        self._vlink.append(np.full(len(V), self.links.index(link), np.int32))
        self._faces.append(F + self._nv)
        self._nv += len(V)

    def __bool__(self) -> bool:
        return bool(self._verts)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """vertices (V, 3) float64, vertex_link (V,) int32, faces (F, 3) int32."""
        return (np.concatenate(self._verts).astype(np.float64), np.concatenate(self._vlink),
                np.concatenate(self._faces).astype(np.int32))

# ----------------------------------------------------------------------------------------------------- MJCF impl
def _model_from_mj(m, src: str, base_body: str | None, visual_groups: tuple) -> RobotModel:
    import mujoco

    nb = m.nbody
    if base_body is None:
        roots = [b for b in range(1, nb) if m.body_parentid[b] == 0]
        if len(roots) != 1:
            names = [m.body(b).name for b in roots]
            raise ValueError(f"MJCF {src}: world has {len(roots)} child bodies {names}; pass base_body=")
        bases = roots
    else:
        bases = []
        for name in [base_body] if isinstance(base_body, str) else list(base_body):
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            if b < 0:
                raise ValueError(f"MJCF {src}: no body named {name!r}")
            bases.append(b)
    # several roots: posed in their common parent's frame (their offsets from it become part of the FK)
    frame_parent = int(m.body_parentid[bases[0]]) if len(bases) > 1 else -1
    if len(bases) > 1 and any(int(m.body_parentid[b]) != frame_parent for b in bases):
        names = {m.body(b).name: m.body(int(m.body_parentid[b])).name for b in bases}
        raise ValueError(f"MJCF {src}: base bodies must share one parent body, got parents {names}")
    in_tree = np.zeros(nb, bool)
    in_tree[bases] = True
    for b in range(min(bases) + 1, nb):  # MuJoCo numbers bodies parents-first
        in_tree[b] |= in_tree[m.body_parentid[b]]
    bodies = [b for b in range(nb) if in_tree[b]]

    joints = []
    for b in bodies:
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            jt = int(m.jnt_type[j])
            if jt not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise ValueError(f"MJCF {src}: joint {m.joint(j).name!r} is free/ball; only hinge/slide supported")
            joints.append(j)
    joint_names = [m.joint(j).name for j in joints]
    col = {j: i for i, j in enumerate(joints)}

    # per body: fixed offset from parent, then its joints in order (as mj_kinematics composes them)
    chain = []
    for b in bodies:
        T0 = make_T(quat_matrix(m.body_quat[b]), m.body_pos[b])
        parent = m.body_parentid[b] if b not in bases else -1
        js = [
            (col[j], int(m.jnt_type[j]), m.jnt_pos[j].copy(), m.jnt_axis[j].copy(), float(m.qpos0[m.jnt_qposadr[j]]))
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])
        ]
        chain.append((b, parent, T0 if (b not in bases or frame_parent >= 0) else np.eye(4), js))
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)

    # geometry: visual geoms of the subtree, expressed in their body frame
    meshes = _LinkMeshes()  # links are MuJoCo body ids
    for g in range(m.ngeom):
        b = int(m.geom_bodyid[g])
        if not in_tree[b] or int(m.geom_group[g]) not in visual_groups:
            continue
        V, F = weld(*_mj_geom_mesh(m, g, src))
        Tg = make_T(quat_matrix(m.geom_quat[g]), m.geom_pos[g])
        meshes.add(b, V @ Tg[:3, :3].T + Tg[:3, 3], F)
    if not meshes:
        raise ValueError(f"MJCF {src}: no geoms of groups {visual_groups} under the base body")
    link_pos = {b: i for i, b in enumerate(bodies)}
    link_bodies = meshes.links
    link_idx = np.array([link_pos[b] for b in link_bodies])

    def fk(q: np.ndarray) -> np.ndarray:
        n = len(q)
        T = np.empty((len(bodies), n, 4, 4))
        for i, (b, parent, T0, js) in enumerate(chain):
            Tb = np.broadcast_to(T0, (n, 4, 4)) if parent < 0 else T[link_pos[parent]] @ T0
            for c, jt, p, a, q0 in js:
                Tj = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
                if jt == hinge:  # rotation about the axis through the anchor p: Trans(p) Rot Trans(-p)
                    R = axis_angle_batch(a, q[:, c] - q0)
                    Tj[:, :3, :3] = R
                    Tj[:, :3, 3] = p - R @ p
                else:
                    Tj[:, :3, 3] = (q[:, c] - q0)[:, None] * (a / np.linalg.norm(a))
                Tb = Tb @ Tj
            T[i] = Tb
        return np.ascontiguousarray(np.swapaxes(T[link_idx], 0, 1))  # (L, N, 4, 4) -> (N, L, 4, 4)

    vertices, vertex_link, faces = meshes.arrays()
    return RobotModel(
        joint_names=joint_names,
        link_names=[m.body(b).name for b in link_bodies],
        vertices=vertices,
        vertex_link=vertex_link,
        faces=faces,
        _fk=fk,
        source=src,
    )


def _mj_geom_mesh(m, g: int, src: str):
    import mujoco
    import trimesh

    t = int(m.geom_type[g])
    size = m.geom_size[g]
    if t == int(mujoco.mjtGeom.mjGEOM_MESH):
        mid = int(m.geom_dataid[g])
        va, vn = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        fa, fn = m.mesh_faceadr[mid], m.mesh_facenum[mid]
        return m.mesh_vert[va : va + vn].astype(np.float64), m.mesh_face[fa : fa + fn].astype(np.int32)
    if t == int(mujoco.mjtGeom.mjGEOM_BOX):
        tm = trimesh.creation.box(extents=2 * size)
    elif t == int(mujoco.mjtGeom.mjGEOM_SPHERE):
        tm = trimesh.creation.icosphere(subdivisions=4, radius=size[0])
    elif t == int(mujoco.mjtGeom.mjGEOM_CYLINDER):
        tm = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=64)
    elif t == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
        tm = trimesh.creation.capsule(radius=size[0], height=2 * size[1], count=[64, 32])
    else:
        raise ValueError(f"MJCF {src}: geom {m.geom(g).name or g} has unsupported type {t} for rendering")
    return np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int32)


# ----------------------------------------------------------------------------------------------------- URDF impl
def _origin(el) -> np.ndarray:
    o = el.find("origin") if el is not None else None
    if o is None:
        return np.eye(4)
    xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
    return make_T(rpy_matrix(rpy), xyz)


def resolve_mesh_path(filename: str, urdf_path: Path, package_dirs: dict[str, str]) -> tuple[Path | None, list[str]]:
    """package://, file:// and relative mesh references -> an existing file (and the candidates tried)."""
    tried = []
    if filename.startswith("file://"):
        cands = [Path(filename[len("file://") :])]
    elif filename.startswith("package://"):
        pkg, _, rel = filename[len("package://") :].partition("/")
        cands = []
        if pkg in package_dirs:
            cands.append(Path(package_dirs[pkg]) / rel)
        for parent in [urdf_path.parent, *urdf_path.parent.parents][:6]:  # a ROS-style tree: <pkg>/urdf/x.urdf
            if parent.name == pkg:
                cands.append(parent / rel)
            cands.append(parent / pkg / rel)
            cands.append(parent / rel)
    else:
        p = Path(filename)
        cands = [p if p.is_absolute() else urdf_path.parent / p]
    for c in cands:
        tried.append(str(c))
        if c.is_file():
            return c, tried
    return None, tried


def load_mesh_file(path: Path, what: str):
    """(V, 3), (F, 3) of a mesh file, all objects of a multi-object file merged with their scene transforms."""
    import trimesh

    ext = path.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise ValueError(f"{what}: unsupported mesh format {ext!r} ({path}); supported: {', '.join(MESH_EXTENSIONS)}")
    try:
        # process=False: keep the file's vertices/faces as they are (no merging that could alter silhouettes)
        tm = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:
        hint = " (.dae needs pycollada)" if ext == ".dae" else ""
        raise ValueError(f"{what}: could not read mesh {path}{hint}: {e}") from e
    V, F = np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int32)
    if len(F) == 0:
        raise ValueError(f"{what}: mesh {path} has no triangles")
    return V, F


def _urdf_visual_mesh(vis, urdf_path: Path, package_dirs, what: str):
    import trimesh

    geom = vis.find("geometry")
    if geom is None or len(geom) == 0:
        raise ValueError(f"{what}: <visual> without <geometry>")
    g = geom[0]
    if g.tag == "mesh":
        fn = g.get("filename")
        if not fn:
            raise ValueError(f"{what}: <mesh> without filename")
        p, tried = resolve_mesh_path(fn, urdf_path, package_dirs)
        if p is None:
            raise FileNotFoundError(f"{what}: mesh {fn!r} not found; tried: {', '.join(tried)}")
        V, F = load_mesh_file(p, what)
        scale = np.array([float(v) for v in g.get("scale", "1 1 1").split()])
        return V * scale, F
    if g.tag == "box":
        tm = trimesh.creation.box(extents=[float(v) for v in g.get("size").split()])
    elif g.tag == "cylinder":
        tm = trimesh.creation.cylinder(radius=float(g.get("radius")), height=float(g.get("length")), sections=64)
    elif g.tag == "sphere":
        tm = trimesh.creation.icosphere(subdivisions=4, radius=float(g.get("radius")))
    else:
        raise ValueError(f"{what}: unsupported geometry <{g.tag}>")
    return np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int32)


def _load_urdf(urdf_path: Path, package_dirs) -> RobotModel:
    import pytorch_kinematics as pk
    import torch

    if not urdf_path.is_file():
        raise FileNotFoundError(f"URDF {urdf_path} does not exist")
    text = urdf_path.read_text()
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise ValueError(f"URDF {urdf_path}: not valid XML: {e}") from e

    joints = {j.get("name"): j for j in root.findall("joint")}
    mimic = {}
    for name, j in joints.items():
        mm = j.find("mimic")
        if mm is not None:
            mimic[name] = (mm.get("joint"), float(mm.get("multiplier", 1.0)), float(mm.get("offset", 0.0)))
            if mm.get("joint") not in joints:
                raise ValueError(f"URDF {urdf_path}: joint {name!r} mimics unknown joint {mm.get('joint')!r}")
        if j.get("type") in ("floating", "planar"):
            raise ValueError(f"URDF {urdf_path}: joint {name!r} of type {j.get('type')} is not supported")

    # pk's bundled parser chokes on <transmission> for some files and prints warnings for others; FK needs none of it
    stripped = re.sub(r"<transmission\b.*?</transmission>", "", text, flags=re.S)
    chain = pk.build_chain_from_urdf(stripped.encode()).to(dtype=torch.float64)
    pk_names = chain.get_joint_parameter_names()
    joint_names = [n for n in pk_names if n not in mimic]
    src_col = {n: i for i, n in enumerate(joint_names)}

    def mimic_value(name, q):  # mimic of a mimic resolves recursively
        tgt, mult, off = mimic[name]
        base = q[:, src_col[tgt]] if tgt in src_col else mimic_value(tgt, q)
        return mult * base + off

    # geometry: every <visual> of every link
    meshes = _LinkMeshes()  # links are URDF link names
    for link in root.findall("link"):
        lname = link.get("name")
        for k, vis in enumerate(link.findall("visual")):
            what = f"URDF {urdf_path}: link {lname!r} visual #{k}"
            V, F = weld(*_urdf_visual_mesh(vis, urdf_path, package_dirs, what))
            To = _origin(vis)
            meshes.add(lname, V @ To[:3, :3].T + To[:3, 3], F)
    if not meshes:
        raise ValueError(f"URDF {urdf_path}: no <visual> geometry")
    link_names = meshes.links
    frame_names = chain.get_frame_names(exclude_fixed=False)
    missing = [n for n in link_names if n not in frame_names]
    if missing:
        raise ValueError(f"URDF {urdf_path}: links {missing} are not connected to the root {frame_names[0]!r}")
    frame_idx = chain.get_frame_indices(*link_names)

    def fk(q: np.ndarray) -> np.ndarray:
        th = np.empty((len(q), len(pk_names)))
        for i, n in enumerate(pk_names):
            th[:, i] = mimic_value(n, q) if n in mimic else q[:, src_col[n]]
        with torch.no_grad():
            T = chain.forward_kinematics_tensor(torch.from_numpy(th))  # (num_frames, N, 4, 4)
        return np.ascontiguousarray(T[frame_idx].numpy().swapaxes(0, 1))  # (L, N, 4, 4) -> (N, L, 4, 4)

    vertices, vertex_link, faces = meshes.arrays()
    return RobotModel(
        joint_names=joint_names,
        link_names=link_names,
        vertices=vertices,
        vertex_link=vertex_link,
        faces=faces,
        _fk=fk,
        source=str(urdf_path),
    )
