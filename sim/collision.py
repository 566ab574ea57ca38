"""Exact collision of a vertical robot cylinder with a triangle mesh.

The robot body is the solid cylinder of radius ``r`` around the vertical axis through
(x, y), between heights ``z0 < z1`` (world frame, m).  A triangle meets it exactly when
the part of the triangle inside the slab z0 <= z <= z1, projected onto the ground plane,
comes within ``r`` of (x, y).  So the one quantity both paths compute is the
**horizontal clearance**: the 2D distance from (x, y) to the projection of (mesh ∩ slab).
Collision is ``clearance < r``.

* :func:`horizontal_clearance` (the fast path): candidate triangles by bounding box, clipped
  to the slab in vectorised numpy (Sutherland–Hodgman for two planes, boundary order kept),
  projected to z = 0, fan-triangulated (degenerate triangles of vertical walls are fine for
  open3d's closest-point query) and measured with
  ``open3d.t.geometry.RaycastingScene.compute_distance`` from (x, y, 0).
* :func:`horizontal_clearance_reference`: the literal definition, one triangle at a time in
  float64 Python: clip, project, point-in-polygon, distance to each edge.

tests/test_sim.py checks that they agree.
"""

from __future__ import annotations

import math

import numpy as np


def _o3d():
    import open3d as o3d  # lazy: loads open3d

    return o3d


class TriangleIndex:
    """Triangles (m, 3, 3) float64 of the obstacles with their bounding boxes, for queries.

    A uniform xy grid of ``cell`` m lists the triangles overlapping each cell, so a query
    touches only the triangles near the robot (a world has ~10^5 triangles).
    """

    def __init__(self, tris: np.ndarray, cell: float = 1.0):
        self.tris = np.ascontiguousarray(tris, np.float64).reshape(-1, 3, 3)
        self.lo = self.tris.min(1)
        self.hi = self.tris.max(1)
        self.cell = float(cell)
        self._grid: dict[tuple[int, int], np.ndarray] = {}
        if len(self.tris):
            c0 = np.floor(self.lo[:, :2] / self.cell).astype(np.int64)
            c1 = np.floor(self.hi[:, :2] / self.cell).astype(np.int64)
            buckets: dict[tuple[int, int], list[int]] = {}
            for t in range(len(self.tris)):
                for i in range(c0[t, 0], c1[t, 0] + 1):
                    for j in range(c0[t, 1], c1[t, 1] + 1):
                        buckets.setdefault((i, j), []).append(t)
            self._grid = {k: np.asarray(v, np.int64) for k, v in buckets.items()}

    def candidates(self, x: float, y: float, reach: float, z0: float, z1: float) -> np.ndarray:
        """Indices of triangles whose box meets [x ± reach] x [y ± reach] x [z0, z1]."""
        if not self._grid:
            return np.zeros(0, np.int64)
        i0, i1 = math.floor((x - reach) / self.cell), math.floor((x + reach) / self.cell)
        j0, j1 = math.floor((y - reach) / self.cell), math.floor((y + reach) / self.cell)
        parts = [self._grid[(i, j)] for i in range(i0, i1 + 1) for j in range(j0, j1 + 1) if (i, j) in self._grid]
        if not parts:
            return np.zeros(0, np.int64)
        idx = np.unique(np.concatenate(parts))
        lo, hi = self.lo[idx], self.hi[idx]
        keep = ((lo[:, 0] <= x + reach) & (hi[:, 0] >= x - reach) & (lo[:, 1] <= y + reach)
                & (hi[:, 1] >= y - reach) & (lo[:, 2] <= z1) & (hi[:, 2] >= z0))
        return idx[keep]


