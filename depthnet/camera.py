"""Cameras as batched, differentiable torch ops for depth training and inference.

Two kinds, one interface (``backproject(depth) -> points``, ``project(points) ->
pixels, valid``), all in the camera optical frame (x right, y down, z forward),
z-depth in metres, pixels with centres at integers (u along the width):

* :class:`LearnedCamera`: the Depth360 lens profile, one per image, predicted by
  the decoder's camera head (see reference/cameras.md for the maths).
* :class:`FixedCamera`: a calibrated camera from a manifest.  Unit rays are
  precomputed once; projection is analytic for an undistorted pinhole and goes
  through :mod:`exaug.pipeline.cameras` for the other models.
"""

from __future__ import annotations

import numpy as np
import torch

from exaug.pipeline import geometry as geo
from exaug.pipeline.cameras import Camera, learned_height, lens_lines

EPS = 1e-7


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(H, W) u and v coordinates (pixel centres at integers)."""
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                          torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return u, v


class LearnedCamera:
    """Depth360 learned camera for a batch of images of size (height, width).

    drops, widths: (B, K); cam_range (B, 2) = (sx, sy); cam_offset (B, 2) = (ox, oy).
    """

    def __init__(self, drops, widths, cam_range, cam_offset, height: int, width: int):
        self.a, self.b = lens_lines(drops, widths, EPS)
        self.rng, self.off = cam_range, cam_offset
        self.height, self.width = int(height), int(width)
        self.cx, self.cy = (width - 1) / 2.0, (height - 1) / 2.0

    def _h(self, r: torch.Tensor) -> torch.Tensor:
        # r: (B, N) -> h(r): (B, N)
        return learned_height(r, self.a.unsqueeze(1), self.b.unsqueeze(1))

    def backproject(self, depth: torch.Tensor) -> torch.Tensor:
        """depth (B, 1, H, W) z-depth m -> points (B, 3, H*W) in the optical frame."""
        bsz, _, hgt, wid = depth.shape
        u, v = pixel_grid(hgt, wid, depth.device, depth.dtype)
        cx, cy = (wid - 1) / 2.0, (hgt - 1) / 2.0
        x = self.off[:, 0:1] + self.rng[:, 0:1] * ((u.reshape(1, -1) - cx) / cx)
        y = self.off[:, 1:2] + self.rng[:, 1:2] * ((v.reshape(1, -1) - cy) / cy)
        r = torch.sqrt(x * x + y * y + EPS)
        h = self._h(r) + EPS
        d = depth.reshape(bsz, -1)
        return torch.stack([d * x / h, d * y / h, d], dim=1)

    def project(self, points: torch.Tensor):
        """points (B, 3, N) optical frame -> pixels (B, N, 2) (u, v) and valid (B, N) bool.

        Closed form: with ρ = |(X, Y)| / Z, the normalised radius is r = min_k ρ b_k / (1 - ρ a_k)
        (a_k <= 0, so every denominator is >= 1).
        """
        X, Y, Z = points[:, 0], points[:, 1], points[:, 2]
        zc = Z.clamp(min=1e-3)
        rxy = torch.sqrt(X * X + Y * Y + EPS)
        rho = rxy / zc
        rk = rho.unsqueeze(2) * self.b.unsqueeze(1) / (1.0 - rho.unsqueeze(2) * self.a.unsqueeze(1))
        r = rk.min(dim=2).values
        x = r * X / rxy
        y = r * Y / rxy
        sx, sy = self.rng[:, 0:1] + EPS, self.rng[:, 1:2] + EPS
        u = self.cx + self.cx * (x - self.off[:, 0:1]) / sx
        v = self.cy + self.cy * (y - self.off[:, 1:2]) / sy
        valid = (Z > 1e-3) & (r < 1.0)
        return torch.stack([u, v], dim=2), valid


class FixedCamera:
    """A calibrated camera (manifest dict at the network's working size), shared by the batch."""

    def __init__(self, manifest: dict, height: int, width: int, device=None):
        self.manifest = manifest
        self.height, self.width = int(height), int(width)
        m = manifest
        if (int(m["width"]), int(m["height"])) != (self.width, self.height):
            raise ValueError(f"camera is {m['width']}x{m['height']}, images are {self.width}x{self.height}")
        self.pinhole = m["model"] == "pinhole" and all(abs(float(m.get(k) or 0.0)) < 1e-12
                                                       for k in ("k1", "k2", "p1", "p2", "k3"))
        self._cam = None
        if self.pinhole:
            fx, fy, cx, cy = (float(m[k]) for k in ("fx", "fy", "cx", "cy"))
            self.k = (fx, fy, cx, cy)
            u, v = pixel_grid(self.height, self.width, device)
            rays = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], 0)
            self.valid_pixels = torch.ones(self.height, self.width, dtype=torch.bool, device=device)
        else:
            self._cam = Camera.from_manifest(m)
            u, v = pixel_grid(self.height, self.width, device, torch.float64)
            uv = torch.stack([u.reshape(-1), v.reshape(-1)], 1)
            rays, valid = self._cam.unproject(uv)
            rays = torch.as_tensor(rays, dtype=torch.float64)
            valid = torch.as_tensor(valid) & (rays[:, 2] > 1e-6)
            # z-depth back-projection: P = D * ray / ray_z; pixels with z <= 0 have no z-depth.
            rays = torch.where(valid[:, None], rays / rays[:, 2:3].clamp(min=1e-6), torch.zeros_like(rays))
            rays = rays.T.reshape(3, self.height, self.width).float().to(device)
            self.valid_pixels = valid.reshape(self.height, self.width).to(device)
        self.rays = rays.reshape(3, -1)  # (3, H*W), z = 1

    def to(self, device):
        self.rays = self.rays.to(device)
        self.valid_pixels = self.valid_pixels.to(device)
        return self

    def backproject(self, depth: torch.Tensor) -> torch.Tensor:
        bsz = depth.shape[0]
        return self.rays.unsqueeze(0) * depth.reshape(bsz, 1, -1)

    def project(self, points: torch.Tensor):
        X, Y, Z = points[:, 0], points[:, 1], points[:, 2]
        if self.pinhole:
            fx, fy, cx, cy = self.k
            zc = Z.clamp(min=1e-3)
            uv = torch.stack([fx * X / zc + cx, fy * Y / zc + cy], 2)
            return uv, Z > 1e-3
        bsz, _, n = points.shape
        # float32 projection (~1e-4 px): this runs per pixel, per source, per scale, per step.
        uv, valid = self._cam.project(points.permute(0, 2, 1).reshape(-1, 3), compute_dtype=torch.float32)
        uv = torch.as_tensor(uv).to(points.dtype).reshape(bsz, n, 2)
        return uv, torch.as_tensor(valid).reshape(bsz, n)


