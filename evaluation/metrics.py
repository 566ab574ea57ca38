"""Per-trial metrics of a closed-loop run (pure functions of the driven trajectory).

* **GA** (goal arrival): the trial ended with the robot's centre within ``goal_radius`` m of
  the goal node's recorded position.
* **CF** (collision free): no collision event during the trial (an event is a blocked motion
  that starts a contact, :mod:`exaug.sim.simulator`; pushing on against the same obstacle
  is one event).  ``collisions`` counts the events.
* **TC** (task completion): the fraction of the route's subgoals (nodes 1 .. N, the goal
  included) the robot's centre came within ``goal_radius`` m of, in any order, before the
  trial ended.
* **SPL** (success weighted by path length, Anderson et al. 2018): GA · L_ref / max(L_ref, L),
  L the driven path length and L_ref the recorded (teleoperated) route's length plus the
  distance from the trial's start to the map's start.
* time (s), path length (m), the final distance to the goal (m) and why the trial ended.
* **Traversability tracking** (:func:`trav_tracking`): how often the policy's t_1 says
  "blocked" (<= the safety threshold) on steps the body is in contact or within 0.1 m of it,
  and "free" on the other steps: whether the safety module can fire where it should.
"""

from __future__ import annotations

import numpy as np


def path_length(xy: np.ndarray) -> float:
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0


def _seg_point_dist(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distance from point p (2,) to each segment a[i] -> b[i] (n, 2)."""
    d = b - a
    L2 = (d ** 2).sum(1)
    t = np.where(L2 > 0, ((p - a) * d).sum(1) / np.where(L2 > 0, L2, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(a + t[:, None] * d - p, axis=1)


def trial_metrics(xy: np.ndarray, time: np.ndarray, collisions: int, node_xy: np.ndarray, goal_radius: float,
                  ref_length: float, end_reason: str) -> dict:
    """``xy`` (T, 2) the driven centre positions (T >= 1, the start first), ``time`` (T,) s,
    ``node_xy`` (K, 2) the map's node positions (node 0 the start, the last the goal)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    node_xy = np.asarray(node_xy, np.float64).reshape(-1, 2)
    L = path_length(xy)
    final = float(np.linalg.norm(xy[-1] - node_xy[-1]))
    ga = final < goal_radius
    # the closest the driven polyline came to each subgoal (segments, so a fast pass counts)
    a, b = (xy[:-1], xy[1:]) if len(xy) > 1 else (xy, xy)
    passed = [float(_seg_point_dist(a, b, p).min()) < goal_radius for p in node_xy[1:]]
    tc = float(np.mean(passed)) if passed else 1.0
    spl = float(ga) * ref_length / max(ref_length, L) if ref_length > 0 else float(ga)
    return {"GA": bool(ga), "CF": int(collisions) == 0, "TC": tc, "SPL": spl, "collisions": int(collisions),
            "time_s": float(time[-1] - time[0]), "path_length_m": L, "final_distance_m": final,
            "subgoals_passed": int(sum(passed)), "subgoals": len(passed), "end": end_reason}


def summarise(rows: list[dict]) -> dict:
    """Means over trials: GA, CF, TC, SPL as rates, time and path length in their units."""
    if not rows:
        return {"trials": 0}
    m = {k: float(np.mean([float(r[k]) for r in rows])) for k in ("GA", "CF", "TC", "SPL", "time_s", "path_length_m")}
    m["collisions"] = int(sum(int(r["collisions"]) for r in rows))
    m["trials"] = len(rows)
    return m


#: A step is "near contact" when the body's clearance is at most this much beyond its radius (m).
NEAR_CONTACT_M = 0.1


def trav_tracking(t1: list, clearance: list, radius: float, threshold: float = 0.5,
                  near_m: float = NEAR_CONTACT_M) -> dict:
    """Per-trial counts from the step log: ``t1`` (T,) the policy's first traversability (None:
    no head or no prediction that step), ``clearance`` (T,) the distance (m) from the robot's
    centre to the nearest obstacle in its body band (None: beyond the query's reach, free).
    Returns {near_steps, near_fired (t_1 <= threshold), free_steps, free_clear (t_1 > threshold)};
    steps without a t_1 are not counted."""
    out = {"near_steps": 0, "near_fired": 0, "free_steps": 0, "free_clear": 0}
    for t, c in zip(t1, clearance):
        if t is None:
            continue
        if c is not None and c <= radius + near_m:
            out["near_steps"] += 1
            out["near_fired"] += int(t <= threshold)
        else:
            out["free_steps"] += 1
            out["free_clear"] += int(t > threshold)
    return out


def trav_rates(rows: list[dict]) -> dict:
    """Pooled over trials (rows with :func:`trav_tracking`'s counts): ``t1_fires_near`` the share of
    near-contact steps where t_1 said blocked, ``t1_clear_free`` the share of free steps where it
    said free (None where no step counted), and the step counts."""
    tot = {k: sum(int(r.get(k) or 0) for r in rows) for k in ("near_steps", "near_fired", "free_steps", "free_clear")}
    return {"t1_fires_near": tot["near_fired"] / tot["near_steps"] if tot["near_steps"] else None,
            "t1_clear_free": tot["free_clear"] / tot["free_steps"] if tot["free_steps"] else None,
            "near_steps": tot["near_steps"], "free_steps": tot["free_steps"]}
