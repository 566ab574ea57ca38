"""The true scene of an evaluation sample: world meshes, their sampled surface points, a spatial
grid over them, the local ground under them (for PCF against the true world, see
:mod:`exaug.trainer.metrics`).

Frames and units: a world mesh (``world.ply`` of :func:`exaug.pipeline.truth.episode_truth`, written
by ``exaug synth``)
is in its episode's odometry frame, metres, z up; :meth:`TruthScenes.points` hands back
points in I_c's robot frame (x forward, y left) with z the height above the local ground.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from exaug.pipeline.errors import InputError
from exaug.pipeline.stores import ShardStore, store_height_band
from exaug.pipeline.truth import GROUND_Z, WORLD_MESH, episode_truth, truth_folder
from exaug.trainer.geometry import relative_pose

#: Grid cell [m] of the spatial index over a world's points: about the robot diameter, so a
#: cylinder query searches a handful of cells.
GRID_CELL = 0.5
#: Cell [m] of the local-ground map: a point's ground is the lowest mesh point in its cell and
#: the 8 around it (within 1.5 cells, ~0.3 m).
GROUND_CELL = 0.2
#: Mesh sampling density [points / m^2] of the local-ground map (0.1 m spacing, ~4 per cell).
GROUND_DENSITY = 100.0
#: Slack [m] of the height prefilter on a world's sampled points (global z against the band
#: shifted by the lowest and highest ground): the exact band test comes after the local
#: ground is subtracted, and that ground is a sampled minimum, a few cm above the true one.
BAND_SLACK = 0.05
#: Most samples drawn on one triangle: bounds the memory a single huge ground triangle costs
#: (at the default 400 / m^2 that is 500 m^2, larger than any synthetic world's triangles).
MAX_SAMPLES_PER_TRIANGLE = 200000
#: Sampled worlds one :class:`WorldCache` keeps before it starts over (a demo evaluates a few
#: dozen worlds; each holds ~1e6 points).
WORLD_CACHE_SIZE = 64
#: Queried (store, frame, reach) point sets :class:`TruthScenes` keeps: the samples of one
#: evaluation set (a few hundred) recur for every method.
NEAR_CACHE_SIZE = 4096


def read_ply_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of a triangle-mesh PLY file (open3d's reader)."""
    import open3d as o3d  # its import alone costs seconds: only when a true world is read

    mesh = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64)


def sample_mesh(V: np.ndarray, F: np.ndarray, density: float, zlo: float, zhi: float) -> np.ndarray:
    """Points (M, 3) sampled on the triangles that reach into [zlo, zhi]: ceil(area * density)
    per triangle (stratified enough for a cylinder test at 1/sqrt(density) spacing)."""
    if len(F) == 0:
        return np.zeros((0, 3))
    tri = V[F]
    zmin, zmax = tri[..., 2].min(1), tri[..., 2].max(1)
    keep = (zmax >= zlo) & (zmin <= zhi)
    tri = tri[keep]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = np.minimum(np.ceil(area * density).astype(np.int64), MAX_SAMPLES_PER_TRIANGLE)
    rng = np.random.default_rng(0)
    idx = np.repeat(np.arange(len(tri)), n)
    a, b = rng.random(len(idx)), rng.random(len(idx))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[idx]
    p = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
    return np.concatenate([p, V[np.unique(F[keep])]])  # vertices too: thin objects keep their corners


