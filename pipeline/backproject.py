"""Depth images -> robot-frame coloured point clouds, and the J_geo clouds of the objective.

Frames and units: depth is z-depth in metres in the source camera's optical frame
(x right, y down, z forward); clouds come out in the *robot* frame of the same
frame (x forward, y left, z up, origin on the ground under the robot), metres,
via ``Camera.mount`` (robot-from-optical).  A pixel gives no point when it is
outside the lens (``camera.valid_mask()``), its ray is more than
``MAX_INCIDENCE_DEG`` (``render_defaults``, or a run's ``max_incidence_deg``) off its
lens's axis (z-depth is ill-conditioned there, see ``render_defaults``; each pixel of a
dual fisheye is along its own lens's axis, so both lenses give points), its depth is
<= 0 or non-finite, or it is a *flying pixel*: a depth value stranded between two
surfaces at a depth discontinuity (see :func:`flying_pixels`).

The J_geo cloud of a frame (paper eq. jgeo and appendix "Masked normalization
weight") is its robot-frame points in the collision height band (0.2-0.65 m) and
within a radius covering the longest predicted trajectory plus the largest robot,
each with the area weight w^g = f_dist(Q[i-1,j], Q[i+1,j]) * f_dist(Q[i,j-1], Q[i,j+1])
computed on the pixel grid before filtering (:func:`area_weights`).
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np
import torch

from exaug.pipeline import splat_kernel
from exaug.pipeline.cameras import Camera
from exaug.pipeline.render_defaults import COS_MAX_INCIDENCE, FLYING_RATIO, FLYING_REL_JUMP, MAX_INCIDENCE_DEG
from exaug.pipeline.schemas import DEFAULT_HEIGHT_BAND
from exaug.pipeline.splat_kernel import incidence_cos

__all__ = [
    "flying_pixels", "robot_rays", "sky_rays", "robot_points", "colored_cloud", "area_weights", "jgeo_cloud",
    "incidence_cos", "HEIGHT_BAND", "SKY_DEPTH", "MAX_INCIDENCE_DEG", "COS_MAX_INCIDENCE",
]

#: Collision height band of the robot cylinder, metres (its one owner: pipeline/schemas.py).
HEIGHT_BAND = DEFAULT_HEIGHT_BAND

#: z-depth (m) at which :func:`colored_cloud` places rays that hit nothing (sky), when asked.
SKY_DEPTH = 1.0e4


def flying_pixels(depth: torch.Tensor, rel_jump: float = FLYING_REL_JUMP, ratio: float = FLYING_RATIO) -> torch.Tensor:
    """Flying-pixel mask of z-depth images (..., H, W) -> (..., H, W) bool.

    A pixel is flying along an axis when the depth gaps to *both* of its
    neighbours on that axis exceed ``rel_jump`` times its depth and are more than
    ``ratio`` times the smaller of the gaps one step further out.  On any smooth
    surface, including the ground seen at grazing angles where consecutive gaps
    grow steadily, neighbouring gaps are alike and nothing is flagged; a value
    interpolated across an occlusion edge (foreground, stray, background) has two
    big gaps beside small ones.  Pixels within two of the border, or next to a
    missing depth, are never flagged on that axis (NaN comparisons are false).
    """
    d = depth.float()
    d = torch.where(torch.isfinite(d) & (d > 0), d, torch.full_like(d, float("nan")))
    out = torch.zeros(d.shape, dtype=torch.bool, device=d.device)
    for dim in (-1, -2):
        n = d.shape[dim]
        if n < 5:
            continue
        c = d.narrow(dim, 2, n - 4)
        m1, p1 = d.narrow(dim, 1, n - 4), d.narrow(dim, 3, n - 4)
        m2, p2 = d.narrow(dim, 0, n - 4), d.narrow(dim, 4, n - 4)
        g = torch.minimum((c - m1).abs(), (p1 - c).abs())
        o = torch.minimum((m1 - m2).abs(), (p2 - p1).abs())
        flag = (g > rel_jump * c) & (g > ratio * o)
        pad = [0, 0] * (-dim - 1) + [2, 2]
        out |= torch.nn.functional.pad(flag, pad, value=False)
    return out


#: robot_rays' cache: (camera content, device) -> rays, most recently used last.  Keyed by what the
#: camera *is*, not by the object: the render and clouds stages build a new Camera per episode.
_RAYS: "OrderedDict[tuple, tuple]" = OrderedDict()
_RAYS_MAX = 16
_RAYS_LOCK = threading.Lock()


def _camera_key(camera: Camera) -> tuple:
    """Everything that decides a camera's rays: model, size, intrinsics (``params``) and mount."""
    return (camera.model, camera.width, camera.height, repr(sorted(camera.params.items())),
            camera.mount.numpy().tobytes())


