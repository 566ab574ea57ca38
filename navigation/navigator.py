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
   That is ``localisation: paper``.  ``localisation: confirmed`` (beyond the paper) advances
   to n_c+1 as soon as it passes, but to a farther node only once that node has passed on
   ``confirm_steps`` consecutive steps: a policy trained on goals 1..N_p frames ahead also
   "finds" nodes 1.4-3.3 m away within d_l on 13-27 % of steps (issue 22), and one such
   false fire under the paper's rule hands it a subgoal several metres away that it never
   saw in training.  ``localisation: next`` (beyond the paper) tests only n_c+1: the robot
   never skips a node, and a node it passes without the rule firing holds it back.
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
``prepare(image)`` (see :mod:`exaug.navigation.trained_policy`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

#: Localisation rules (module docstring, step 1).
LOCALISATIONS = ("paper", "confirmed", "next")


@dataclass(frozen=True)
class NavSettings:
    """Algorithm 1's constants and the choices beyond it.

    ``localisation``: "paper" (the farthest passing node of the window), "confirmed" (one
    node per step, farther only after ``confirm_steps`` consecutive passes) or "next" (only
    n_c+1 is tested).  ``input_mask``:
    multiply the current and subgoal images by the policy's training coverage mask (its
    ``prepare``; the authors' inference node does the same with a fixed lens mask)."""

    n_t: int = 5
    d_l: float = 0.4  # m
    theta_l: float = 0.2  # rad
    trav_threshold: float = 0.5
    pivot_min: float = 0.25  # fraction of ω_l
    # beyond the paper: reverse at this speed (m/s; 0 = off, the paper's pivot only) while t_1 is at
    # or below backoff_trav, the policy's "in contact" (see safety)
    backoff: float = 0.0
    backoff_trav: float = 0.1
    # beyond the paper: the safety module reads the least traversability of the first safety_steps
    # waypoints (1 = the paper's t_1).  In training the current pose is always free, so t_1 (the
    # first step, 0-0.25 m ahead) is almost never 0 and the head learns t_1 ~ 1 whatever it sees.
    safety_steps: int = 1
    localisation: str = "confirmed"
    confirm_steps: int = 2
    input_mask: bool = True

    def __post_init__(self):
        if self.localisation not in LOCALISATIONS:
            raise ValueError(f"NavSettings.localisation: expected one of {', '.join(LOCALISATIONS)}, "
                             f"got {self.localisation!r}")
        if int(self.confirm_steps) < 1:
            raise ValueError(f"NavSettings.confirm_steps: expected an integer >= 1, got {self.confirm_steps!r}")
        if int(self.safety_steps) < 1:
            raise ValueError(f"NavSettings.safety_steps: expected an integer >= 1, got {self.safety_steps!r}")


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


def training_conditioning(trained: dict, robot: dict, radius=None, radius_trav=None, w_limit=None,
                          cond_mode: str = "scales") -> Conditioning:
    """The robot's :class:`Conditioning` with v_max and dt taken so the policy's inputs are ones
    it was trained on.  ``trained``: the run's record (trainer.dataset.conditioning_range:
    per store v_max [m/s], dt [s], reach = v_max·dt·N_s [m]); ``robot``: its radius, v_max,
    w_max.

    The store whose v_max is nearest the robot's (in ratio) sets the operating point.  With
    the policy's ``scales`` conditioning (trainer/policy.py) only the reach and ω_l·dt·N_s
    reach its network, so the robot keeps its own v_max (the commands stay within its limit)
    and dt = reach / (v_max·N_s) puts the reach on that store's value; with ``raw`` the store's
    own v_max and dt are fed."""
    stores = [s for s in trained.get("stores") or [] if s.get("weight", 1.0) > 0]
    if not stores:
        raise ValueError("training_conditioning: the run records no training stores (conditioning.stores)")
    v_r = float(robot["v_max"])
    s = min(stores, key=lambda s: abs(math.log(float(s["v_max"]) / max(v_r, 1e-6))))
    n_s = int(trained["n_steps"])
    if cond_mode == "raw":
        v, dt = float(s["v_max"]), float(s["dt"])
    else:
        v, dt = v_r, float(s["reach"]) / (v_r * n_s)
    return Conditioning.of_robot(dict(robot, v_max=v), dt, radius, radius_trav, w_limit)


def conditioning_warnings(cond: Conditioning, trained: dict | None, cond_mode: str = "scales") -> list[str]:
    """One message per policy input ``cond`` drives outside the range the run was trained on
    (``trained`` as in :func:`training_conditioning`; None: nothing recorded, no check)."""
    if not trained or not trained.get("stores"):
        return []
    n_s = int(trained["n_steps"])
    stores = [s for s in trained["stores"] if s.get("weight", 1.0) > 0] or trained["stores"]
    w_lo, w_hi = (float(x) for x in trained["w_limit"])
    checks: list[tuple[Any, ...]] = [("r_s (radius)", cond.radius, *trained["radius"], "m"),
              ("r_s' (radius_trav)", cond.radius_trav, *trained["radius"], "m"),
              ("ω_l (w_limit)", cond.w_limit, w_lo, w_hi, "rad/s")]
    if cond_mode == "raw":
        checks += [("v_max", cond.v_max, min(s["v_max"] for s in stores), max(s["v_max"] for s in stores), "m/s"),
                   ("dt", cond.dt, min(s["dt"] for s in stores), max(s["dt"] for s in stores), "s")]
    else:
        checks += [("the reach input v_max·dt·N_s", cond.v_max * cond.dt * n_s, min(s["reach"] for s in stores),
                    max(s["reach"] for s in stores), "m"),
                   ("the turn input ω_l·dt·N_s", cond.w_limit * cond.dt * n_s,
                    min(w_lo * s["dt"] * n_s for s in stores), max(w_hi * s["dt"] * n_s for s in stores), "rad")]
    tol = 1e-6
    return [f"{name} = {x:.3g} {unit} is outside the policy's training range [{lo:.3g}, {hi:.3g}] {unit}"
            for name, x, lo, hi, unit in checks if not (lo - tol <= float(x) <= hi + tol)]


def candidate_nodes(n_c: int, n_last: int, n_t: int) -> list[int]:
    """Nodes the policy is asked about in one step: the localisation window n_c+1 .. n_c+n_t
    and the node after it (the next subgoal if the robot localises to the window's end),
    clipped to the goal."""
    return list(range(n_c + 1, min(n_c + n_t + 1, n_last) + 1))


def passing(n_c: int, endpoints: dict, n_t: int, d_l: float, theta_l: float) -> list[int]:
    """The nodes n_g in n_c+1 .. n_c+n_t whose predicted end point ``endpoints[n_g] = (x, y, θ)``
    (robot frame, m, rad) is within d_l and θ_l, ascending."""
    out = []
    for n_g in range(n_c + 1, n_c + n_t + 1):
        if n_g not in endpoints:
            break
        x, y, th = (float(v) for v in endpoints[n_g])
        if math.hypot(x, y) < d_l and abs(th) < theta_l:
            out.append(n_g)
    return out


def localise(n_c: int, endpoints: dict, n_t: int, d_l: float, theta_l: float) -> int:
    """The paper's rule: the farthest passing node (:func:`passing`) of the window; else n_c."""
    p = passing(n_c, endpoints, n_t, d_l, theta_l)
    return p[-1] if p else n_c


def localise_confirmed(n_c: int, endpoints: dict, n_t: int, d_l: float, theta_l: float, streak: dict,
                       confirm_steps: int = 2) -> tuple[int, dict]:
    """The "confirmed" rule: n_c+1 as soon as it passes; a farther node only once it has passed
    on ``confirm_steps`` consecutive steps.  ``streak``: {node: consecutive passes so far} of
    the previous step (absolute node indices; {} at the start).  Returns (new n_c, streak of
    this step); confirm_steps = 1 is the paper's rule."""
    p = passing(n_c, endpoints, n_t, d_l, theta_l)
    now = {n: int(streak.get(n, 0)) + 1 for n in p}
    new = n_c
    for n in p:
        if n == n_c + 1 or now[n] >= confirm_steps:
            new = n
    # counts are kept only beyond the new node: a node the robot has localised past is done
    return new, {n: k for n, k in now.items() if n > new}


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
             w_limit: float, streak: dict | None = None) -> tuple[float, float, dict]:
    """One step of Algorithm 1 on the policy's outputs for ``nodes`` (row k of ``outputs['vel']``
    (K, N_s, 2), ``['waypoints']`` (K, N_s, 3), ``['trav']`` (K, N_s) or None is goal node
    nodes[k]).  ``streak``: the "confirmed" rule's state from the previous step.  Returns v, ω
    and info {n_c, subgoal, t1, pivot, done, localised, streak}."""
    ends = {n: outputs["waypoints"][k][-1] for k, n in enumerate(nodes)}
    if settings.localisation == "paper":
        new, streak = localise(n_c, ends, settings.n_t, settings.d_l, settings.theta_l), {}
    elif settings.localisation == "next":
        new, streak = localise(n_c, ends, 1, settings.d_l, settings.theta_l), {}
    else:
        new, streak = localise_confirmed(n_c, ends, settings.n_t, settings.d_l, settings.theta_l, streak or {},
                                         settings.confirm_steps)
    info: dict[str, Any] = {"n_c": new, "localised": new != n_c, "subgoal": min(new + 1, n_last), "t1": None, "pivot": False,
            "done": new >= n_last, "streak": streak}
    if info["done"]:
        return 0.0, 0.0, info
    k = nodes.index(new + 1)
    v1, w1 = (float(x) for x in outputs["vel"][k][0])
    trav = outputs.get("trav")
    # the paper's t_1; with safety_steps h > 1 (beyond the paper) the least of t_1..t_h
    t1 = None if trav is None else float(min(trav[k][:settings.safety_steps]))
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
        self.streak: dict = {}  # the "confirmed" localisation's consecutive passes per node

    @property
    def done(self) -> bool:
        return self.n_c >= self.n_last

    def step(self, image: np.ndarray) -> tuple[float, float, dict]:
        if self.done:
            return 0.0, 0.0, {"n_c": self.n_c, "subgoal": self.n_last, "done": True, "localised": False,
                              "t1": None, "pivot": False}
        # "next" tests n_c+1 only: the policy is asked about it and the node after it
        window = 1 if self.settings.localisation == "next" else self.settings.n_t
        nodes = candidate_nodes(self.n_c, self.n_last, window)
        out = self.policy.predict(self.policy.prepare(image), [self.goals[n] for n in nodes], self.cond)
        v, w, info = nav_step(self.n_c, self.n_last, out, nodes, self.settings, self.cond.w_limit, self.streak)
        self.n_c = info["n_c"]
        self.streak = info.pop("streak")
        return v, w, info

    def describe(self) -> dict:
        return {"settings": asdict(self.settings), "conditioning": asdict(self.cond)}