class Grid:
    """Points (M, 3) bucketed into GRID_CELL squares on the ground plane: the points near a
    pose in time proportional to the cells searched, not to M."""

    def __init__(self, pts: np.ndarray):
        self.cell = np.floor(pts[:, :2] / GRID_CELL).astype(np.int64) if len(pts) else np.zeros((0, 2), np.int64)
        self.lo = self.cell.min(0) if len(pts) else np.zeros(2, np.int64)
        c = self.cell - self.lo
        self.nx = int(c[:, 0].max()) + 1 if len(pts) else 1
        key = c[:, 0] + self.nx * c[:, 1]
        order = np.argsort(key, kind="stable")
        self.pts, self.key = pts[order], key[order]

    def near(self, x: float, y: float, reach: float) -> np.ndarray:
        """The points (K, 3) whose horizontal distance to (x, y) is below ``reach`` [m]."""
        if not len(self.pts):
            return self.pts
        c0 = np.floor((np.array([x, y]) - reach) / GRID_CELL).astype(np.int64) - self.lo
        c1 = np.floor((np.array([x, y]) + reach) / GRID_CELL).astype(np.int64) - self.lo
        c0[0], c1[0] = max(c0[0], 0), min(c1[0], self.nx - 1)
        if c0[0] > c1[0] or c1[1] < 0:
            return self.pts[:0]
        parts = []
        for cy in range(max(c0[1], 0), c1[1] + 1):
            a, b = np.searchsorted(self.key, [c0[0] + self.nx * cy, c1[0] + self.nx * cy + 1])
            parts.append(self.pts[a:b])
        q = np.concatenate(parts) if parts else self.pts[:0]
        return q[np.hypot(q[:, 0] - x, q[:, 1] - y) < reach]


class GroundMap:
    """Local ground height of a world mesh: the lowest mesh point in each GROUND_CELL square
    and its 8 neighbours (the terrain under anything standing there; the ground surface runs
    under obstacles in the synthetic worlds, so an obstacle's own cell still finds it)."""

    def __init__(self, V: np.ndarray, F: np.ndarray, cell: float = GROUND_CELL, density: float = GROUND_DENSITY):
        pts = sample_mesh(V, F, density, -np.inf, np.inf) if len(F) else np.asarray(V, np.float64).reshape(-1, 3)
        self.cell = cell
        if not len(pts):
            self.keys, self.zmin = np.zeros(0, np.int64), np.zeros(0)
            return
        c = np.floor(pts[:, :2] / cell).astype(np.int64)
        self.lo = c.min(0) - 1
        c = c - self.lo
        self.nx = int(c[:, 0].max()) + 3
        key = c[:, 0] + self.nx * c[:, 1]
        order = np.argsort(key, kind="stable")
        key, z = key[order], pts[order, 2]
        self.keys, start = np.unique(key, return_index=True)
        self.zmin = np.minimum.reduceat(z, start)

    def ground(self, xy: np.ndarray) -> np.ndarray:
        """(M,) ground height [m] under planar points xy (M, 2); NaN where no mesh is near."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        out = np.full(len(xy), np.inf)
        if not len(self.keys):
            return np.full(len(xy), np.nan)
        c = np.floor(xy / self.cell).astype(np.int64) - self.lo
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                cx, cy = c[:, 0] + dx, c[:, 1] + dy
                inside = (cx >= 0) & (cx < self.nx) & (cy >= 0)
                k = np.where(inside, cx + self.nx * cy, -1)
                i = np.clip(np.searchsorted(self.keys, k), 0, len(self.keys) - 1)
                hit = inside & (self.keys[i] == k)
                out = np.where(hit, np.minimum(out, self.zmin[i]), out)
        out[~np.isfinite(out)] = np.nan
        return out


class WorldCache:
    """Sampled world meshes, so that evaluations sharing worlds (the two tables of a run) read
    and sample each world once: (ply path, mtime, density, band) -> (Grid of the band's surface
    points, GroundMap).  Owned by whoever runs the evaluations and passed to each
    :class:`TruthScenes`; an object, not a module global, so its lifetime is the caller's."""

    def __init__(self, size: int = WORLD_CACHE_SIZE):
        self.size = int(size)
        self._worlds: dict = {}

    def get(self, ply: Path, density: float, band: tuple[float, float]) -> tuple[Grid, GroundMap]:
        key = (str(ply), ply.stat().st_mtime_ns, float(density), tuple(band))
        if key not in self._worlds:
            V, F = read_ply_mesh(ply)
            ground = GroundMap(V, F)
            g_lo = np.nanmin(ground.zmin) if len(ground.zmin) else 0.0
            g_hi = np.nanmax(ground.zmin) if len(ground.zmin) else 0.0
            zlo, zhi = g_lo + band[0] - BAND_SLACK, g_hi + band[1] + BAND_SLACK
            pts = sample_mesh(V, F, density, zlo, zhi)
            pts = pts[(pts[:, 2] >= zlo) & (pts[:, 2] <= zhi)]
            if len(self._worlds) > self.size:
                self._worlds.clear()
            # the local ground is looked up only for the points near a queried pose (cheap)
            self._worlds[key] = (Grid(pts), ground)
        return self._worlds[key]


