"""Robot-only position + link-ID renderer on the policy plane (paper §III-B: "a robot-only renderer gives each visible
robot source pixel p its 3-D surface intersection and owning link").

A z-buffer triangle rasterizer in numba, rendering directly at 224x224 with the policy-plane intrinsics (exact for a
pinhole, and cheaper than rendering at the camera's size and resizing: one raster, no resample; the mapping is
flow/policy_plane.py's, pinned to pi05's preprocessing by tests/flow/test_policy_plane.py). Per pixel it returns the
owning link and the surface point *in that link's frame* (perspective-correct barycentrics of the winning triangle at
the pixel centre), so transporting a point to another time is one projection with that time's link->image matrix, and
the 5 mm residual test needs no inverse transform (a rigid motion preserves distances).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from lerobot_temporalflow.flow.camera import Camera
from lerobot_temporalflow.flow.robot import RobotModel


@numba.njit(cache=True, nogil=True)
def _project_vertices(verts, vlink, link_P, sx, sy, sw, ipix):
    for i in range(verts.shape[0]):
        P = link_P[vlink[i]]
        x, y, z = verts[i, 0], verts[i, 1], verts[i, 2]
        u = P[0, 0] * x + P[0, 1] * y + P[0, 2] * z + P[0, 3]
        v = P[1, 0] * x + P[1, 1] * y + P[1, 2] * z + P[1, 3]
        w = P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + P[2, 3]  # camera-frame depth (K' has last row 0 0 1)
        sw[i] = w
        if w != 0.0:
            sx[i] = u / w
            sy[i] = v / w
        else:
            sx[i] = 0.0
            sy[i] = 0.0
        # floor(s - 0.5): the pixel-centre column/row just left of/above the vertex. floor is monotonic, so a triangle
        # whose three vertices share it in x (or y) contains no pixel centre: most triangles at 224² are sub-pixel and
        # are rejected from these 8 bytes instead of six doubles
        ipix[i, 0] = int(math.floor(min(max(sx[i], -1e6), 1e6) - 0.5))
        ipix[i, 1] = int(math.floor(min(max(sy[i], -1e6), 1e6) - 0.5))


@numba.njit(cache=True, nogil=True)
def _candidates(faces, ipix, sw, znear, out):
    """Branch-free first pass: indices of faces whose bbox holds a pixel centre and that lie in front of the camera.
    Most triangles at 224² are sub-pixel; a compacting loop rejects them with no branch to mispredict."""
    n = 0
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        k = not ((ipix[a, 0] == ipix[b, 0]) & (ipix[b, 0] == ipix[c, 0]))
        k &= not ((ipix[a, 1] == ipix[b, 1]) & (ipix[b, 1] == ipix[c, 1]))
        # near-plane clipping is not implemented: triangles touching z <= znear are dropped (documented limitation)
        k &= (sw[a] > znear) & (sw[b] > znear) & (sw[c] > znear)
        out[n] = f
        n += k
    return n


@numba.njit(cache=True, nogil=True)
def _rasterize(faces, sx, sy, sw, ipix, x0, y0, x1, y1, front_sign, cull, znear, depth, fid, cand):
    n = _candidates(faces, ipix, sw, znear, cand)
    for j in range(n):
        f = cand[j]
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay, bx, by, cx, cy = sx[a], sy[a], sx[b], sy[b], sx[c], sy[c]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if area == 0.0 or (cull and area * front_sign <= 0.0):
            continue
        # pixel centres (i + 0.5) inside the bbox, from the floors of _project_vertices, clamped to the content rect
        ia0, ib0, ic0 = ipix[a, 0], ipix[b, 0], ipix[c, 0]
        ia1, ib1, ic1 = ipix[a, 1], ipix[b, 1], ipix[c, 1]
        ix0 = max(min(ia0, ib0, ic0) + 1, x0)
        ix1 = min(max(ia0, ib0, ic0), x1 - 1)
        iy0 = max(min(ia1, ib1, ic1) + 1, y0)
        iy1 = min(max(ia1, ib1, ic1), y1 - 1)
        if ix0 > ix1 or iy0 > iy1:
            continue
        inv = 1.0 / area
        ia, ib, ic = 1.0 / sw[a], 1.0 / sw[b], 1.0 / sw[c]
        for py in range(iy0, iy1 + 1):
            fy = py + 0.5
            for px in range(ix0, ix1 + 1):
                fx = px + 0.5
                e0 = ((bx - fx) * (cy - fy) - (by - fy) * (cx - fx)) * inv
                if e0 < 0.0:
                    continue
                e1 = ((cx - fx) * (ay - fy) - (cy - fy) * (ax - fx)) * inv
                if e1 < 0.0:
                    continue
                e2 = ((ax - fx) * (by - fy) - (ay - fy) * (bx - fx)) * inv
                if e2 < 0.0:
                    continue
                z = 1.0 / (e0 * ia + e1 * ib + e2 * ic)  # 1/z is affine in screen space
                if z < depth[py, px]:
                    depth[py, px] = z
                    fid[py, px] = f


@numba.njit(cache=True, nogil=True)
def _resolve(faces, verts, vlink, sx, sy, sw, fid, link, xl):
    """Per pixel: owning link and the exact surface point (link frame); returns the robot pixels' bbox."""
    H, W = fid.shape
    bx0, by0, bx1, by1 = W, H, 0, 0
    for py in range(H):
        fy = py + 0.5
        for px in range(W):
            f = fid[py, px]
            if f < 0:
                link[py, px] = -1
                continue
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            ax, ay, bx, by, cx, cy = sx[a], sy[a], sx[b], sy[b], sx[c], sy[c]
            fx = px + 0.5
            inv = 1.0 / ((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))
            e0 = ((bx - fx) * (cy - fy) - (by - fy) * (cx - fx)) * inv / sw[a]
            e1 = ((cx - fx) * (ay - fy) - (cy - fy) * (ax - fx)) * inv / sw[b]
            e2 = ((ax - fx) * (by - fy) - (ay - fy) * (bx - fx)) * inv / sw[c]
            s = e0 + e1 + e2  # perspective-correct barycentrics: exact surface point on the pixel-centre ray
            for k in range(3):
                xl[py, px, k] = (e0 * verts[a, k] + e1 * verts[b, k] + e2 * verts[c, k]) / s
            link[py, px] = vlink[a]
            bx0, by0, bx1, by1 = min(bx0, px), min(by0, py), max(bx1, px + 1), max(by1, py + 1)
    return bx0, by0, bx1, by1


