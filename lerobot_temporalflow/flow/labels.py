"""Robot-surface temporal flow labels, paper §III-B: eq. (projection), (normalizedflow), (patchflow)."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from lerobot_temporalflow.constants import PATCH_SIZE
from lerobot_temporalflow.flow.camera import Camera
from lerobot_temporalflow.flow.render import Renderer, RenderBuffers
from lerobot_temporalflow.flow.robot import RobotModel


@dataclass(frozen=True)
class LabelParams:
    """Thresholds of §III-B; defaults are the paper's."""

    max_residual_m: float = 0.005  # 3-D residual of the nearest-pixel correspondence
    min_coverage: float = 0.1  # M(k) = 1[c(k) >= 0.1]
    patch: int = PATCH_SIZE
    cull: bool = True  # back-face culling: identical output on closed meshes, and fewer triangles to raster

    def __post_init__(self):
        if not self.max_residual_m > 0:
            raise ValueError(f"max_residual_m must be > 0, got {self.max_residual_m}")
        if not 0 <= self.min_coverage <= 1:
            raise ValueError(f"min_coverage must be in [0, 1], got {self.min_coverage}")


@dataclass
class FlowLabels:
    """flow (N, G, G, 2) float32, normalized by the plane size, x then y; coverage (N, G, G) float32 = |V_k|/|S_k|;
    mask (N, G, G) bool = coverage >= min_coverage; count (N, G, G) uint8 = |V_k|."""

    flow: np.ndarray
    coverage: np.ndarray
    mask: np.ndarray
    count: np.ndarray


@numba.njit(cache=True, nogil=True)
def _pair_flow(link_s, xl_s, link_t, xl_t, P_s, P_t, x0, y0, x1, y1, rx0, ry0, rx1, ry1, size, patch, max_res2,
               znear, fsum, cnt):
    for py in range(ry0, ry1):
        for px in range(rx0, rx1):
            l = link_s[py, px]
            if l < 0:
                continue
            X, Y, Z = xl_s[py, px, 0], xl_s[py, px, 1], xl_s[py, px, 2]
            A = P_s[l]
            ws = A[2, 0] * X + A[2, 1] * Y + A[2, 2] * Z + A[2, 3]
            us = (A[0, 0] * X + A[0, 1] * Y + A[0, 2] * Z + A[0, 3]) / ws
            vs = (A[1, 0] * X + A[1, 1] * Y + A[1, 2] * Z + A[1, 3]) / ws
            B = P_t[l]  # eq. (projection): the link-frame point moved with target-time FK, projected at t
            wt = B[2, 0] * X + B[2, 1] * Y + B[2, 2] * Z + B[2, 3]
            if wt <= znear:
                continue
            ut = (B[0, 0] * X + B[0, 1] * Y + B[0, 2] * Z + B[0, 3]) / wt
            vt = (B[1, 0] * X + B[1, 1] * Y + B[1, 2] * Z + B[1, 3]) / wt
            if not (ut >= x0 and ut < x1 and vt >= y0 and vt < y1):
                continue
            qx, qy = int(ut), int(vt)  # nearest pixel: the one whose cell [i, i+1) holds the point
            if link_t[qy, qx] != l:
                continue
            dx = xl_t[qy, qx, 0] - X
            dy = xl_t[qy, qx, 1] - Y
            dz = xl_t[qy, qx, 2] - Z
            if dx * dx + dy * dy + dz * dz > max_res2:  # residual in the link frame == in the base frame (rigid)
                continue
            r, c = py // patch, px // patch
            fsum[r, c, 0] += (ut - us) / size  # eq. (normalizedflow)
            fsum[r, c, 1] += (vt - vs) / size
            cnt[r, c] += 1


def pair_flow(
    src: RenderBuffers,
    tgt: RenderBuffers,
    P_src: np.ndarray,
    P_tgt: np.ndarray,
    valid,
    size: int,
    params: LabelParams,
    znear: float = 1e-3,
):
    """One (s, t) pair -> (G, G, 2) float64 patch-mean flow, (G, G) int count. P_*: (L, 3, 4) link->plane."""
    G = size // params.patch
    fsum = np.zeros((G, G, 2))
    cnt = np.zeros((G, G), np.int64)
    x0, y0, x1, y1 = valid
    sx0, sy0, sx1, sy1 = src.bbox  # only source robot pixels carry flow; the target lookup stays in `valid`
    _pair_flow(
        src.link, src.xl, tgt.link, tgt.xl, P_src, P_tgt, x0, y0, x1, y1, max(x0, sx0), max(y0, sy0), min(x1, sx1),
        min(y1, sy1), float(size), params.patch, params.max_residual_m**2, znear, fsum, cnt,
    )
    # eq. (patchflow): masked arithmetic mean over V_k
    flow = np.where(cnt[..., None] > 0, fsum / np.maximum(cnt, 1)[..., None], 0.0)
    return flow, cnt


