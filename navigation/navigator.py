"""The paper's navigation system (appendix, Algorithm 1): localisation, policy, safety.

Given the robot's current image I_c and a topological map of subgoal images I_g0..I_gN
(node 0 the start, node N the goal), each :meth:`Navigator.step`:

1. **Localisation** (Algorithm 1's inner loop).  For the next ``n_t`` nodes n_g = n_c+1 ..
   n_c+n_t the policy predicts commands towards I_gn_g; their integrated end point
   (x, y, θ) in the robot frame estimates where that subgoal is.  The current node becomes
   the *farthest* n_g with sqrt(x² + y²) < d_l and |θ| < θ_l (skipping subgoals the robot
   has passed).  All candidates are judged from the n_c the step started with: Algorithm 1
   writes n_g = n_c + n_l with n_c updated inside the loop, which would jump past the node
   after a match; the text ("we do this process for N_t subgoal images to allow our system
   to skip a few subgoals") asks for the window of the next N_t nodes, which is what this is.
2. **Policy** (receding horizon).  The commands towards the next subgoal I_g(n_c+1); only
   the first (v_1, ω_1) is executed.
3. **Safety**.  If the traversability of that first step t_1 is not above ``trav_threshold``
   (0.5), v = 0 and the robot pivots: ω = ω_1, at least ``pivot_min`` · ω_l in magnitude
   (a policy that says "blocked" and "straight on" at once would otherwise stand still).
   A policy without a traversability head (imitation) has no safety module.  Beyond the paper,
   ``backoff`` > 0 adds a short reverse while t_1 <= ``backoff_trav`` (a robot pressed against
   an obstacle); off by default.

Parameters (paper, appendix: "we set N_t, d_l, and θ_l to 5, 0.4, 0.2, and 0.5"): four
numbers for three names.  Read as N_t = 5, d_l = 0.4 m, θ_l = 0.2 rad, and 0.5 the safety
module's traversability threshold, the only other constant of Algorithm 1 (p^1 > 0.5).

The robot is described to the policy by :class:`Conditioning` (r_s, r_s' for the
traversability head, ω_l, v_max and the step time dt of its commands).

Everything below :class:`Navigator` is a pure function, tested by hand in
tests/test_navigation.py.  This module imports neither the simulator nor torch: a policy
is anything with ``predict(image, goals, cond) -> {"vel", "waypoints", "trav"}`` and
``prepare(image)`` (see :mod:`exaug.navigation.policy`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class NavSettings:
    n_t: int = 5
    d_l: float = 0.4  # m
    theta_l: float = 0.2  # rad
    trav_threshold: float = 0.5
    pivot_min: float = 0.25  # fraction of ω_l
    # beyond the paper: reverse at this speed (m/s; 0 = off, the paper's pivot only) while t_1 is at
    # or below backoff_trav, the policy's "in contact" (see safety)
    backoff: float = 0.0
    backoff_trav: float = 0.1


@dataclass(frozen=True)
class Conditioning:
    """What the policy is told about the robot: r_s [m], r_s' [m] (traversability head),
    ω_l [rad/s], v_max [m/s], dt [s] (the step time of its N_s commands)."""

    radius: float
    radius_trav: float
    w_limit: float
    v_max: float
    dt: float

    @classmethod
    def of_robot(cls, robot: dict, dt: float, radius=None, radius_trav=None, w_limit=None) -> "Conditioning":
        r = float(robot["radius"] if radius is None else radius)
        return cls(r, float(r if radius_trav is None else radius_trav),
                   float(robot["w_max"] if w_limit is None else w_limit), float(robot["v_max"]), float(dt))


def candidate_nodes(n_c: int, n_last: int, n_t: int) -> list[int]:
    """Nodes the policy is asked about in one step: the localisation window n_c+1 .. n_c+n_t
    and the node after it (the next subgoal if the robot localises to the window's end),
    clipped to the goal."""
    return list(range(n_c + 1, min(n_c + n_t + 1, n_last) + 1))


def localise(n_c: int, endpoints: dict, n_t: int, d_l: float, theta_l: float) -> int:
    """The new current node: the farthest n_g in n_c+1 .. n_c+n_t whose predicted end point
    ``endpoints[n_g] = (x, y, θ)`` (robot frame, m, rad) is within d_l and θ_l; else n_c."""
    new = n_c
    for n_g in range(n_c + 1, n_c + n_t + 1):
        if n_g not in endpoints:
            break
        x, y, th = (float(v) for v in endpoints[n_g])
        if math.hypot(x, y) < d_l and abs(th) < theta_l:
            new = n_g
    return new


def safety(v1: float, w1: float, t1: float | None, threshold: float, w_limit: float,
           pivot_min: float, backoff: float = 0.0, backoff_trav: float = 0.1) -> tuple[float, float, bool]:
    """(v, ω, pivoted): (v_1, ω_1) if t_1 > threshold (or no t_1), else a pivot turn at ω_1 (at
    least pivot_min · ω_l).  Beyond the paper, with ``backoff`` > 0: while t_1 <= ``backoff_trav``
    (the policy judges the robot in contact) the pivot also reverses at ``backoff`` m/s, one
    step at a time, so that a robot pressed against an obstacle gets room to turn."""
    if t1 is None or t1 > threshold:
        return float(v1), float(w1), False
    w_min = pivot_min * w_limit
    w = float(w1) if abs(w1) >= w_min else math.copysign(w_min, w1 if w1 != 0 else 1.0)
    v = -float(backoff) if backoff > 0 and t1 <= backoff_trav else 0.0
    return v, w, True


def nav_step(n_c: int, n_last: int, outputs: dict, nodes: list[int], settings: NavSettings,
             w_limit: float) -> tuple[float, float, dict]:
    """One step of Algorithm 1 on the policy's outputs for ``nodes`` (row k of ``outputs['vel']``
    (K, N_s, 2), ``['waypoints']`` (K, N_s, 3), ``['trav']`` (K, N_s) or None is goal node
    nodes[k]).  Returns v, ω and info {n_c, subgoal, t1, pivot, done, localised}."""
    ends = {n: outputs["waypoints"][k][-1] for k, n in enumerate(nodes)}
    new = localise(n_c, ends, settings.n_t, settings.d_l, settings.theta_l)
    info = {"n_c": new, "localised": new != n_c, "subgoal": min(new + 1, n_last), "t1": None, "pivot": False,
            "done": new >= n_last}
    if info["done"]:
        return 0.0, 0.0, info
    k = nodes.index(new + 1)
    v1, w1 = (float(x) for x in outputs["vel"][k][0])
    trav = outputs.get("trav")
    t1 = None if trav is None else float(trav[k][0])
    v, w, piv = safety(v1, w1, t1, settings.trav_threshold, w_limit, settings.pivot_min,
                       settings.backoff, settings.backoff_trav)
    info.update(t1=t1, pivot=piv, v1=v1, w1=w1)
    return v, w, info


class Navigator:
    """``Navigator(policy, topomap, cond, settings).step(image) -> (v, ω, info)``.

    ``policy``: see the module docstring; ``topomap``: a :class:`exaug.navigation.topomap.TopoMap`
    (only its images are used); ``cond``: :class:`Conditioning`.  Wrap it in any robot loop:
    call :meth:`step` with each new camera image and send (v, ω) until ``info["done"]``.
    """

    def __init__(self, policy, topomap, cond: Conditioning, settings: NavSettings | None = None):
        self.policy = policy
        self.cond = cond
        self.settings = settings or NavSettings()
        self.goals = [policy.prepare(img) for img in topomap.images]
        self.n_last = len(self.goals) - 1
        self.reset()

    def reset(self) -> None:
        self.n_c = 0

    @property
    def done(self) -> bool:
        return self.n_c >= self.n_last

    def step(self, image: np.ndarray) -> tuple[float, float, dict]:
        if self.done:
            return 0.0, 0.0, {"n_c": self.n_c, "subgoal": self.n_last, "done": True, "localised": False,
                              "t1": None, "pivot": False}
        nodes = candidate_nodes(self.n_c, self.n_last, self.settings.n_t)
        out = self.policy.predict(self.policy.prepare(image), [self.goals[n] for n in nodes], self.cond)
        v, w, info = nav_step(self.n_c, self.n_last, out, nodes, self.settings, self.cond.w_limit)
        self.n_c = info["n_c"]
        return v, w, info

    def describe(self) -> dict:
        return {"settings": asdict(self.settings), "conditioning": asdict(self.cond)}


def integrate(vel: np.ndarray, dt: float) -> np.ndarray:
    """numpy twin of :func:`exaug.trainer.geometry.integrate_unicycle`: (..., N, 2) -> (..., N, 3)."""
    vel = np.asarray(vel, np.float64)
    dyaw = vel[..., 1] * dt
    yaw = np.cumsum(dyaw, axis=-1)
    mid = yaw - 0.5 * dyaw
    step = vel[..., 0] * dt * np.sinc(dyaw / (2 * np.pi))
    return np.stack([np.cumsum(step * np.cos(mid), -1), np.cumsum(step * np.sin(mid), -1), yaw], -1)