def to_grid(uv: torch.Tensor, valid: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixels (B, N, 2) -> grid_sample grid (B, H, W, 2) with align_corners=True; invalid -> outside."""
    gx = uv[..., 0] / (width - 1) * 2.0 - 1.0
    gy = uv[..., 1] / (height - 1) * 2.0 - 1.0
    grid = torch.stack([gx, gy], -1)
    grid = torch.where(valid.unsqueeze(-1), grid, torch.full_like(grid, 2.0))
    return grid.reshape(uv.shape[0], height, width, 2)


def learned_camera_manifest(drops, widths, cam_range, cam_offset, width: int, height: int,
                            mount: dict | None = None, name: str = "learned") -> dict:
    """A ``learned`` camera manifest dict from (averaged) head outputs (1-D arrays).

    The manifest stores slope weights; from the drops Δh_k = c_k w_k / Σ c w they are
    recovered as c_k ∝ Δh_k / w_k (made non-decreasing, so h stays concave) and
    slopes = diff(c).  Scale is free (Δh normalises it): slopes sum to 1 here.
    """
    drops = np.asarray(drops, dtype=np.float64).reshape(-1)
    widths = np.asarray(widths, dtype=np.float64).reshape(-1)
    widths = np.clip(widths, 1e-6, None)
    widths = widths / widths.sum()
    c = np.maximum.accumulate(np.clip(drops / widths, 0.0, None))
    if c[-1] <= 0:
        c = np.ones_like(c)
    slopes = np.diff(np.concatenate([[0.0], c]))
    slopes = slopes / slopes.sum()
    rng = np.clip(np.asarray(cam_range, dtype=np.float64).reshape(2), 1e-4, 1 - 1e-4)
    off = np.clip(np.asarray(cam_offset, dtype=np.float64).reshape(2), -1 + 1e-4, 1 - 1e-4)
    return {
        "model": "learned", "name": name, "width": int(width), "height": int(height),
        "slopes": [float(s) for s in slopes], "widths": [float(w) for w in widths],
        "sx": float(rng[0]), "sy": float(rng[1]), "ox": float(off[0]), "oy": float(off[1]),
        "mount": mount or {"xyz": [0.0, 0.0, 0.0], "rpy": [0.0, 0.0, 0.0]},
    }


def manifest_drops(manifest: dict) -> tuple[np.ndarray, np.ndarray]:
    """(drops, widths) of a ``learned`` camera manifest (inverse of the above)."""
    s = np.asarray(manifest["slopes"], dtype=np.float64)
    w = np.asarray(manifest["widths"], dtype=np.float64)
    c = np.cumsum(s)
    d = c * w
    return d / max(d.sum(), 1e-12), w


# ----------------------------------------------------------------------------
# Mount and planar odometry -> camera motion


def robot_from_optical(mount: dict | None) -> np.ndarray:
    """4x4 robot-from-optical transform of a manifest mount {xyz, rpy} (camera body frame)."""
    mount = mount or {}
    R = geo.rpy_to_matrix(np.asarray(mount.get("rpy", [0.0, 0.0, 0.0]), dtype=np.float64)) @ geo.BODY_FROM_OPTICAL
    return geo.make_transform(R, np.asarray(mount.get("xyz", [0.0, 0.0, 0.0]), dtype=np.float64))


def planar_to_matrix(pose: np.ndarray) -> np.ndarray:
    """(..., 3) [x, y, yaw] -> (..., 4, 4) odometry-from-robot."""
    return geo.se2_to_matrix(np.asarray(pose, dtype=np.float64))


def odometry_camera_motion(pose_target: np.ndarray, pose_source: np.ndarray, mount: dict | None) -> np.ndarray:
    """(..., 4, 4) source-optical-from-target-optical transform from planar odometry.

    A point P in the target frame's optical coordinates is at ``T @ P`` in the source
    frame's optical coordinates: T = M^-1 W_s^-1 W_t M with M robot-from-optical.
    """
    M = robot_from_optical(mount)
    Wt, Ws = planar_to_matrix(pose_target), planar_to_matrix(pose_source)
    return np.linalg.inv(M) @ np.linalg.inv(Ws) @ Wt @ M
