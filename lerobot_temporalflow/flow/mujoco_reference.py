"""Independent reference for the flow labels, built on MuJoCo alone: the test oracle (tests/flow/test_oracle.py)
and the baseline of benchmarks/labels.py. Also a way to check a new MJCF/URDF embodiment against MuJoCo's own
renderer.

It shares nothing with the pipeline under test except the robot's source file: geometry and visibility come from
MuJoCo's own segmentation + depth render (OpenGL), body poses from MjData after mj_kinematics, the camera from
MuJoCo's fovy model, and the policy-plane ops are applied by array indexing on the rendered 224 plane instead of being
folded into intrinsics."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco
import numpy as np


def compile_with_camera(xml: str, name: str = "oracle_cam") -> mujoco.MjModel:
    """Compile MJCF or URDF text with a fixed world camera added (posed later through m.cam_pos / m.cam_quat)."""
    spec = mujoco.MjSpec.from_string(xml)
    spec.worldbody.add_camera(name=name, pos=[0, 0, 0], quat=[1, 0, 0, 0], fovy=45)
    return spec.compile()


def urdf_for_mujoco(urdf_text: str, meshdir: str) -> str:
    """MuJoCo compiles URDF directly once told to keep visuals and not fuse static bodies."""
    tag = (
        f'<mujoco><compiler discardvisual="false" strippath="false" fusestatic="false" meshdir="{meshdir}"/>'
        "</mujoco>"
    )
    i = urdf_text.index(">", urdf_text.index("<robot")) + 1
    return urdf_text[:i] + tag + urdf_text[i:]


class MujocoOracle:
    def __init__(self, m: mujoco.MjModel, robot_bodies: list[str], joint_names: list[str], base_body: str,
                 size: int = 224, visual_group: int | None = 1, cam_name: str = "oracle_cam"):
        self.m, self.d = m, mujoco.MjData(m)
        self.size = size
        self.cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam_name)
        self.bodies = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in robot_bodies}
        self.base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, base_body)
        self.qadr = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in joint_names]
        self.renderer = mujoco.Renderer(m, size, size)
        self.opt = mujoco.MjvOption()
        # robosuite's grip_site_cylinder (models/assets/grippers/panda_gripper.xml) would occlude the gripper
        self.opt.sitegroup[:] = 0
        if visual_group is not None:
            self.opt.geomgroup[:] = 0
            self.opt.geomgroup[visual_group] = 1
        self.robot_geom = np.array([m.geom_bodyid[g] in self.bodies for g in range(m.ngeom)])
        if visual_group is not None:
            self.robot_geom &= m.geom_group == visual_group

    def set_camera(self, pos, quat_wxyz, fovy_deg):
        self.m.cam_pos[self.cam] = pos
        self.m.cam_quat[self.cam] = quat_wxyz
        self.m.cam_fovy[self.cam] = fovy_deg

    def _pose(self, q):
        self.d.qpos[:] = 0
        for a, v in zip(self.qadr, q):
            self.d.qpos[a] = v
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_camlight(self.m, self.d)  # without it cam_xpos stays stale

    def _render(self):
        r = self.renderer
        r.enable_segmentation_rendering()
        r.update_scene(self.d, camera=self.cam, scene_option=self.opt)
        seg = r.render().copy()
        r.disable_segmentation_rendering()
        r.enable_depth_rendering()
        r.update_scene(self.d, camera=self.cam, scene_option=self.opt)
        depth = r.render().astype(np.float64).copy()
        r.disable_depth_rendering()
        body = np.full(seg.shape[:2], -1)
        is_geom = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (seg[..., 0] >= 0)
        gid = np.where(is_geom, seg[..., 0], 0)
        robot = is_geom & self.robot_geom[gid]
        body[robot] = self.m.geom_bodyid[gid[robot]]
        return body, depth

    def camera_cv(self):
        """World<-camera rotation in OpenCV axes, position, focal length (pixels) and centre."""
        R = self.d.cam_xmat[self.cam].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        f = 0.5 * self.size / np.tan(np.deg2rad(self.m.cam_fovy[self.cam]) / 2)
        return R, self.d.cam_xpos[self.cam].copy(), f, self.size / 2

    def T_cam_from_base(self, q):
        """What a calibration would give the pipeline: base->camera in OpenCV axes."""
        self._pose(q)
        R, p, _, _ = self.camera_cv()
        Twc = np.eye(4); Twc[:3, :3] = R; Twc[:3, 3] = p
        Twb = np.eye(4); Twb[:3, :3] = self.d.xmat[self.base].reshape(3, 3); Twb[:3, 3] = self.d.xpos[self.base]
        return np.linalg.inv(Twc) @ Twb

    def frame(self, q) -> dict:
        """One render at configuration q: robot body id per pixel, depth, camera (OpenCV) and body poses."""
        self._pose(q)
        body, depth = self._render()
        R, p, f, c = self.camera_cv()
        return {"body": body, "depth": depth, "R": R, "p": p, "f": f, "c": c,
                "xpos": self.d.xpos.copy(), "xmat": self.d.xmat.reshape(-1, 3, 3).copy()}

    def pixel_flow(self, q_s, q_t, max_residual=0.005):
        return self.pixel_flow_frames(self.frame(q_s), self.frame(q_t), max_residual)

    def pixel_flow_frames(self, fs: dict, ft: dict, max_residual=0.005):
        """Per-pixel valid flow on the unrotated plane from two renders: (S, S) bool valid, (S, S, 2) flow / S."""
        S = self.size
        rows, cols = np.nonzero(fs["body"] >= 0)
        u, v = cols + 0.5, rows + 0.5
        z = fs["depth"][rows, cols]
        f, c = fs["f"], fs["c"]
        Xc = np.stack([(u - c) / f * z, (v - c) / f * z, z], 1)
        Xw = Xc @ fs["R"].T + fs["p"]
        b = fs["body"][rows, cols]
        Xb = np.einsum("nji,nj->ni", fs["xmat"][b], Xw - fs["xpos"][b])  # R_b(s)^T (X - p_b(s))
        Xt = np.einsum("nij,nj->ni", ft["xmat"][b], Xb) + ft["xpos"][b]
        R2, p2, f2, c2 = ft["R"], ft["p"], ft["f"], ft["c"]
        Xtc = (Xt - p2) @ R2
        ok = Xtc[:, 2] > 1e-6
        ut = f2 * Xtc[:, 0] / Xtc[:, 2] + c2
        vt = f2 * Xtc[:, 1] / Xtc[:, 2] + c2
        ok &= (ut >= 0) & (ut < S) & (vt >= 0) & (vt < S)
        qx, qy = np.clip(ut.astype(int), 0, S - 1), np.clip(vt.astype(int), 0, S - 1)
        ok &= ft["body"][qy, qx] == b
        zt = ft["depth"][qy, qx]
        Xhat = np.stack([(qx + 0.5 - c2) / f2 * zt, (qy + 0.5 - c2) / f2 * zt, zt], 1) @ R2.T + p2
        ok &= np.linalg.norm(Xhat - Xt, axis=1) <= max_residual
        valid = np.zeros((S, S), bool)
        flow = np.zeros((S, S, 2))
        valid[rows[ok], cols[ok]] = True
        flow[rows[ok], cols[ok], 0] = (ut[ok] - u[ok]) / S
        flow[rows[ok], cols[ok], 1] = (vt[ok] - v[ok]) / S
        return valid, flow

    def labels(self, q_s, q_t, op: str | None = None, content_rows: tuple[int, int] | None = None,
               patch: int = 14, min_coverage: float = 0.1, max_residual=0.005):
        """Patch labels after an image op applied to the rendered arrays, with pad rows outside content_rows cut."""
        return self.pool(*self.pixel_flow(q_s, q_t, max_residual), op, content_rows, patch, min_coverage)

    def pool(self, valid, flow, op=None, content_rows=None, patch: int = 14, min_coverage: float = 0.1):
        valid, flow = valid.copy(), flow.copy()
        if content_rows is not None:
            valid[: content_rows[0]] = False
            valid[content_rows[1]:] = False
        if op == "rot180":
            valid, flow = valid[::-1, ::-1], -flow[::-1, ::-1]
        elif op == "flip_h":
            valid, flow = valid[:, ::-1], flow[:, ::-1] * np.array([-1.0, 1.0])
        elif op is not None:
            raise ValueError(op)
        G = self.size // patch
        v = valid.reshape(G, patch, G, patch)  # (S, S) -> (G, p, G, p)
        fl = (flow * valid[..., None]).reshape(G, patch, G, patch, 2)
        cnt = v.sum(axis=(1, 3))
        fsum = fl.sum(axis=(1, 3))
        mean = np.where(cnt[..., None] > 0, fsum / np.maximum(cnt, 1)[..., None], 0.0)
        cov = cnt / patch**2
        return mean, cov >= min_coverage, cnt


def look_at_mj(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) looking from eye at target (camera -z forward, +y up)."""
    fwd = np.asarray(target, float) - np.asarray(eye, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    upv = np.cross(right, fwd)
    R = np.stack([right, upv, -fwd], 1)
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, R.reshape(-1))
    return q
