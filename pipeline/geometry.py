"""Rigid-body geometry: rotations, 4x4 transforms and planar SE(2) poses.

Conventions (see DESIGN.md):

- Robot / camera *body* frame: x forward, y left, z up (REP 103).
- Camera *optical* frame: x right, y down, z forward.  ``BODY_FROM_OPTICAL``
  maps optical coordinates to body coordinates.
- Roll-pitch-yaw are the ROS / URDF fixed-axis angles: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
- A transform ``T_a_from_b`` (4x4) maps points in frame b to frame a:
  ``p_a = T_a_from_b @ p_b``.
- A planar pose is ``[x, y, yaw]`` (m, m, rad, yaw CCW about z) in some odometry frame.

Every function takes numpy arrays or torch tensors and returns the same kind (batched
over leading dimensions).  Python lists are treated as numpy.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from exaug.pipeline.planar import wrap_angle

__all__ = [
    "BODY_FROM_OPTICAL",
    "OPTICAL_FROM_BODY",
    "rpy_to_matrix",
    "portable_rpy_to_matrix",
    "portable_sincos",
    "matrix_to_rpy",
    "rot_x",
    "rot_y",
    "rot_z",
    "make_transform",
    "invert_transform",
    "transform_points",
    "se2_compose",
    "se2_inverse",
    "se2_relative",
    "se2_to_matrix",
    "wrap_angle",
]

#: Rotation taking optical-frame coordinates (x right, y down, z forward) to body-frame
#: coordinates (x forward, y left, z up).  Columns are the optical axes seen in the body frame.
BODY_FROM_OPTICAL = np.array(
    [[0.0, 0.0, 1.0],
     [-1.0, 0.0, 0.0],
     [0.0, -1.0, 0.0]]
)
OPTICAL_FROM_BODY = BODY_FROM_OPTICAL.T.copy()


# ----------------------------------------------------------------------------
# numpy / torch dispatch: the handful of ops that differ in name.


def _is_torch(x) -> bool:
    return isinstance(x, torch.Tensor)


def _as_array(x):
    if _is_torch(x):
        return x if x.is_floating_point() else x.double()
    return np.asarray(x, dtype=np.float64) if not isinstance(x, np.ndarray) or x.dtype.kind != "f" else x


def _stack(xs, axis, like):
    return torch.stack(xs, dim=axis) if _is_torch(like) else np.stack(xs, axis=axis)


def _atan2(y, x):
    return torch.atan2(y, x) if _is_torch(y) else np.arctan2(y, x)


def _sqrt(x):
    return torch.sqrt(x) if _is_torch(x) else np.sqrt(x)


def _sin(x):
    return torch.sin(x) if _is_torch(x) else np.sin(x)


def _cos(x):
    return torch.cos(x) if _is_torch(x) else np.cos(x)


def _zeros_like(x):
    return torch.zeros_like(x) if _is_torch(x) else np.zeros_like(x)


def _ones_like(x):
    return torch.ones_like(x) if _is_torch(x) else np.ones_like(x)


def _swap_last2(x):
    return x.transpose(-1, -2) if _is_torch(x) else np.swapaxes(x, -1, -2)


# ----------------------------------------------------------------------------
# Rotations


def _axis_rotation(angle, axis: int):
    angle = _as_array(angle)
    c, s = _cos(angle), _sin(angle)
    o, z = _ones_like(angle), _zeros_like(angle)
    if axis == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return _stack([_stack(r, -1, angle) for r in rows], -2, angle)


def rot_x(angle):
    """Rotation about x by ``angle`` (rad), shape (..., 3, 3)."""
    return _axis_rotation(angle, 0)


def rot_y(angle):
    """Rotation about y by ``angle`` (rad), shape (..., 3, 3)."""
    return _axis_rotation(angle, 1)


def rot_z(angle):
    """Rotation about z by ``angle`` (rad), shape (..., 3, 3)."""
    return _axis_rotation(angle, 2)


def rpy_to_matrix(rpy):
    """Roll-pitch-yaw (..., 3) rad -> rotation (..., 3, 3), ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    rpy = _as_array(rpy)
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    return rot_z(y) @ rot_y(p) @ rot_x(r)