def _rays(camera: Camera, device=None, max_incidence_deg: float | None = None) -> tuple:
    key = (_camera_key(camera), str(torch.device(device) if device is not None else torch.device("cpu")),
           max_incidence_deg)
    with _RAYS_LOCK:
        hit = _RAYS.get(key)
        if hit is not None:
            _RAYS.move_to_end(key)
            return hit

    if splat_kernel.available():
        # the render kernel's rays are the definition (the same bits on every CPU); CUDA gets them too
        d, o, k, lens_ok = splat_kernel.rays_cpu(camera, max_incidence_deg=max_incidence_deg)
        hit = tuple(torch.from_numpy(np.ascontiguousarray(a)).to(device) for a in (d, o, k, k & lens_ok))
    else:
        hit = _torch_rays(camera, device, max_incidence_deg)
    with _RAYS_LOCK:
        _RAYS[key] = hit
        while len(_RAYS) > _RAYS_MAX:
            _RAYS.popitem(last=False)
    return hit


def _torch_rays(camera: Camera, device=None, max_incidence_deg: float | None = None) -> tuple:
    """The torch path's rays (no C compiler): ``Camera.ray_grid`` through the mount, within
    ``splat_kernel.TORCH_UV_TOLERANCE_PX``-level agreement with the kernel's."""
    rays, ok = camera.ray_grid(device)  # unit rays, optical frame, float64
    rz = rays[..., 2] * camera.lens_sign(rays.device)  # along the pixel's own lens axis (a dual fisheye's rear: -z)
    ok = ok & (rz > incidence_cos(max_incidence_deg))
    z1 = rays / torch.where(ok, rz, torch.ones_like(rz))[..., None]
    T = camera.mount.to(device=rays.device, dtype=torch.float64)
    dirs = (z1 @ T[:3, :3].T).to(torch.float32)
    sky = ok & camera.valid_mask().to(rays.device)
    return dirs, T[:3, 3].to(torch.float32), ok, sky


