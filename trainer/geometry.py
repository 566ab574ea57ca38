"""Planar (SE(2)) helpers of the trainer, in numpy (the reader) and torch (the objective).

A planar pose is ``[x, y, yaw]``: metres, radians, yaw counter-clockwise, in some
parent frame (the episode's odometry frame for shard poses).  The angle wrap and the
unicycle integrator are the pipeline's (:mod:`exaug.pipeline.planar`, one of each in
the project), re-exported here for the trainer's modules.
"""

from __future__ import annotations

import numpy as np

from exaug.pipeline.planar import integrate_unicycle, wrap_angle

__all__ = ["integrate_unicycle", "relative_pose", "wrap_angle"]


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``b`` expressed in the frame of pose ``a``; both (..., 3) [x, y, yaw] in one parent frame.

    Returns (..., 3): the position of ``b`` rotated into ``a``'s axes and the yaw difference,
    wrapped to [-pi, pi).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])], axis=-1)