# sin and cos as a fixed sequence of IEEE operations (the polynomial of the render kernel's
# p_sincos in pipeline/splat_kernel.c): a camera's constants, which every rendered pixel depends
# on, must not depend on which libm or SIMD variant of numpy this CPU runs.
_PIO2_HI = float.fromhex("0x1.921fb544p+0")
_PIO2_LO = float.fromhex("0x1.0b4611a626331p-34")
_SIN = (-0.16666666666666666, 0.008333333333333333, -0.0001984126984126984, 2.7557319223985893e-06,
        -2.505210838544172e-08, 1.6059043836821613e-10, -7.647163731819816e-13, 2.8114572543455206e-15,
        -8.22063524662433e-18)
_COS = (0.041666666666666664, -0.001388888888888889, 2.48015873015873e-05, -2.755731922398589e-07,
        2.08767569878681e-09, -1.1470745597729725e-11, 4.779477332387385e-14, -1.5619206968586225e-16,
        4.110317623312165e-19)


def portable_sincos(x: float) -> tuple[float, float]:
    """(sin x, cos x) of a float (|x| < 2^20 rad), the same bits on every machine (~1 ulp)."""
    x = float(x)
    k = float(round(x * (2.0 / math.pi)))  # round half to even, as the kernel's rint
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    z = r * r
    sp, cp = _SIN[-1], _COS[-1]
    for c in reversed(_SIN[:-1]):
        sp = c + z * sp
    for c in reversed(_COS[:-1]):
        cp = c + z * cp
    sn = r + (r * z) * sp
    cs = (1.0 - 0.5 * z) + (z * z) * cp
    q = int(k) & 3
    s1, c1 = (cs, sn) if q & 1 else (sn, cs)
    return (-s1 if q in (2, 3) else s1), (-c1 if q in (1, 2) else c1)


def portable_rpy_to_matrix(rpy) -> np.ndarray:
    """:func:`rpy_to_matrix` of one (3,) roll-pitch-yaw, float64, from :func:`portable_sincos`
    with every entry's products summed in a fixed order (numpy's matmul picks a BLAS kernel by
    CPU)."""
    (sr, cr), (sp, cp), (sy, cy) = (portable_sincos(a) for a in rpy)
    return np.array([
        [cy * cp, (cy * sp) * sr - sy * cr, (cy * sp) * cr + sy * sr],
        [sy * cp, (sy * sp) * sr + cy * cr, (sy * sp) * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ], np.float64)


def matrix_to_rpy(R):
    """Rotation (..., 3, 3) -> roll-pitch-yaw (..., 3) rad, the inverse of :func:`rpy_to_matrix`.

    Pitch is in [-pi/2, pi/2]; roll and yaw in (-pi, pi].  At gimbal lock (|pitch| = pi/2)
    roll is set to 0 and yaw carries the whole rotation about the vertical.
    """
    R = _as_array(R)
    sp = -R[..., 2, 0]
    sp = sp.clamp(-1.0, 1.0) if _is_torch(sp) else np.clip(sp, -1.0, 1.0)
    cp = _sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    pitch = _atan2(sp, cp)
    roll = _atan2(R[..., 2, 1], R[..., 2, 2])
    yaw = _atan2(R[..., 1, 0], R[..., 0, 0])
    locked = cp < 1e-9
    if (locked.any() if _is_torch(locked) else np.any(locked)):
        # R = Rz(yaw) Ry(+-pi/2) Rx(roll) depends only on yaw -+ roll: put it all in yaw.
        yaw_l = _atan2(-R[..., 0, 1], R[..., 1, 1])
        if _is_torch(R):
            roll = torch.where(locked, torch.zeros_like(roll), roll)
            yaw = torch.where(locked, yaw_l, yaw)
        else:
            roll = np.where(locked, 0.0, roll)
            yaw = np.where(locked, yaw_l, yaw)
    return _stack([roll, pitch, yaw], -1, R)


# ----------------------------------------------------------------------------
# 4x4 transforms


def make_transform(R, t):
    """Rotation (..., 3, 3) and translation (..., 3) -> homogeneous transform (..., 4, 4)."""
    R = _as_array(R)
    t = _as_array(t)
    if _is_torch(R) or _is_torch(t):
        ref = R if _is_torch(R) else t
        R = torch.as_tensor(R, dtype=ref.dtype, device=ref.device)
        t = torch.as_tensor(t, dtype=ref.dtype, device=ref.device)
        batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
        T = torch.zeros(batch + (4, 4), dtype=R.dtype, device=R.device)
    else:
        batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
        T = np.zeros(batch + (4, 4), dtype=np.result_type(R.dtype, t.dtype))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T):
    """Inverse of rigid transforms (..., 4, 4) (uses R^T, not a general matrix inverse)."""
    T = _as_array(T)
    Rt = _swap_last2(T[..., :3, :3])
    t = T[..., :3, 3:]
    return make_transform(Rt, (-(Rt @ t))[..., 0])


