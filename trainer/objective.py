"""The geometry-aware objective J of ExAug (paper Sec. III-B, eq. 1-4, appendix A-B).

    J = J_pose + w_g J_geo + w_d J_diff + w_t J_trav,   (w_g, w_d, w_t) = (5e3, 0.025, 0.25)

Frames and units: every pose and point here is in the robot frame of the current
observation I_c (x forward, y left, z up, metres; yaw counter-clockwise, radians).
Waypoints are [x, y, yaw] after each of the N_s velocity commands.

Reductions: each term is first computed per sample (summed over waypoints, as in the
paper), then averaged over the batch (``reduction="mean"``, the default) or returned
per sample (``reduction="none"``, shape (B,)).

Readings of the paper that are ours (the paper leaves them open):

* J_pose includes yaw.  ``(p_gt - p_Ns)^2`` = dx^2 + dy^2 + (2 - 2 cos dyaw): the yaw
  part equals dyaw^2 to second order but has no jump at +-pi, so a goal behind the robot
  does not produce a discontinuous gradient.
* J_geo is normalised per sample (L counts that sample's masked entries over all
  waypoints and points); a sample with L = 0 contributes 0.
* t_gt (the traversability target) comes from the same cylinder test as J_geo's mask, at
  the *predicted* waypoints: t_gt_i = 1 when no valid cloud point lies inside the robot
  cylinder (radius r_s', height band) at waypoint i, else 0.

Beyond the paper, probe trajectories (``trav_probe`` in ``out``): the traversability head also
scores K probe arcs per sample (the dataset's ``probe_vel``), each against its own t_gt from
the same cylinder test, and w_t J_trav averaged over the probes joins J.  The policy's own
waypoints are kept clear of the cloud by J_geo, so without probes t_gt = 0 is rare and t_1
does not fall when the robot drives into an obstacle.

The body height band (paper: h_min = 0.2 m masks the ground, h_s = 0.45 m of body) is not
restated here: it is the band each sample's J_geo cloud was cut to, its shard store's
``height_band`` attribute, which the dataset hands over in every batch (``band``).
"""

from __future__ import annotations

import torch

#: Default weights (w_g, w_d, w_t) of the paper (Sec. IV-A).
DEFAULT_WEIGHTS = {"w_g": 5e3, "w_d": 0.025, "w_t": 0.25}
#: The epsilon under the square root of a horizontal distance [m^2]: keeps the gradient of
#: sqrt finite for a point exactly at a waypoint, far below any distance that matters (1e-6 m).
DIST_EPS = 1e-12


def _band_bounds(band, like: torch.Tensor):
    """(lo, hi) of a body height band, broadcastable against (B, P) heights ``like``.

    ``band``: a pair (lo, hi) [m] for the whole batch, or a (B, 2) tensor, one band per
    sample (a batch mixes shard stores, each with its own ``height_band``).
    """
    if isinstance(band, torch.Tensor):
        b = band.to(device=like.device, dtype=like.dtype)
        return b[:, 0:1], b[:, 1:2]
    lo, hi = band
    return float(lo), float(hi)