def robot_rays(camera: Camera, device=None, max_incidence_deg: float | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per pixel, the robot-frame direction of a unit z-depth step, (H, W, 3) float32, the
    mount origin (3,) float32 and whether the pixel has a z-depth ray (H, W) bool: within
    ``max_incidence_deg`` (default :data:`MAX_INCIDENCE_DEG`) of its lens's axis; cached per
    camera (by content, see ``_camera_key``), device and limit.  A pixel at z-depth d is at
    ``origin + d * dirs``."""
    return _rays(camera, device, max_incidence_deg)[:3]


def sky_rays(camera: Camera, device=None, max_incidence_deg: float | None = None) -> torch.Tensor:
    """(H, W) bool: the pixels of :func:`colored_cloud`'s sky (a z-depth ray, inside the lens)."""
    return _rays(camera, device, max_incidence_deg)[3]


def robot_points(depth, camera: Camera, *, remove_flying: bool = True, rel_jump: float = FLYING_REL_JUMP,
                 ratio: float = FLYING_RATIO, max_incidence_deg: float | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Back-project z-depth (..., H, W) [m] through ``camera`` into its robot frame.

    Returns points (..., H, W, 3) float32 robot frame [m] (NaN where invalid) and
    valid (..., H, W) bool (lens, z-depth exists within ``max_incidence_deg`` of the lens's
    axis, depth finite and > 0, not flying).  Same points as ``cameras.backproject``
    followed by the mount, from cached robot-frame ray directions.
    """
    d = depth if isinstance(depth, torch.Tensor) else torch.as_tensor(np.asarray(depth))
    d = d.float()
    if tuple(d.shape[-2:]) != (camera.height, camera.width):
        raise ValueError(f"depth images are {tuple(d.shape[-2:])} (H, W) but the camera is "
                         f"{camera.height}x{camera.width}")
    dirs, origin, ray_ok = robot_rays(camera, d.device, max_incidence_deg)
    valid = ray_ok & torch.isfinite(d) & (d > 0)
    if remove_flying:
        valid &= ~flying_pixels(d, rel_jump, ratio)
    robot = d.unsqueeze(-1) * dirs + origin  # a product, then a sum: the kernel's order (no fused addcmul)
    robot.masked_fill_(~valid.unsqueeze(-1), float("nan"))
    return robot, valid


def colored_cloud(depth, rgb, camera: Camera, *, sky_depth: float | None = None,
                  **kw) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Robot-frame coloured cloud of depth (..., H, W) [m] and RGB (..., H, W, 3) uint8.

    Returns points (..., H, W, 3) float32 [m] (NaN invalid), colors (..., H, W, 3)
    float32 on the 0-255 scale, valid (..., H, W) bool.  Keeping the pixel grid
    (rather than a flat list) lets :func:`area_weights` use grid neighbours.

    ``sky_depth`` (m, e.g. :data:`SKY_DEPTH`): pixels inside the lens whose ray has a
    z-depth but whose depth is NaN/inf (a ray that hit nothing: the sky of the
    synthetic worlds' ground truth) become points at that z-depth instead of no
    point, so view synthesis paints the sky behind everything, as it does with a
    depth estimator that gives the sky a large depth.  At 10 km the parallax between
    mounts is far below a pixel.  Never use these clouds for J_geo (``robot_points``).
    """
    pts, valid = robot_points(depth, camera, **kw)
    if sky_depth is not None:
        d = depth if isinstance(depth, torch.Tensor) else torch.as_tensor(np.asarray(depth))
        mi = kw.get("max_incidence_deg")
        dirs, origin, _ = robot_rays(camera, pts.device, mi)
        sky = sky_rays(camera, pts.device, mi) & ~torch.isfinite(d.to(pts.device).float())
        pts = torch.where(sky.unsqueeze(-1), dirs * torch.tensor(float(sky_depth)) + origin, pts)
        valid = valid | sky
    col = rgb if isinstance(rgb, torch.Tensor) else torch.as_tensor(np.asarray(rgb))
    if tuple(col.shape[:-1]) != tuple(pts.shape[:-1]) or col.shape[-1] != 3:
        raise ValueError(f"rgb must be (..., H, W, 3) matching depth {tuple(pts.shape[:-1])}, got {tuple(col.shape)}")
    return pts, col.to(device=pts.device, dtype=torch.float32), valid


def area_weights(points: torch.Tensor, valid: torch.Tensor, max_step: float = 0.5) -> torch.Tensor:
    """The appendix's area weights on the pixel grid: (..., H, W, 3), (..., H, W) -> (..., H, W) float32.

    w^g[i, j] = f_dist(Q[i-1, j], Q[i+1, j]) * f_dist(Q[i, j-1], Q[i, j+1]), f_dist
    the Euclidean distance (m), so w^g is in m^2 (rigid motions do not change it:
    it is the same for every waypoint's frame Q_k).  Boundary handling, per axis:
    both neighbours valid -> the central distance; only one valid (image border,
    lens edge, missing depth) -> twice the one-sided distance; neither -> 0.
    Each factor is capped at ``2 * max_step`` metres so a pixel on an occlusion
    edge does not claim the gap to the surface behind it as its own area.
    Invalid pixels get 0.
    """
    # numpy: its sqrt is correctly rounded and nothing is fused, so the weights are the same bits
    # on every CPU (torch's vectorised norm sums and rounds by instruction set)
    dev = points.device
    P = points.detach().float().cpu().numpy()
    v = valid.detach().bool().cpu().numpy()
    factors = []
    for dim in (-2, -1):  # along W, then along H (dims of the (..., H, W) grid)
        pd = dim - 1  # the same axis in the (..., H, W, 3) points array
        n = P.shape[pd]
        prev_p = np.concatenate([_take(P, pd, 0, 1), _take(P, pd, 0, n - 1)], axis=pd)
        next_p = np.concatenate([_take(P, pd, 1, n), _take(P, pd, n - 1, n)], axis=pd)
        false = np.zeros_like(_take(v, dim, 0, 1))
        prev_v = np.concatenate([false, _take(v, dim, 0, n - 1)], axis=dim)
        next_v = np.concatenate([_take(v, dim, 1, n), false], axis=dim)
        central = _norm(next_p - prev_p)
        fwd = np.float32(2) * _norm(next_p - P)
        bwd = np.float32(2) * _norm(P - prev_p)
        with np.errstate(invalid="ignore"):
            f = np.where(prev_v & next_v, central, np.where(next_v, fwd, np.where(prev_v, bwd, np.float32(0))))
        f = np.minimum(np.nan_to_num(f, nan=0.0), np.float32(2 * max_step)).astype(np.float32)
        factors.append(f)
    w = np.where(v, factors[0] * factors[1], np.float32(0)).astype(np.float32)
    return torch.from_numpy(w).to(dev)


def _take(a: np.ndarray, axis: int, lo: int, hi: int) -> np.ndarray:
    idx = [slice(None)] * a.ndim
    idx[axis] = slice(lo, hi)
    return a[tuple(idx)]


def _norm(d: np.ndarray) -> np.ndarray:
    """|d| over the last axis of (..., 3) float32: sqrt((x^2 + y^2) + z^2), in that order."""
    with np.errstate(invalid="ignore"):
        return np.sqrt((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2])


def jgeo_cloud(points: torch.Tensor, valid: torch.Tensor, radius: float, band=HEIGHT_BAND,
               max_step: float = 0.5) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame, the J_geo cloud: robot-frame points with band[0] <= z <= band[1]
    and horizontal distance <= ``radius`` from the robot, and their area weights.

    points (B, H, W, 3) robot frame [m], valid (B, H, W).  Returns a list of B
    (points (P_b, 3) float32 [m], weights (P_b,) float32 [m^2]) in pixel order.
    """
    if points.ndim == 3:
        points, valid = points[None], valid[None]
    w = area_weights(points, valid, max_step)
    z = points[..., 2]
    r2 = points[..., 0] ** 2 + points[..., 1] ** 2
    keep = valid & (z >= band[0]) & (z <= band[1]) & (r2 <= radius * radius)
    out = []
    for b in range(points.shape[0]):
        k = keep[b]
        out.append((points[b][k].cpu().numpy().astype(np.float32), w[b][k].cpu().numpy().astype(np.float32)))
    return out