class TruthScenes:
    """True obstacle geometry per evaluation sample: world-mesh surface points near I_c's pose,
    in I_c's robot frame, z = height above the local ground under the point (:class:`GroundMap`;
    only points in the shard's body height band are kept, the others can never be inside the
    cylinder).  Where no mesh lies under a point its height is taken above the ground under the
    robot at I_c (``ground_z.npy``).  None where a shard has no truth.

    The band of shard s is its own ``height_band`` attribute (the clouds stage records it),
    the same band its J_geo clouds were cut to.  ``worlds``: a :class:`WorldCache` to share
    with other TruthScenes (default: one of its own).
    """

    def __init__(self, shard_paths: list[Path], density: float, worlds: WorldCache | None = None):
        self.paths = [Path(p) for p in shard_paths]
        self.density = density
        self.worlds = worlds if worlds is not None else WorldCache()
        self.meta = []
        for p in self.paths:
            st = ShardStore(p)
            has = truth_folder(st) is not None and "source_frame" in st.data and "episode" in st.data
            m = {"store": st, "ok": bool(has), "band": store_height_band(st)}
            if has:
                m.update(pose=np.asarray(st.data["pose"][:], np.float64),
                         episode=np.asarray(st.data["episode"][:], np.int64),
                         source_frame=np.asarray(st.data["source_frame"][:], np.int64))
            self.meta.append(m)
        self._world: dict = {}
        self._near: dict = {}  # (store, frame, reach) -> points; the same samples recur for every method

    def available(self, s: int) -> bool:
        return self.meta[s]["ok"]

    def band(self, s: int) -> tuple[float, float]:
        """Shard s's body height band [lo, hi] m (its ``height_band``)."""
        return self.meta[s]["band"]

    def _world_points(self, s: int, e: int):
        m = self.meta[s]
        d = episode_truth(m["store"], e)
        key = (str(d), m["band"])
        if key not in self._world:
            ply = d / WORLD_MESH
            if not ply.is_file():
                raise InputError(ply, "the true world mesh of the episode (the synth stage writes it)")
            gz = np.load(d / GROUND_Z).astype(np.float64) if (d / GROUND_Z).is_file() else np.zeros(1)
            self._world[key] = (*self.worlds.get(ply, self.density, m["band"]), gz)
        return self._world[key]

    def points(self, s: int, frame: int, reach: float) -> np.ndarray:
        """(P, 3) true surface points within ``reach`` m of frame's robot, in its robot frame,
        with z the height above the local ground, band[0] <= z <= band[1]."""
        key = (s, int(frame), round(float(reach), 2))
        if key not in self._near:
            if len(self._near) > NEAR_CACHE_SIZE:
                self._near.clear()
            self._near[key] = self._points(s, frame, key[2])
        return self._near[key]

    def _points(self, s: int, frame: int, reach: float) -> np.ndarray:
        m = self.meta[s]
        band = m["band"]
        grid, ground_map, gz = self._world_points(s, int(m["episode"][frame]))
        pose = m["pose"][frame]
        q = grid.near(pose[0], pose[1], reach)
        rel = relative_pose(pose, np.concatenate([q[:, :2], np.zeros((len(q), 1))], axis=1))
        sf = int(m["source_frame"][frame])
        ground = gz[min(sf, len(gz) - 1)] if len(gz) else 0.0
        ground = 0.0 if not np.isfinite(ground) else ground
        # Height above the local ground under each point; where no mesh lies under a point,
        # above the ground under the robot at I_c.
        local = ground_map.ground(q[:, :2])
        z = (q[:, 2] - np.where(np.isfinite(local), local, ground))[:, None]
        out = np.concatenate([rel[:, :2], z], axis=1).astype(np.float32)
        return out[(z[:, 0] >= band[0]) & (z[:, 0] <= band[1])]