def _reduce(per_sample: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "mean":
        return per_sample.mean()
    if reduction == "none":
        return per_sample
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")


def j_pose(waypoints: torch.Tensor, goal: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """Goal term (p_gt - p_Ns)^2.

    waypoints (B, N_s, 3) [x, y, yaw]; goal (B, 3) p_gt [x, y, yaw], both in I_c's robot frame.
    Per sample: dx^2 + dy^2 + 2 - 2 cos(dyaw)  [m^2 + rad^2], with d = p_gt - p_Ns.
    """
    last = waypoints[:, -1]
    d = goal - last
    per = d[:, 0] ** 2 + d[:, 1] ** 2 + 2.0 - 2.0 * torch.cos(d[:, 2])
    return _reduce(per, reduction)


def cylinder_mask(waypoints: torch.Tensor, points: torch.Tensor, valid: torch.Tensor, radius: torch.Tensor,
                  band) -> tuple[torch.Tensor, torch.Tensor]:
    """Which points lie inside the robot cylinder at each waypoint.

    waypoints (B, N, 3); points (B, P, 3) in I_c's robot frame [m]; valid (B, P) bool
    (padding is False); radius (B,) r_s [m]; band (lo, hi) [m] or (B, 2), the body height band
    above the ground (the shard's ``height_band``).  Returns ``(m, d)``: m (B, N, P) bool = valid and
    d < r_s and band[0] <= z <= band[1]; d (B, N, P) the horizontal distance [m] from waypoint k
    to the point, eq. (3).

    d_k = |(Q_k^X, Q_k^Y)| with Q_k = T_sk Q_s: a planar rigid motion keeps horizontal
    distances and heights, so d_k is computed from the waypoint's position directly (the
    same value and gradient as rotating every point into every waypoint frame, without the
    (B, N, P, 3) intermediate that dominated the cost).
    """
    dx = points[:, None, :, 0] - waypoints[:, :, None, 0]
    dy = points[:, None, :, 1] - waypoints[:, :, None, 1]
    d = torch.sqrt(dx * dx + dy * dy + DIST_EPS)
    z = points[..., 2]
    lo, hi = _band_bounds(band, z)
    inside = valid & (z >= lo) & (z <= hi)
    m = inside[:, None, :] & (d < radius[:, None, None])
    return m, d


def j_geo(waypoints: torch.Tensor, points: torch.Tensor, weights: torch.Tensor, valid: torch.Tensor,
          radius: torch.Tensor, band, reduction: str = "mean") -> torch.Tensor:
    """Geometry term, eq. (2): (1/L) sum_k sum_p g (r_s - d_k)^2 with g = m * w, L = sum m.

    waypoints (B, N_s, 3) [x, y, yaw]; points (B, P, 3) [m], I_c's cached J_geo cloud in its
    robot frame (padded); weights (B, P) the area weights w^g [m^2]; valid (B, P) bool;
    radius (B,) r_s [m]; band the body height band (see :func:`cylinder_mask`).  A sample with
    no point inside the cylinder at any waypoint (L = 0) contributes 0.  Units: m^4 (area times
    squared penetration depth).
    """
    m, d = cylinder_mask(waypoints, points, valid, radius, band)
    mf = m.to(points.dtype)
    g = mf * weights[:, None, :]
    pen = (radius[:, None, None] - d) ** 2
    num = (g * pen).sum(dim=(1, 2))
    L = mf.sum(dim=(1, 2))
    per = torch.where(L > 0, num / L.clamp(min=1.0), torch.zeros_like(num))
    return _reduce(per, reduction)


def traversability_gt(waypoints: torch.Tensor, points: torch.Tensor, valid: torch.Tensor, radius: torch.Tensor,
                      band) -> torch.Tensor:
    """t_gt (B, N_s) float: 1 where no valid point is inside the cylinder of radius r_s' at waypoint i, else 0."""
    m, _ = cylinder_mask(waypoints, points, valid, radius, band)
    return (~m.any(dim=2)).to(points.dtype)


def j_diff(vel: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """Smoothness term: sum_{i=1}^{N_s-1} (v_{i+1} - v_i)^2 + (w_{i+1} - w_i)^2.

    vel (B, N_s, 2) [v m/s, w rad/s].
    """
    dv = vel[:, 1:] - vel[:, :-1]
    return _reduce((dv ** 2).sum(dim=(1, 2)), reduction)


def j_trav(trav: torch.Tensor, trav_gt: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """Traversability term: sum_i (t_gt_i - t_i)^2.  trav, trav_gt (B, ..., N_s) in [0, 1] (the
    sum runs over the last axis: one term per trajectory, e.g. (B, K) for K probes per sample)."""
    return _reduce(((trav_gt - trav) ** 2).sum(dim=-1), reduction)


def j_imitation(vel: torch.Tensor, vel_target: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """The Imitation Learning baseline's loss: sum_i ||(v, w)_i - (v, w)*_i||^2 (l2 on recorded velocities).

    vel, vel_target (B, N_s, 2) [m/s, rad/s].
    """
    return _reduce(((vel - vel_target) ** 2).sum(dim=(1, 2)), reduction)


def objective(out: dict, batch: dict, w_g: float = DEFAULT_WEIGHTS["w_g"], w_d: float = DEFAULT_WEIGHTS["w_d"],
              w_t: float = DEFAULT_WEIGHTS["w_t"], reduction: str = "mean") -> dict[str, torch.Tensor]:
    """J = J_pose + w_g J_geo + w_d J_diff + w_t J_trav, and its terms.

    ``out``: the policy's outputs: ``vel`` (B, N_s, 2), ``waypoints`` (B, N_s, 3) and, when
    the policy predicts it, ``trav`` (B, N_s).  ``batch``: ``goal_pose`` (B, 3),
    ``cloud_points`` (B, P, 3), ``cloud_weights`` (B, P), ``cloud_valid`` (B, P), ``band``
    (B, 2) the body height band [m] each cloud was cut to (its shard's ``height_band``),
    ``radius`` (B,) r_s and optionally ``radius_trav`` (B,) r_s' (defaults to r_s; equal in
    training).  With ``out["trav_probe"]`` (B, K, N_s) the head's traversability of K probe
    trajectories ``out["probe_waypoints"]`` (B, K, N_s, 3), the terms add ``trav_probe`` (J_trav
    averaged over the probes, in ``total`` with weight w_t), ``trav_probe_gt`` (B, K, N_s) and
    ``trav_probe_neg`` (the batch's share of probe waypoints with t_gt = 0).

    Returns a dict with ``pose``, ``geo``, ``diff``, ``trav`` (when ``out`` has ``trav``),
    ``trav_gt`` (B, N_s), ``j_dagger`` = J_pose + w_g J_geo + w_d J_diff (the paper's J-dagger,
    comparable with policies that predict no traversability) and ``total`` = J.
    """
    wp = out["waypoints"]
    r = batch["radius"]
    r_t = batch.get("radius_trav", r)
    pts, wts, val = batch["cloud_points"], batch["cloud_weights"], batch["cloud_valid"]
    band = batch["band"]
    terms = {
        "pose": j_pose(wp, batch["goal_pose"], reduction),
        "geo": j_geo(wp, pts, wts, val, r, band, reduction),
        "diff": j_diff(out["vel"], reduction),
    }
    # The target is a function of the predicted waypoints but carries no gradient to them.
    terms["trav_gt"] = traversability_gt(wp.detach(), pts, val, r_t, band)
    terms["j_dagger"] = terms["pose"] + w_g * terms["geo"] + w_d * terms["diff"]
    total = terms["j_dagger"]
    if out.get("trav") is not None:
        terms["trav"] = j_trav(out["trav"], terms["trav_gt"], reduction)
        total = total + w_t * terms["trav"]
    if out.get("trav_probe") is not None:
        pw = out["probe_waypoints"].detach()
        B, K, N = pw.shape[:3]
        # the K probes' waypoints side by side: one cylinder test against each sample's cloud
        gt = traversability_gt(pw.reshape(B, K * N, 3), pts, val, r_t, band).reshape(B, K, N)
        terms["trav_probe_gt"] = gt
        terms["trav_probe_neg"] = 1.0 - gt.mean()  # the share of t_gt = 0 the head learns from (logged)
        terms["trav_probe"] = _reduce(j_trav(out["trav_probe"], gt, "none").mean(dim=1), reduction)
        total = total + w_t * terms["trav_probe"]
    terms["total"] = total
    return terms
