"""A generated world: textured triangle mesh, ray casting, true views, ground and clearance.

Frames: the world is built in the episode's odometry frame (x forward at frame 0,
y left, z up).  A robot base pose is planar ``[x, y, yaw]`` at the ground height
under the robot (:meth:`World.ground_z`), with zero roll and pitch, exactly as the
rest of exaug assumes.  A camera's pose is ``base @ camera.mount``
(robot-from-optical).

Ray casting uses open3d's ``RaycastingScene`` on the CPU (Embree); scenes are built
lazily and are not pickled, so a World can be passed to worker processes and
rebuilt there.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import exaug.synth.textures as tx

#: Bump when the bytes a generator produces change (it is part of world.json).
GENERATOR_VERSION = "1"


def _o3d():
    import open3d as o3d  # heavy import, only when a scene is needed

    return o3d


def _nthreads() -> int:
    # Worker processes get their share of the cores through OMP_NUM_THREADS (executors.py).
    try:
        return max(0, int(os.environ.get("OMP_NUM_THREADS", "0")))
    except ValueError:
        return 0


def base_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """World-from-base 4x4 for a base on the ground with zero roll/pitch."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


class RayGrid:
    """A camera's pixel rays as plain numpy, all :meth:`World.render` needs of a camera.

    Built once per camera with the camera library (torch) by :meth:`of`; after that it is
    picklable numpy only, so worker processes can render without importing torch.

    Attributes:
        idx: (n,) int64 flat indices (v * W + u) of the valid pixels.
        rays: (n, 3) float32 unit rays in the optical frame.
        zsign: (n,) float32 z component of each ray along its own lens axis (z-depth = t * zsign).
        pixang: (n,) float32 angular size of a pixel (rad), for texture anti-aliasing.
        mount: (4, 4) float64 robot-from-optical.
        shape: (H, W); full: every pixel valid.
    """

    def __init__(self, idx, rays, zsign, pixang, mount, shape):
        self.idx, self.rays, self.zsign, self.pixang = idx, rays, zsign, pixang
        self.mount = np.asarray(mount, np.float64)
        self.shape = (int(shape[0]), int(shape[1]))
        self.full = len(idx) == self.shape[0] * self.shape[1]

    @property
    def n_valid(self) -> int:
        return len(self.idx)

    @classmethod
    def of(cls, camera) -> "RayGrid":
        """From an :class:`exaug.pipeline.cameras.Camera` (the only step that needs torch)."""
        rays, valid = camera.ray_grid()
        rays = rays.numpy().astype(np.float64)
        valid = valid.numpy().copy()
        H, W = camera.height, camera.width
        # z-depth sign per pixel: the dual fisheye's rear lens looks along -z of the camera frame,
        # and its pixels get z-depth along their own lens axis (see World.render()).
        sign = np.ones((H, W))
        if camera.model == "dual_fisheye":
            p = camera.params
            uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
            df = (uu - p["cx"]) ** 2 + (vv - p["cy"]) ** 2
            dr = (uu - p["cx_rear"]) ** 2 + (vv - p["cy_rear"]) ** 2
            sign = np.where(df <= dr, 1.0, -1.0)
        # Angular size of a pixel, from the neighbouring rays (for texture anti-aliasing).
        du = np.zeros((H, W))
        du[:, :-1] = np.linalg.norm(rays[:, 1:] - rays[:, :-1], axis=-1)
        du[:, -1] = du[:, -2] if W > 1 else 1e-3
        dv = np.zeros((H, W))
        dv[:-1] = np.linalg.norm(rays[1:] - rays[:-1], axis=-1)
        dv[-1] = dv[-2] if H > 1 else 1e-3
        pixang = np.minimum(np.maximum(du, dv), 0.05)
        idx = np.flatnonzero(valid.ravel())
        r = rays.reshape(-1, 3)[idx]
        # z-depth = range * (ray z along the pixel's own lens axis)
        zsign = (r[:, 2] * sign.ravel()[idx]).astype(np.float32)
        return cls(idx, np.ascontiguousarray(r, np.float32), zsign, pixang.ravel()[idx].astype(np.float32),
                   camera.mount.numpy().astype(np.float64), (H, W))