def transform_points(T, pts):
    """Apply rigid transforms to points.

    Args:
        T: (4, 4), or (*B, 4, 4) whose batch dims *B are the leading dims of ``pts``
            (e.g. T (B, 4, 4) with pts (B, N, 3) or (B, H, W, 3)).
        pts: (..., 3).
    Returns:
        (..., 3) points, same kind/dtype as ``pts`` (T is cast to it).
    """
    pts = _as_array(pts)
    T = _as_array(T)
    if _is_torch(pts):
        T = torch.as_tensor(T, dtype=pts.dtype, device=pts.device)
    elif _is_torch(T):
        pts = torch.as_tensor(pts, dtype=T.dtype, device=T.device)
    else:
        T = T.astype(np.result_type(T.dtype, pts.dtype), copy=False)
    batch = T.shape[:-2]
    nb = len(batch)
    if tuple(pts.shape[:nb]) != tuple(batch) and nb:
        raise ValueError(f"transform batch {tuple(batch)} is not a leading part of points {tuple(pts.shape)}")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    flat = pts.reshape(tuple(batch) + (-1, 3))
    out = flat @ _swap_last2(R) + t[..., None, :]
    return out.reshape(pts.shape)


# ----------------------------------------------------------------------------
# Planar SE(2) poses [x, y, yaw]


def _se2_parts(p):
    p = _as_array(p)
    return p, p[..., 0], p[..., 1], p[..., 2]


def se2_compose(a, b):
    """``a ∘ b``: pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame. (..., 3)."""
    a, b = _as_array(a), _as_array(b)
    if _is_torch(a) != _is_torch(b):  # mixed: work in torch, on the tensor's device
        ref = a if _is_torch(a) else b
        a = torch.as_tensor(a, dtype=ref.dtype, device=ref.device)
        b = torch.as_tensor(b, dtype=ref.dtype, device=ref.device)
    a, ax, ay, ath = _se2_parts(a)
    b, bx, by, bth = _se2_parts(b)
    c, s = _cos(ath), _sin(ath)
    return _stack([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(ath + bth)], -1, a)


def se2_inverse(p):
    """Inverse pose: the parent frame's origin seen from ``p``. (..., 3)."""
    p, x, y, th = _se2_parts(p)
    c, s = _cos(th), _sin(th)
    return _stack([-(c * x + s * y), s * x - c * y, wrap_angle(-th)], -1, p)


def se2_relative(p_from, p_to):
    """``p_to`` expressed in the frame of ``p_from`` (x forward, y left), yaw wrapped. (..., 3)."""
    return se2_compose(se2_inverse(p_from), p_to)


def se2_to_matrix(p, z=0.0):
    """Planar pose (..., 3) -> 4x4 transform (..., 4, 4) at height ``z`` with zero roll/pitch.

    ``z`` may be a scalar or broadcast against the batch (e.g. a per-frame base height).
    """
    p = _as_array(p)
    R = rot_z(p[..., 2])
    if _is_torch(p):
        zz = torch.as_tensor(z, dtype=p.dtype, device=p.device).expand(p.shape[:-1])
    else:
        zz = np.broadcast_to(np.asarray(z, dtype=p.dtype), p.shape[:-1])
    t = _stack([p[..., 0], p[..., 1], zz], -1, p)
    return make_transform(R, t)
