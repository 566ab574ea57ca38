"""Planar motion: the angle wrap and the unicycle integrator, one of each in the project (the
policy's waypoints, the navigator's, the simulator's motion, the synthetic drives, ingest).

numpy, and torch tensors when handed one; the module itself imports no torch, so the simulator
and the synthetic worlds (worker processes that never touch a network) stay free of it.
A planar pose is ``[x, y, yaw]`` (m, m, rad, yaw counter-clockwise).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np


def _is_tensor(x) -> bool:
    return type(x).__module__.split(".")[0] == "torch"


def wrap_angle(a):
    """Angles (rad) wrapped to [-pi, pi): floats and lists as float64 numpy, arrays and tensors as
    they are (an integer one as float64)."""
    if _is_tensor(a):
        a = a if a.is_floating_point() else a.double()
    elif not isinstance(a, np.ndarray) or a.dtype.kind != "f":
        a = np.asarray(a, dtype=np.float64)
    return (a + math.pi) % (2 * math.pi) - math.pi


def integrate_unicycle(vel, dt, start=None):
    """Poses of a unicycle driven by velocity commands.

    vel (..., N, 2) [v m/s, w rad/s]; dt the time each command is held [s]: a scalar, or (B,) for
    vel (B, N, 2).  Returns (..., N, 3) [x, y, yaw] after each command, in the frame of ``start``
    ((3,) [x, y, yaw]; default the origin: the robot frame at the start, x forward).  Each command
    drives an exact circular arc: the chord has length v*dt*sinc(w*dt/2) and points along the
    mid-step heading (exact for w = 0 too, a straight segment).  Numpy in, numpy out (float64);
    a tensor in, a tensor out (its dtype and device).
    """
    cumsum: Callable[[Any], Any]
    sinc: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    sin: Callable[[Any], Any]
    stack: Callable[[list], Any]
    if _is_tensor(vel):
        import torch  # only ever reached with a tensor, so torch is loaded already

        dt = torch.as_tensor(dt, dtype=vel.dtype, device=vel.device)
        cumsum, sinc, cos, sin = (lambda x: torch.cumsum(x, dim=-1)), torch.sinc, torch.cos, torch.sin
        stack = lambda xs: torch.stack(xs, dim=-1)  # noqa: E731
    else:
        vel, dt = np.asarray(vel, np.float64), np.asarray(dt, np.float64)
        cumsum, sinc, cos, sin = (lambda x: np.cumsum(x, axis=-1)), np.sinc, np.cos, np.sin
        stack = lambda xs: np.stack(xs, axis=-1)  # noqa: E731
    dt = dt.reshape(-1, 1) if dt.ndim else dt
    dyaw = vel[..., 1] * dt
    yaw = cumsum(dyaw)
    if start is not None:
        yaw = start[2] + yaw
    mid = yaw - 0.5 * dyaw
    # sinc is the normalised sinc, sin(pi x)/(pi x): sin(a/2)/(a/2) = sinc(a / (2 pi)).
    step = vel[..., 0] * dt * sinc(dyaw / (2 * np.pi))
    x, y = cumsum(step * cos(mid)), cumsum(step * sin(mid))
    if start is not None:
        x, y = start[0] + x, start[1] + y
    return stack([x, y, yaw])