@dataclass
class World:
    """A procedural world.

    Attributes:
        kind: "gs" | "recon" | "kitti".
        seed, episode: what it was generated from (with ``params``).
        vertices: (n, 3) float64 m; triangles: (m, 3) int64; tri_material: (m,) int32 into
            :data:`exaug.synth.textures.MATERIALS`.
        indoor: shading model (ceiling light vs sun + sky).
        info: JSON-able description (route, turns, object counts) for world.json.
    """

    kind: str
    seed: int
    episode: int
    params: dict
    vertices: np.ndarray
    triangles: np.ndarray
    tri_material: np.ndarray
    indoor: bool = False
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self._scenes: dict[str, Any] = {}
        self._ray_cache: dict[str, Any] = {}

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_scenes"], d["_ray_cache"] = {}, {}
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)

    # ------------------------------------------------------------------ geometry

    def _class_mask(self, classes: tuple[str, ...]) -> np.ndarray:
        cls = np.array([tx.SURFACE_CLASS[i] in classes for i in range(len(tx.SURFACE_CLASS))])
        return cls[self.tri_material]

    def _scene(self, which: str = "all"):
        """open3d RaycastingScene of all triangles, of obstacles only, or of the ground only."""
        if which not in self._scenes:
            o3d = _o3d()
            if which == "all":
                mask = np.ones(len(self.triangles), bool)
            elif which == "obstacles":
                mask = self._class_mask(("obstacle",))
            elif which == "ground":
                mask = self._class_mask(("ground", "paint"))
            else:  # pragma: no cover
                raise ValueError(which)
            scene = o3d.t.geometry.RaycastingScene(nthreads=_nthreads()) if _accepts_nthreads() \
                else o3d.t.geometry.RaycastingScene()
            tris = self.triangles[mask]
            if len(tris):
                scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(self.vertices, np.float32)),
                                    o3d.core.Tensor(np.ascontiguousarray(tris, np.uint32)))
            self._scenes[which] = (scene, np.flatnonzero(mask))
        return self._scenes[which]

    def cast(self, origins: np.ndarray, dirs: np.ndarray, which: str = "all"):
        """Cast rays (N, 3) + unit dirs (N, 3) in world coordinates.

        Returns t (N,) float32 range in m (inf = no hit), triangle index (N,) int64 into
        ``triangles`` (-1 = no hit), normals (N, 3) float32 (unoriented).
        """
        n = len(dirs)
        rays = np.empty((n, 6), np.float32)
        rays[:, :3] = origins  # (3,) broadcasts
        rays[:, 3:] = dirs
        return self._cast_buffer(rays, which)

    def _cast_buffer(self, rays: np.ndarray, which: str = "all"):
        """:meth:`cast` of an open3d ray buffer (N, 6) float32 [origin, unit direction]."""
        o3d = _o3d()
        scene, tri_index = self._scene(which)
        n = len(rays)
        if len(tri_index) == 0:
            return np.full(n, np.inf, np.float32), np.full(n, -1, np.int64), np.zeros((n, 3), np.float32)
        out = scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=_nthreads())
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy()
        hit = np.isfinite(t)
        tri = np.full(n, -1, np.int64)
        tri[hit] = tri_index[prim[hit]]
        return t, tri, out["primitive_normals"].numpy()

    def ground_z(self, xy) -> np.ndarray:
        """Ground height (m) under planar points ``xy`` (..., 2): the highest ground surface."""
        xy = np.asarray(xy, np.float64)
        flat = xy.reshape(-1, 2)
        o = np.concatenate([flat, np.full((len(flat), 1), 200.0)], 1)
        d = np.tile(np.array([[0.0, 0.0, -1.0]]), (len(flat), 1))
        t, _tri, _n = self.cast(o, d, "ground")
        z = np.where(np.isfinite(t), 200.0 - t.astype(np.float64), 0.0)
        return z.reshape(xy.shape[:-1])

    def clearance(self, xy, ground_z=None, heights=(0.1, 0.3, 0.6)) -> np.ndarray:
        """Distance (m) from the vertical segment above each planar point to the nearest obstacle.

        Sampled at ``heights`` above the ground; for a cylindrical robot of radius r and height
        h, the pose is collision-free when ``clearance(..., heights up to h) >= r``.
        """
        o3d = _o3d()
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        gz = self.ground_z(xy) if ground_z is None else np.asarray(ground_z, np.float64).reshape(-1)
        scene, tri_index = self._scene("obstacles")
        if len(tri_index) == 0:
            return np.full(len(xy), np.inf)
        pts = np.concatenate([np.concatenate([xy, (gz + h)[:, None]], 1) for h in heights]).astype(np.float32)
        dist = scene.compute_distance(o3d.core.Tensor(pts), nthreads=_nthreads()).numpy()
        return dist.reshape(len(heights), len(xy)).min(0).astype(np.float64)

    # ------------------------------------------------------------------ rendering

    def _rays_of(self, camera) -> "RayGrid":
        """The camera's :class:`RayGrid` (cached per camera); a RayGrid is used as it is."""
        if isinstance(camera, RayGrid):
            return camera
        key = json.dumps(camera.to_manifest(), sort_keys=True, default=str)
        if key not in self._ray_cache:
            self._ray_cache[key] = RayGrid.of(camera)
        return self._ray_cache[key]

    def base_pose(self, pose) -> np.ndarray:
        """[x, y, yaw] (z from the ground) or [x, y, z, yaw] -> world-from-base 4x4.

        A (4, 4) world-from-base matrix is used as it is (the simulator's base tilted by
        the terrain)."""
        arr = np.asarray(pose, np.float64)
        if arr.shape == (4, 4):
            return arr.copy()
        pose = [float(v) for v in arr.ravel()]
        if len(pose) == 3:
            x, y, yaw = pose
            z = float(self.ground_z(np.array([x, y])))
        elif len(pose) == 4:
            x, y, z, yaw = pose
        else:
            raise ValueError(f"pose must be [x, y, yaw] or [x, y, z, yaw], got {len(pose)} values")
        return base_matrix(x, y, z, yaw)

    def render(self, camera, pose) -> tuple[np.ndarray, np.ndarray]:
        """The true view of ``camera`` (an :class:`exaug.pipeline.cameras.Camera`, with its mount)
        from robot base ``pose`` ([x, y, yaw] on the ground, or [x, y, z, yaw]).

        Returns rgb (H, W, 3) uint8 (black outside the lens's valid area, sky where no surface
        is hit) and z-depth (H, W) float32 m in the camera's optical frame (NaN: no hit,
        invalid pixel, or z <= 0).  For a ``dual_fisheye`` camera each pixel's z-depth is along
        its own lens's axis: the front lens is the camera's optical frame, the rear lens is it
        turned by pi (``camera.lens("rear")``'s frame).
        """
        g = self._rays_of(camera)
        H, W = g.shape
        T = self.base_pose(pose) @ g.mount
        R, o = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
        # explicit 3x3 rotation (BLAS on (N, 3) @ (3, 3) is slower than three fused passes)
        rays = g.rays
        dirs = rays[:, 0:1] * R[:, 0] + rays[:, 1:2] * R[:, 1] + rays[:, 2:3] * R[:, 2]
        t, tri, normals = self.cast(o, dirs)
        colour = self.shade_hits(o, dirs, t, tri, normals, g.pixang)
        zd = t * g.zsign  # t is inf for misses -> stays non-finite
        zd[~(zd > 0) | ~np.isfinite(zd)] = np.nan
        if g.full:  # every pixel valid (pinhole): no scatter
            return colour.reshape(H, W, 3), zd.reshape(H, W)
        rgb = np.zeros((H * W, 3), np.uint8)
        rgb[g.idx] = colour
        z = np.full(H * W, np.nan, np.float32)
        z[g.idx] = zd
        return rgb.reshape(H, W, 3), z.reshape(H, W)

    def shade_hits(self, origin, dirs, t, tri, normals, pixang) -> np.ndarray:
        """Colours (N, 3) uint8 of rays from ``origin`` along unit ``dirs`` (N, 3) float32 with
        ranges ``t``, hit triangles ``tri`` (-1: none), normals, pixel angles (rad)."""
        hit = tri >= 0
        out = np.empty((len(dirs), 3), np.float32)
        n_hit = int(hit.sum())
        if n_hit:
            if n_hit == len(dirs):  # closed worlds (indoors): no gathers needed
                th, d, n, trh, pa = t, dirs, normals, tri, pixang
            else:
                hi = np.flatnonzero(hit)
                th, d, n, trh, pa = t[hi], dirs[hi], normals[hi], tri[hi], pixang[hi]
            p = origin[None, :] + d * th[:, None]
            cosi = np.abs(np.einsum("ij,ij->i", n, d))
            footprint = th * pa / np.maximum(cosi, np.float32(0.15))
            alb = tx.albedo(p, self.tri_material[trh], footprint)
            shaded = tx.shade(alb, n, d, self.indoor)
            if n_hit == len(dirs):
                out = shaded
            else:
                out[hi] = shaded
        if n_hit < len(dirs):
            miss = np.flatnonzero(~hit)
            out[miss] = tx.sky(dirs[miss]) if not self.indoor else 0.0
        out *= np.float32(255.0)
        out += np.float32(0.5)
        np.clip(out, 0, 255, out=out)
        return out.astype(np.uint8)

    # ------------------------------------------------------------------ sensors

    def planar_scan(self, pose, height: float, n: int = 360, max_range: float = 30.0) -> np.ndarray:
        """A 2D lidar: ranges (n,) m at angles i * 2pi/n CCW from the robot's forward axis,
        from ``height`` m above the ground; inf where nothing is hit within ``max_range``."""
        T = self.base_pose(pose)
        a = np.arange(n) * (2 * math.pi / n)
        d_body = np.stack([np.cos(a), np.sin(a), np.zeros(n)], 1)
        dirs = (d_body @ T[:3, :3].T).astype(np.float32)
        o = T[:3, 3] + np.array([0.0, 0.0, height])
        t, _tri, _n = self.cast(o.astype(np.float32), dirs)
        t = t.astype(np.float64)
        return np.where(np.isfinite(t) & (t <= max_range), t, np.inf)

    # ------------------------------------------------------------------ export

    @property
    def mesh(self):
        """open3d.geometry.TriangleMesh (legacy) with per-vertex colours (the material's base colour)."""
        o3d = _o3d()
        m = o3d.geometry.TriangleMesh()
        m.vertices = o3d.utility.Vector3dVector(self.vertices)
        m.triangles = o3d.utility.Vector3iVector(self.triangles.astype(np.int32))
        m.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colours())
        return m

    def vertex_colours(self) -> np.ndarray:
        col = np.zeros((len(self.vertices), 3))
        base = np.clip(tx.BASE_RGB.astype(np.float64), 0, 1)
        for k in range(3):  # a shared vertex takes its last triangle's colour (deterministic)
            col[self.triangles[:, k]] = base[self.tri_material]
        return col

    def write_ply(self, path) -> None:
        """Binary little-endian PLY: float32 xyz, uint8 rgb per vertex, uint8 count + int32 faces.

        Written by hand (not open3d) so the bytes are a pure function of the world.
        """
        v = self.vertices.astype("<f4")
        c = np.clip(self.vertex_colours() * 255.0 + 0.5, 0, 255).astype(np.uint8)
        vert = np.empty(len(v), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
        vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
        vert["red"], vert["green"], vert["blue"] = c[:, 0], c[:, 1], c[:, 2]
        face = np.empty(len(self.triangles), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        face["n"] = 3
        face["i"] = self.triangles.astype("<i4")
        header = (
            "ply\nformat binary_little_endian 1.0\ncomment exaug synthetic world, odometry frame, metres\n"
            f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\n"
            f"element face {len(self.triangles)}\nproperty list uchar int vertex_indices\nend_header\n"
        )
        with open(path, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(vert.tobytes())
            fh.write(face.tobytes())

    def to_json(self) -> dict:
        """What :func:`exaug.synth.load_world` needs to regenerate this world exactly."""
        return {"generator": "exaug.synth", "generator_version": GENERATOR_VERSION, "kind": self.kind,
                "seed": self.seed, "episode": self.episode, "params": self.params,
                "n_vertices": int(len(self.vertices)), "n_triangles": int(len(self.triangles)),
                "indoor": self.indoor, "materials": tx.MATERIAL_NAMES, "info": self.info}


_NT = None


def _accepts_nthreads() -> bool:
    global _NT
    if _NT is None:
        try:
            _o3d().t.geometry.RaycastingScene(nthreads=0)
            _NT = True
        except TypeError:
            _NT = False
    return _NT
