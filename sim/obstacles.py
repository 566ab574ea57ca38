"""The simulator's world: a synth :class:`exaug.synth.World` plus novel obstacles.

Novel obstacles are boxes and vertical cylinders added *after* the map was recorded (the
paper places them on or between subgoals); they are appended to a copy of the world's
mesh, so the generator's own bytes never change, and they are rendered and collided with
like every other obstacle.

Frames and units as everywhere in exaug: world = the episode's odometry frame (x, y
ground plane, z up), metres, radians.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from exaug.sim.collision import TriangleIndex, horizontal_clearance
from exaug.synth.mesh import MeshBuilder
from exaug.synth.textures import MATERIALS, SURFACE_CLASS
from exaug.synth.world import World

#: Materials a novel obstacle may take (cardboard-ish wood, bins, fabric, rock, car paint).
NOVEL_MATERIALS = ("furniture_wood", "metal", "fabric_red", "fabric_blue", "concrete", "car_red", "rock")


def obstacle_mesh(obstacles: list[dict], ground_z) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, triangles, materials of novel obstacles standing on the ground.

    Each obstacle is ``{"shape": "box", "xy": [x, y], "size": [sx, sy, sz], "yaw": a}`` or
    ``{"shape": "cylinder", "xy": [x, y], "radius": r, "height": h}``, plus ``"material"``
    (a name of :data:`exaug.synth.textures.MATERIALS`).  The base sits 5 cm below the
    ground under its centre, so a slope never shows a gap under it.
    """
    mb = MeshBuilder()
    for ob in obstacles:
        x, y = (float(v) for v in ob["xy"])
        z = float(ground_z(np.array([x, y]))) - 0.05
        mat = MATERIALS[ob.get("material", "furniture_wood")]
        if ob["shape"] == "box":
            sx, sy, sz = (float(v) for v in ob["size"])
            mb.box((x, y, z + (sz + 0.05) / 2), (sx, sy, sz + 0.05), mat, yaw=float(ob.get("yaw", 0.0)))
        elif ob["shape"] == "cylinder":
            mb.vcylinder(x, y, z, z + float(ob["height"]) + 0.05, float(ob["radius"]), mat, 16)
        else:
            raise ValueError(f"unknown obstacle shape {ob['shape']!r}; expected box or cylinder")
    return mb.arrays()


def obstacle_footprint_radius(ob: dict) -> float:
    """Radius (m) of the circle around an obstacle's centre that holds its footprint."""
    if ob["shape"] == "box":
        return 0.5 * math.hypot(float(ob["size"][0]), float(ob["size"][1]))
    return float(ob["radius"])


class SimWorld:
    """A world for the simulator: rendering, ground, tilt and exact clearance.

    ``world``: the generator's World (not modified); ``obstacles``: novel obstacles (see
    :func:`obstacle_mesh`).  ``self.world`` is the World that is rendered (the generator's
    mesh plus the obstacles).
    """

    def __init__(self, world: World, obstacles: list[dict] | None = None, base_index: TriangleIndex | None = None):
        self.base = world
        self.obstacles = [dict(o) for o in (obstacles or [])]
        obstacle_class = np.array([c == "obstacle" for c in SURFACE_CLASS])
        if base_index is None:
            mask = obstacle_class[world.tri_material]
            base_index = TriangleIndex(world.vertices[world.triangles[mask]])
        self.base_index = base_index
        if self.obstacles:
            V, F, M = obstacle_mesh(self.obstacles, world.ground_z)
            self.world = dataclasses.replace(
                world, vertices=np.concatenate([world.vertices, V]),
                triangles=np.concatenate([world.triangles, F + len(world.vertices)]),
                tri_material=np.concatenate([world.tri_material, M]), info=dict(world.info))
            self.novel_index = TriangleIndex(V[F])
        else:
            self.world = world
            self.novel_index = None

    def with_obstacles(self, obstacles: list[dict]) -> "SimWorld":
        """The same generator world with other novel obstacles (the obstacle index is shared)."""
        return SimWorld(self.base, obstacles, self.base_index)

    # ------------------------------------------------------------------ geometry

    def ground_z(self, xy) -> np.ndarray:
        return self.base.ground_z(xy)

    def base_matrix(self, x: float, y: float, yaw: float, half_base: float = 0.2) -> np.ndarray:
        """World-from-base 4x4 of a robot at (x, y, yaw) standing on the terrain.

        z is the ground under the centre; roll and pitch are those of the plane through the
        ground heights ``half_base`` m ahead/behind and left/right of the centre (exact on a
        plane; flat ground gives exactly :func:`exaug.synth.world.base_matrix`).
        """
        c, s = math.cos(yaw), math.sin(yaw)
        a = float(half_base)
        fwd, left = np.array([c, s]), np.array([-s, c])
        pts = np.stack([[x, y], [x, y] + a * fwd, [x, y] - a * fwd, [x, y] + a * left, [x, y] - a * left])
        z = self.base.ground_z(pts)
        f = np.array([2 * a, 0.0, z[1] - z[2]])
        lft = np.array([0.0, 2 * a, z[3] - z[4]])
        f /= np.linalg.norm(f)
        up = np.cross(f, lft)
        up /= np.linalg.norm(up)
        lft = np.cross(up, f)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = Rz @ np.stack([f, lft, up], 1)
        T[:3, 3] = (x, y, z[0])
        return T

    def clearance(self, x: float, y: float, z0: float, z1: float, reach: float) -> float:
        """Horizontal clearance (m) from the vertical axis at (x, y) to every obstacle part
        between heights z0 and z1 (world z); ``inf`` beyond ``reach``."""
        d = horizontal_clearance(self.base_index, x, y, z0, z1, reach)
        if self.novel_index is not None:
            d = min(d, horizontal_clearance(self.novel_index, x, y, z0, z1, reach))
        return d

    def obstacle_triangles(self) -> np.ndarray:
        """(m, 3, 3) every obstacle triangle (generator + novel), for the reference query and plots."""
        parts = [self.base_index.tris]
        if self.novel_index is not None:
            parts.append(self.novel_index.tris)
        return np.concatenate(parts)

    def render(self, camera, T: np.ndarray):
        """rgb, z-depth of ``camera`` (with its mount) from the base pose ``T`` (4x4)."""
        return self.world.render(camera, T)