def finalize(flows: np.ndarray, counts: np.ndarray, params: LabelParams) -> FlowLabels:
    """Stack per-pair results; coverage c(k) = |V_k| / |S_k| over the full patch area (background included)."""
    n = params.patch * params.patch
    coverage = (counts / n).astype(np.float32)
    return FlowLabels(
        flow=flows.astype(np.float32),
        coverage=coverage,
        mask=coverage >= np.float32(params.min_coverage),
        count=counts.astype(np.uint8),
    )


def _check_q(q, robot: RobotModel, what: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != robot.dof:
        raise ValueError(f"{what}: expected shape (N, {robot.dof}) for joints {robot.joint_names}, got {q.shape}")
    return q


def compute_flow_labels(
    robot: RobotModel,
    cam: Camera,
    q_src,
    q_tgt,
    cam_tgt: Camera | None = None,
    params: LabelParams | None = None,
    renderer: Renderer | None = None,
) -> FlowLabels:
    """Labels for N independent (source, target) pairs; q_* (N, dof). `cam` is the camera at the source times (and at
    the target times unless `cam_tgt` is given); per-frame extrinsics must have N frames. Pairs with a non-finite
    joint value get an all-false mask."""
    params = params or LabelParams()
    q_src = _check_q(q_src, robot, "q_src")
    q_tgt = _check_q(q_tgt, robot, "q_tgt")
    if len(q_src) != len(q_tgt):
        raise ValueError(f"q_src has {len(q_src)} rows, q_tgt {len(q_tgt)}")
    cam_tgt = cam_tgt or cam
    if cam_tgt.mapping.A.tolist() != cam.mapping.A.tolist():
        raise ValueError("cam and cam_tgt must share intrinsics and image transform (only extrinsics may differ)")
    n = len(q_src)
    size, m = cam.plane_size, cam.mapping
    renderer = renderer or Renderer(robot, size, cull=params.cull)
    finite = np.isfinite(q_src).all(1) & np.isfinite(q_tgt).all(1)
    T_s = robot.fk(np.where(finite[:, None], q_src, 0.0))  # (N, L, 4, 4)
    T_t = robot.fk(np.where(finite[:, None], q_tgt, 0.0))
    P_s, P_t = cam.projections(n), cam_tgt.projections(n)  # (N, 3, 4)
    G = size // params.patch
    flows, counts = np.zeros((n, G, G, 2)), np.zeros((n, G, G), np.int64)
    a, b = None, None
    for i in range(n):
        if not finite[i]:
            continue
        Ls, Lt = P_s[i] @ T_s[i], P_t[i] @ T_t[i]  # (L, 3, 4) link->plane at s and t
        a = renderer.render(Ls, m.valid, m.mirrored, cam.znear, out=a)
        b = renderer.render(Lt, m.valid, m.mirrored, cam.znear, out=b)
        flows[i], counts[i] = pair_flow(a, b, Ls, Lt, m.valid, size, params, cam.znear)
    return finalize(flows, counts, params)


def label_sequence(
    robot: RobotModel,
    cam: Camera,
    q,
    intervals,
    params: LabelParams | None = None,
    renderer: Renderer | None = None,
) -> dict[int, FlowLabels]:
    """Labels of every frame t of one episode for each rho: flow from t - rho to t. Each frame is rendered once (it is
    the target of (t-rho, t) and the source of (t, t+rho)); a ring buffer keeps the last max(rho)+1 renders.
    Frames with t - rho < 0, or with a non-finite joint value at s or t, get an all-false mask."""
    params = params or LabelParams()
    q = _check_q(q, robot, "q")
    n = len(q)
    size, m = cam.plane_size, cam.mapping
    if cam.per_frame and len(cam.T_cam_from_base) != n:
        raise ValueError(f"camera has {len(cam.T_cam_from_base)} per-frame extrinsics for an episode of {n} frames")
    renderer = renderer or Renderer(robot, size, cull=params.cull)
    finite = np.isfinite(q).all(1)
    T = robot.fk(np.where(finite[:, None], q, 0.0))  # (n, L, 4, 4)
    P = cam.projections(n)  # (n, 3, 4)
    LP = np.einsum("nij,nljk->nlik", P, T)  # (n, L, 3, 4) link->plane per frame
    G = size // params.patch
    rmax = max(intervals)
    ring: list[RenderBuffers | None] = [None] * (rmax + 1)
    flows = {r: np.zeros((n, G, G, 2)) for r in intervals}
    counts = {r: np.zeros((n, G, G), np.int64) for r in intervals}
    for t in range(n):
        slot = t % (rmax + 1)
        if finite[t]:
            ring[slot] = renderer.render(np.ascontiguousarray(LP[t]), m.valid, m.mirrored, cam.znear, out=ring[slot])
        for r in intervals:
            s = t - r
            if s < 0 or not (finite[s] and finite[t]):
                continue
            flows[r][t], counts[r][t] = pair_flow(
                ring[s % (rmax + 1)], ring[slot], LP[s], LP[t], m.valid, size, params, cam.znear
            )
    return {r: finalize(flows[r], counts[r], params) for r in intervals}