def clip_to_slab(tris: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """Clip triangles (m, 3, 3) to z0 <= z <= z1, vectorised.

    Returns polygons (m, 9, 3) in boundary order, packed to the front, and the vertex
    counts (m,) (0: the triangle misses the slab).  Each edge a -> b contributes its start
    vertex if inside, then its crossings of the two planes in order along the edge.
    """
    m = len(tris)
    a = tris
    b = np.roll(tris, -1, axis=1)  # edge k: vertex k -> vertex k+1
    za, zb = a[..., 2], b[..., 2]
    inside = (za >= z0) & (za <= z1)
    dz = zb - za
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (z0 - za) / dz
        t1 = (z1 - za) / dz
    c0 = (dz != 0) & (t0 > 0) & (t0 < 1)
    c1 = (dz != 0) & (t1 > 0) & (t1 < 1)
    t0 = np.where(c0, t0, 0.0)
    t1 = np.where(c1, t1, 0.0)
    # order the two crossings along the edge
    first_t = np.where(t0 <= t1, t0, t1)
    second_t = np.where(t0 <= t1, t1, t0)
    first_ok = np.where(t0 <= t1, c0, c1)
    second_ok = np.where(t0 <= t1, c1, c0)
    d = b - a
    p_first = a + first_t[..., None] * d
    p_second = a + second_t[..., None] * d
    slots = np.stack([a, p_first, p_second], axis=2).reshape(m, 9, 3)
    ok = np.stack([inside, first_ok, second_ok], axis=2).reshape(m, 9)
    order = np.argsort(~ok, axis=1, kind="stable")
    poly = np.take_along_axis(slots, order[..., None], axis=1)
    return poly, ok.sum(1)


def horizontal_clearance(index: TriangleIndex, x: float, y: float, z0: float, z1: float,
                         reach: float) -> float:
    """2D distance (m) from (x, y) to the obstacles' part in the slab [z0, z1], projected;
    ``inf`` when nothing is within ``reach`` m (the result is exact below ``reach``)."""
    idx = index.candidates(x, y, reach, z0, z1)
    if len(idx) == 0:
        return math.inf
    poly, n = clip_to_slab(index.tris[idx], z0, z1)
    keep = n > 0
    if not keep.any():
        return math.inf
    poly, n = poly[keep], n[keep]
    # fan (0, k, k+1), k = 1 .. n-2; a polygon of 1 or 2 points becomes one degenerate triangle
    k = np.arange(1, 8)
    valid = k[None, :] <= np.maximum(n[:, None] - 2, 1)
    i1 = np.minimum(k[None, :], n[:, None] - 1)
    i2 = np.minimum(k[None, :] + 1, n[:, None] - 1)
    rows = np.broadcast_to(np.arange(len(poly))[:, None], valid.shape)
    r = rows[valid]
    tri = np.stack([poly[r, 0], poly[r, i1[valid]], poly[r, i2[valid]]], axis=1)
    tri[..., 2] = 0.0
    o3d = _o3d()
    scene = o3d.t.geometry.RaycastingScene()
    verts = np.ascontiguousarray(tri.reshape(-1, 3), np.float32)
    faces = np.arange(len(verts), dtype=np.uint32).reshape(-1, 3)
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(faces))
    q = o3d.core.Tensor(np.array([[x, y, 0.0]], np.float32))
    d = float(scene.compute_distance(q).numpy()[0])
    return d if d <= reach else math.inf


# ----------------------------------------------------------------------------- reference


def _clip_polygon(poly: list, z: float, keep_above: bool) -> list:
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina = a[2] >= z if keep_above else a[2] <= z
        inb = b[2] >= z if keep_above else b[2] <= z
        if ina:
            out.append(a)
        if ina != inb:
            t = (z - a[2]) / (b[2] - a[2])
            out.append(tuple(a[k] + t * (b[k] - a[k]) for k in range(3)))
    return out


def _seg_dist(px, py, ax, ay, bx, by) -> float:
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0 else max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / L2))
    return math.hypot(px - (ax + t * dx), py - (ay + t * dy))


def _inside_convex(px, py, pts) -> bool:
    sign = 0
    n = len(pts)
    for i in range(n):
        ax, ay = pts[i]
        bx, by = pts[(i + 1) % n]
        cr = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
        if abs(cr) < 1e-15:
            continue
        s = 1 if cr > 0 else -1
        if sign == 0:
            sign = s
        elif s != sign:
            return False
    return sign != 0


def horizontal_clearance_reference(tris: np.ndarray, x: float, y: float, z0: float, z1: float) -> float:
    """The literal definition over every triangle (slow): see the module docstring."""
    best = math.inf
    for tri in np.asarray(tris, np.float64).reshape(-1, 3, 3):
        poly = [tuple(float(c) for c in v) for v in tri]
        poly = _clip_polygon(poly, z0, keep_above=True)
        if poly:
            poly = _clip_polygon(poly, z1, keep_above=False)
        if not poly:
            continue
        pts = [(p[0], p[1]) for p in poly]
        if len(pts) >= 3 and _inside_convex(x, y, pts):
            return 0.0
        for i in range(len(pts)):
            ax, ay = pts[i]
            bx, by = pts[(i + 1) % len(pts)]
            best = min(best, _seg_dist(x, y, ax, ay, bx, by))
    return best
