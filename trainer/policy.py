"""The robot-conditioned policy pi_theta(I_c, I_g, r_s, w_l) of ExAug (paper Sec. IV-A, Fig. 3).

    z          = CNN([I_c, I_g])                   8 conv layers, BatchNorm + ReLU, 6 input channels
    (v_i, w_i) = limits(FCv([z, r_s, w_l, c]))     3 FC layers, i = 1..N_s, scaled tanh
    p_i        = integrate(v, w, dt)               waypoints [x, y, yaw] in I_c's robot frame
    t_i        = sigmoid(FCt([z, p_1..N_s, r_s'])) traversability in (0, 1)

Velocity limits: v = v_max (tanh(a) + 1) / 2 in [0, v_max], w = w_l tanh(b), |w| <= w_l.

``c`` is the one addition to the paper's inputs: the policy is trained on several datasets
at once whose robots drive at different speeds and whose step times differ (GS and RECON at
~3 Hz with N_p = 12, KITTI at 10 Hz with N_p = 2), so the metric length of a step, v * dt,
is not visible in the images alone.  At inference a robot passes its own v_max and the dt it
executes commands at.  The policy sees them as the two scales its outputs are multiplied
by: c = [v_max dt N_s (the farthest reach, m), w_l dt N_s (the largest heading change,
rad)], both O(1) for every dataset; raw [v_max, dt] (v_max = 12 m/s for KITTI next to
r_s <= 1 m) swamped the r_s input of FCv (``cond="raw"``, kept to load older checkpoints).

The CNN ends in a global average pool, so any input size works (128x128 targets, 128x256
spherical ones, small images for tests).  FCt sees the waypoints detached: the
traversability head learns to judge a trajectory, it does not move it.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from exaug.trainer.geometry import integrate_unicycle

#: Channels of the 8 conv layers; stride 2 where marked, so a 128 px side ends at 8 px.
CNN_LAYERS = ((32, 2), (32, 1), (64, 2), (64, 1), (128, 2), (128, 1), (256, 2), (256, 1))


class Policy(nn.Module):
    """pi_theta.  ``forward`` returns ``vel`` (B, N_s, 2), ``waypoints`` (B, N_s, 3), ``trav`` (B, N_s)."""

    def __init__(self, n_steps: int = 8, width: float = 1.0, hidden: int = 256, predict_trav: bool = True,
                 cond: str = "raw"):
        super().__init__()
        if cond not in ("raw", "scales"):
            raise ValueError(f"cond must be 'raw' or 'scales', got {cond!r}")
        self.n_steps = int(n_steps)
        self.cond = cond
        self.config = {"n_steps": self.n_steps, "width": float(width), "hidden": int(hidden),
                       "predict_trav": bool(predict_trav), "cond": cond}
        layers, c_in = [], 6
        for c, stride in CNN_LAYERS:
            c = max(int(round(c * width)), 4)
            layers += [nn.Conv2d(c_in, c, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(c),
                       nn.ReLU(inplace=True)]
            c_in = c
        self.cnn = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.z_dim = c_in
        self.fcv = nn.Sequential(nn.Linear(c_in + 4, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden),
                                 nn.ReLU(inplace=True), nn.Linear(hidden, 2 * self.n_steps))
        self.fct = None
        if predict_trav:
            self.fct = nn.Sequential(nn.Linear(c_in + 3 * self.n_steps + 1, hidden), nn.ReLU(inplace=True),
                                     nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, self.n_steps))

    def encode(self, image_c: torch.Tensor, image_g: torch.Tensor) -> torch.Tensor:
        """z (B, z_dim) from I_c, I_g: (B, 3, H, W), uint8 [0, 255] or float [0, 1]."""
        x = torch.cat([image_c, image_g], dim=1)
        x = x.float() / 255.0 if not x.is_floating_point() else x
        return self.cnn((x - 0.5) / 0.25)

    def forward(self, image_c, image_g, radius, w_limit, v_max, dt, radius_trav=None, probe_vel=None) -> dict:
        """radius r_s (B,) [m], w_limit w_l (B,) [rad/s], v_max (B,) [m/s], dt (B,) [s];
        radius_trav r_s' (B,) [m] for the traversability head (default r_s).  probe_vel (B, K, N_s, 2)
        [m/s, rad/s] (training only, beyond the paper): K probe trajectories whose waypoints
        (``probe_waypoints`` (B, K, N_s, 3)) the traversability head also scores (``trav_probe``
        (B, K, N_s))."""
        z = self.encode(image_c, image_g)
        out = self.heads(z, radius, w_limit, v_max, dt, radius_trav)
        if probe_vel is not None and self.fct is not None:
            B, K, N = probe_vel.shape[:3]
            pw = integrate_unicycle(probe_vel.reshape(B * K, N, 2), dt.repeat_interleave(K)).reshape(B, K, N, 3)
            out["probe_waypoints"] = pw
            out["trav_probe"] = self.trav(z, pw, radius if radius_trav is None else radius_trav)
        return out

    def heads(self, z, radius, w_limit, v_max, dt, radius_trav=None) -> dict:
        """FCv, integration and FCt on a given embedding z (B, z_dim): lets callers vary the
        robot parameters without re-running the CNN."""
        B = z.shape[0]
        if self.cond == "scales":
            cond = torch.stack([radius, w_limit, v_max * dt * self.n_steps, w_limit * dt * self.n_steps], dim=1)
        else:
            cond = torch.stack([radius, w_limit, v_max, dt], dim=1)
        cond = cond.to(z.dtype)
        a = self.fcv(torch.cat([z, cond], dim=1)).view(B, self.n_steps, 2)
        v = v_max[:, None] * 0.5 * (torch.tanh(a[..., 0]) + 1.0)
        w = w_limit[:, None] * torch.tanh(a[..., 1])
        vel = torch.stack([v, w], dim=-1)
        wp = integrate_unicycle(vel, dt)
        out = {"vel": vel, "waypoints": wp, "trav": None}
        if self.fct is not None:
            out["trav"] = self.trav(z, wp, radius if radius_trav is None else radius_trav)
        return out

    def trav(self, z: torch.Tensor, waypoints: torch.Tensor, radius_trav: torch.Tensor) -> torch.Tensor:
        """FCt: traversability (..., N_s) in (0, 1) of given waypoints (..., N_s, 3) [m, m, rad] in
        I_c's robot frame, for the embeddings z (B, z_dim) and r_s' (B,) [m].  Leading dims after B
        (e.g. K probe trajectories per sample, (B, K, N_s, 3)) share their sample's z and r_s'."""
        if self.fct is None:
            raise ValueError("this policy has no traversability head (predict_trav=False)")
        extra = waypoints.shape[1:-2]
        n = math.prod(extra)
        zz = z.repeat_interleave(n, dim=0) if n > 1 else z
        rr = radius_trav.repeat_interleave(n, dim=0) if n > 1 else radius_trav
        x = torch.cat([zz, waypoints.detach().reshape(zz.shape[0], -1), rr[:, None].to(z.dtype)], dim=1)
        return torch.sigmoid(self.fct(x)).reshape(*waypoints.shape[:-1])

    @classmethod
    def from_config(cls, cfg: dict) -> Policy:
        return cls(**cfg)


def policy_inputs(batch: dict, device=None) -> dict:
    """The keyword arguments of :meth:`Policy.forward` taken from a collated batch."""
    keys = ("image_c", "image_g", "radius", "w_limit", "v_max", "dt")
    d = {k: batch[k].to(device) if device is not None else batch[k] for k in keys}
    for k in ("radius_trav", "probe_vel"):
        if k in batch:
            d[k] = batch[k].to(device) if device is not None else batch[k]
    return d


def random_policy(batch: dict, n_steps: int, seed: int = 0) -> dict:
    """The Random baseline: v ~ U[0, v_max], w ~ U[-w_l, w_l] per step, integrated like the policy's."""
    g = torch.Generator().manual_seed(int(seed))
    B = batch["radius"].shape[0]
    u = torch.rand(B, n_steps, 2, generator=g)
    v = batch["v_max"][:, None] * u[..., 0]
    w = batch["w_limit"][:, None] * (2 * u[..., 1] - 1)
    vel = torch.stack([v, w], dim=-1)
    return {"vel": vel, "waypoints": integrate_unicycle(vel, batch["dt"]), "trav": None}
