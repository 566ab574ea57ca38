"""The closed-loop simulator: render the robot's camera, move it, collide it.

One :meth:`Simulator.step` applies a command (v, ω) for one control period ``dt``:

* the command is clipped to the robot's limits (|v| <= v_max, |ω| <= w_max);
* unicycle kinematics, integrated exactly along the arc, in substeps of at most
  ``substep_m`` of travel; after each substep the body is checked against the true mesh
  (:mod:`exaug.sim.collision`); at the first substep that collides the contact point is
  found by bisection on the substep (to 1 mm) and the robot stops there for the rest of
  the period (a bumper hit: motion into the obstacle is blocked, turning in place is not);
* the base follows the terrain: z from the ground under the centre, roll and pitch from
  the ground around it (:meth:`SimWorld.base_matrix`); the body band is measured from the
  ground under the centre.

A **collision event** is counted when a blocked motion starts a contact; the contact lasts
until the robot has moved to a clearance above ``radius + 1 cm``.  Everything is a pure
function of the world, the start pose and the commands (no randomness inside).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from exaug.pipeline.planar import integrate_unicycle
from exaug.sim.obstacles import SimWorld
from exaug.sim.robot import SimRobot


def unicycle(x: float, y: float, yaw: float, v: float, w: float, dt: float) -> tuple[float, float, float]:
    """Exact arc integration of (v, ω) for ``dt`` s from (x, y, yaw) (pipeline.planar)."""
    x2, y2, yaw2 = integrate_unicycle(np.array([[v, w]], np.float64), dt, start=(x, y, yaw))[0]
    return float(x2), float(y2), float(yaw2)


@dataclass
class StepResult:
    """pose [x, y, yaw] after the step; v, w: the command applied (after clipping); blocked:
    the motion was stopped by contact; event: this step started a collision; clearance: the
    body's horizontal clearance at the end (m, inf if beyond the query reach)."""

    pose: tuple
    v: float
    w: float
    blocked: bool
    event: bool
    clearance: float


class Simulator:
    """``world``: a :class:`SimWorld`; ``robot``: a :class:`SimRobot`; ``image_size``: (w, h)
    px the camera is rendered at (the policy's input size; default the camera's own);
    ``dt``: the control period (s)."""

    def __init__(self, world: SimWorld, robot: SimRobot, image_size=None, dt: float = 0.25,
                 substep_m: float = 0.03):
        self.world = world
        self.robot = robot
        self.camera = robot.camera_object(image_size)
        self.dt = float(dt)
        self.substep_m = float(substep_m)
        self.reach = robot.radius + 0.5
        self.reset((0.0, 0.0, 0.0))

    # ------------------------------------------------------------------ state

    def reset(self, pose) -> None:
        self.x, self.y, self.yaw = (float(v) for v in pose)
        self.t = 0.0
        self.collisions = 0
        self.in_contact = False

    @property
    def pose(self) -> tuple:
        return (self.x, self.y, self.yaw)

    def base_matrix(self, pose=None) -> np.ndarray:
        x, y, yaw = self.pose if pose is None else pose
        return self.world.base_matrix(x, y, yaw, max(self.robot.radius, 0.15))

    def clearance_at(self, x: float, y: float) -> float:
        """Horizontal clearance (m) of the body band at (x, y) (inf beyond radius + 0.5 m)."""
        g = float(self.world.ground_z(np.array([x, y])))
        z0, z1 = self.robot.body_z
        return self.world.clearance(x, y, g + z0, g + z1, self.reach)

    def is_free(self, x: float, y: float) -> bool:
        return self.clearance_at(x, y) >= self.robot.radius

    # ------------------------------------------------------------------ sensing

    def observe(self, pose=None) -> np.ndarray:
        """(H, W, 3) uint8: the robot camera's view from the current (or the given) pose."""
        rgb, _z = self.world.render(self.camera, self.base_matrix(pose))
        return rgb

    # ------------------------------------------------------------------ acting

    def step(self, v: float, w: float) -> StepResult:
        r = self.robot
        v = float(np.clip(v, -r.v_max, r.v_max))
        w = float(np.clip(w, -r.w_max, r.w_max))
        n = max(1, int(math.ceil(abs(v) * self.dt / self.substep_m)))
        h = self.dt / n
        blocked = False
        x, y, yaw = self.x, self.y, self.yaw
        for _ in range(n):
            nx, ny, nyaw = unicycle(x, y, yaw, v, w, h)
            if abs(v) > 0 and not self.is_free(nx, ny):
                # bisection on the substep: the last free fraction (to 1 mm of travel)
                lo, hi = 0.0, 1.0
                while (hi - lo) * abs(v) * h > 1e-3:
                    mid = 0.5 * (lo + hi)
                    mx, my, _ = unicycle(x, y, yaw, v, w, h * mid)
                    if self.is_free(mx, my):
                        lo = mid
                    else:
                        hi = mid
                x, y, yaw = unicycle(x, y, yaw, v, w, h * lo)
                blocked = True
                break
            x, y, yaw = nx, ny, nyaw
        self.x, self.y, self.yaw = x, y, math.atan2(math.sin(yaw), math.cos(yaw))
        self.t += self.dt
        clear = self.clearance_at(self.x, self.y)
        event = blocked and not self.in_contact
        if event:
            self.collisions += 1
        if blocked:
            self.in_contact = True
        elif clear > r.radius + 0.01:
            self.in_contact = False
        return StepResult(self.pose, v, w, blocked, event, clear)