@dataclass
class RenderBuffers:
    """link (S, S) int32, -1 = background; xl (S, S, 3) float64 surface point in its link's frame; depth (S, S);
    bbox (x0, y0, x1, y1) of the robot pixels (empty when x0 >= x1)."""

    link: np.ndarray
    xl: np.ndarray
    depth: np.ndarray
    bbox: tuple = (0, 0, 0, 0)


class Renderer:
    """Renders one robot on one policy plane; buffers are reused between calls (copy what you keep)."""

    def __init__(self, robot: RobotModel, size: int, cull: bool = True):
        self.robot = robot
        self.size = int(size)
        self.cull = bool(cull)
        self.verts = np.ascontiguousarray(robot.vertices, dtype=np.float64)
        self.vlink = np.ascontiguousarray(robot.vertex_link, dtype=np.int32)
        self.faces = np.ascontiguousarray(robot.faces, dtype=np.int32)
        n = len(self.verts)
        self._sx, self._sy, self._sw = np.empty(n), np.empty(n), np.empty(n)
        self._ipix = np.empty((n, 2), np.int32)
        self._cand = np.empty(len(self.faces), np.int64)

    def link_projections(self, P: np.ndarray, T_links: np.ndarray) -> np.ndarray:
        """(3, 4) base->plane and (L, 4, 4) base<-link -> (L, 3, 4) link->plane."""
        return np.ascontiguousarray(P @ T_links)

    def render(self, link_P: np.ndarray, valid, mirrored: bool, znear: float = 1e-3, out: RenderBuffers | None = None):
        S = self.size
        if out is None:
            out = RenderBuffers(np.empty((S, S), np.int32), np.zeros((S, S, 3)), np.empty((S, S)))
        out.depth.fill(np.inf)
        fid = np.full((S, S), -1, np.int32)
        _project_vertices(self.verts, self.vlink, np.ascontiguousarray(link_P), self._sx, self._sy, self._sw, self._ipix)
        # front faces (counter-clockwise seen from outside) have negative signed area in a y-down image; a mirrored
        # plane mapping reverses that
        front_sign = 1.0 if mirrored else -1.0
        x0, y0, x1, y1 = valid
        _rasterize(
            self.faces, self._sx, self._sy, self._sw, self._ipix, x0, y0, x1, y1, front_sign, self.cull, znear,
            out.depth, fid, self._cand,
        )
        out.bbox = _resolve(self.faces, self.verts, self.vlink, self._sx, self._sy, self._sw, fid, out.link, out.xl)
        return out

    def render_camera(self, cam: Camera, T_links: np.ndarray, frame: int = 0, out: RenderBuffers | None = None):
        """Render with camera `cam` (its frame `frame` if per-frame) at link poses (L, 4, 4)."""
        P = cam.projections()[frame if cam.per_frame else 0]
        m = cam.mapping
        return self.render(self.link_projections(P, T_links), m.valid, m.mirrored, cam.znear, out)
