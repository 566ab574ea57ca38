"""Offline metrics that predict the closed loop (Table I[a]'s "closed-loop predictors").

PGA and PCF judge one (I_c, I_g) pair drawn 1..N_p frames apart on the recorded path.  The
navigator (:mod:`exaug.navigation.navigator`) asks the policy other questions: is a node two
or more ahead already here (it must say no), is the node I stand on here (yes), where is the
goal when I am off the path, am I touching something.  Each is measured here on the same
held-out evaluation shards, with the evaluation robot's r_s and ω_l and each store's v_max and
dt (as PGA):

* ``false_loc``: share of node pairs (i, j), i + 2 <= j <= i + N_t of one held-out episode,
  whose predicted end point towards node j's image, seen from node i's, passes the
  localisation test (|p| < d_l, |θ| < θ_l).  Nodes are the frames a topological map would keep
  (:func:`exaug.navigation.topomap.node_indices`, one every ``node_period`` s).
* ``loc_hit``: share of nodes whose own image, as I_c and I_g, passes the test (the robot on a
  node must find it).  A policy that never fires has false_loc 0 and loc_hit 0.
* ``loc_lead``: the localisation rule (``localisation``, the navigator's default "confirmed")
  run along each held-out episode as recorded (a perfect replay drive: I_c every dt),
  from node 0; the mean of (the navigator's node - the node the robot has reached, :func:`true_node`),
  and ``loc_ahead`` the share of steps with a positive lead.
* ``pga_offpath``: PGA where I_c is the frame's off-path view (the shards' ``data/offpath_image``,
  a robot offset laterally and in yaw from the recorded pose; goal relabelled into its frame):
  None where the evaluation shards hold no off-path views.
* ``t1_contact``: share of samples whose start is in contact or within ``NEAR_CONTACT_M`` of it
  (horizontal clearance of I_c's J_geo cloud in the body band minus r_s) with t_1 <= 0.5, and
  ``t1_free`` the share of the other samples with t_1 > 0.5, over the on-path and off-path
  samples; ``t1_contact_n`` how many samples were in contact.  None without a traversability head.

The offline evaluation (:mod:`exaug.trainer.evaluate`) is handed :func:`closed_loop_predictors`
by its callers (the evaluate stage, ``exaug evaluate``): the trainer imports nothing above it.
How these rank the methods against the closed loop: :class:`exaug.stages.closed_loop.PredictorRanksStage`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.data import DataLoader

from exaug.evaluation.metrics import NEAR_CONTACT_M
from exaug.navigation.navigator import NavSettings, candidate_nodes, nav_step
from exaug.navigation.topomap import node_indices
from exaug.trainer.dataset import ShardDataset, ShardSource, collate

#: The map's node period [s] (the paper's 0.5 Hz nodes; navigation.topomap).
NODE_PERIOD_S = 2.0
#: A traversability prediction above this counts as "traversable" (Algorithm 1's p^1 > 0.5).
TRAV_THRESHOLD = 0.5
#: Upper bounds on the work per method (node pairs, replay steps): the figures are shares.
MAX_PAIRS = 256
MAX_REPLAY_STEPS = 240

#: The predictors' keys, in the table's order, and whether a higher value is better.
PREDICTORS = (("pga_offpath", True), ("false_loc", False), ("loc_hit", True), ("loc_lead", False),
              ("t1_contact", True))


def _forward(model, mask, image_c: torch.Tensor, image_g: torch.Tensor, radius: float, w_limit: float,
             v_max: float, dt: float) -> dict:
    """The policy on (K, 3, h, w) uint8 pairs under one conditioning; numpy outputs."""
    K = len(image_c)
    if mask is not None:
        image_c, image_g = image_c * mask, image_g * mask

    def full(x):
        return torch.full((K,), float(x), dtype=torch.float32)

    with torch.inference_mode():
        out = model(image_c, image_g, full(radius), full(w_limit), full(v_max), full(dt))
    trav = out.get("trav") if out.get("trav") is not None else out.get("safety_trav")
    return {"vel": out["vel"].numpy().astype(np.float64), "waypoints": out["waypoints"].numpy().astype(np.float64),
            "trav": None if trav is None else trav.numpy().astype(np.float64)}


def _image(ds: ShardDataset, s: int, frame: int) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(ds._image(s, frame).transpose(2, 0, 1)))


def _episodes(ds: ShardDataset):
    """(store, first frame, end frame, node frames) of every held-out episode with two nodes or more."""
    for s, ix in enumerate(ds.index):
        for a, b in ix.ranges:
            if b - a >= 2:
                nodes = a + node_indices(ix.time[a:b], NODE_PERIOD_S)
                if len(nodes) >= 2:
                    yield s, a, b, nodes


def true_node(pose: np.ndarray, nodes: np.ndarray, f: int, d_l: float) -> int:
    """The node a robot at frame ``f`` of a recorded drive has reached: the last node it has
    passed, or a later one it is already within ``d_l`` of (horizontal distance between ``pose``
    rows [x, y, yaw]) — where a policy that knew the true poses would localise."""
    k = int(np.searchsorted(nodes, f, side="right")) - 1
    here = pose[f, :2]
    for j in range(k + 1, len(nodes)):
        if np.linalg.norm(pose[nodes[j], :2] - here) < d_l:
            k = j
    return k


def localisation_metrics(ds: ShardDataset, model, mask, robot: dict, nav: NavSettings, seed: int) -> dict:
    """false_loc, loc_hit, loc_lead, loc_ahead (module docstring) of one policy on ``ds``'s episodes."""
    r, wl = float(robot["radius"]), float(robot["w_max"])
    eps = list(_episodes(ds))
    pairs = [(s, int(nodes[i]), int(nodes[j])) for s, _a, _b, nodes in eps
             for i in range(len(nodes)) for j in range(i + 2, min(i + nav.n_t, len(nodes) - 1) + 1)]
    hits = [(s, int(n), int(n)) for s, _a, _b, nodes in eps for n in nodes]
    rng = np.random.default_rng((seed, 0x10C))

    def share(items) -> tuple[float | None, int]:
        if len(items) > MAX_PAIRS:
            items = [items[k] for k in sorted(rng.choice(len(items), MAX_PAIRS, replace=False))]
        fired = 0
        for s in sorted({it[0] for it in items}):
            sel = [it for it in items if it[0] == s]
            ix = ds.index[s]
            for k in range(0, len(sel), 64):
                chunk = sel[k:k + 64]
                ic = torch.stack([_image(ds, s, c) for _s, c, _g in chunk])
                ig = torch.stack([_image(ds, s, g) for _s, _c, g in chunk])
                out = _forward(model, mask, ic, ig, r, wl, ix.v_max, ix.dt)
                ends = out["waypoints"][:, -1]
                fired += sum(math.hypot(e[0], e[1]) < nav.d_l and abs(e[2]) < nav.theta_l for e in ends)
        return (fired / len(items) if items else None), len(items)

    false_loc, n_pairs = share(pairs)
    loc_hit, n_hits = share(hits)
    leads: list[int] = []
    for s, a, b, nodes in eps:
        if len(leads) >= MAX_REPLAY_STEPS:
            break
        ix = ds.index[s]
        period = float(np.median(np.diff(ix.time[a:b]))) if b - a > 1 else ix.dt
        stride = max(1, int(round(ix.dt / max(period, 1e-9))))
        goals = {int(k): _image(ds, s, int(f)) for k, f in enumerate(nodes)}
        n_c, n_last = 0, len(nodes) - 1
        streak: dict[int, int] = {}
        for f in range(a, b, stride):
            if n_c >= n_last or len(leads) >= MAX_REPLAY_STEPS:
                break
            window = 1 if nav.localisation == "next" else nav.n_t
            cand = candidate_nodes(n_c, n_last, window)
            ic = _image(ds, s, f)[None].expand(len(cand), -1, -1, -1)
            out = _forward(model, mask, ic, torch.stack([goals[n] for n in cand]), r, wl, ix.v_max, ix.dt)
            _v, _w, info = nav_step(n_c, n_last, out, cand, nav, wl, streak)
            n_c, streak = info["n_c"], info["streak"]
            leads.append(n_c - true_node(ix.pose, nodes, f, nav.d_l))
    lead = np.asarray(leads, np.float64)
    return {"false_loc": false_loc, "false_loc_n": n_pairs, "loc_hit": loc_hit, "loc_hit_n": n_hits,
            "loc_lead": float(lead.mean()) if len(lead) else None,
            "loc_ahead": float((lead > 0).mean()) if len(lead) else None, "loc_steps": int(len(lead))}


def start_clearance(points: torch.Tensor, valid: torch.Tensor, band: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """(B,) horizontal clearance [m] of the robot cylinder at I_c's origin: the nearest cloud point
    in the body band ``band`` (B, 2) [lo, hi] m, minus r_s; inf where none."""
    z = points[..., 2]
    inside = valid & (z >= band[:, :1]) & (z <= band[:, 1:])
    d = torch.linalg.norm(points[..., :2], dim=-1).masked_fill(~inside, float("inf"))
    return d.min(dim=1).values - radius


def _sample_batches(cfg: dict, image_size, n_steps: int) -> tuple[bool, list[tuple[str, dict]]]:
    """(has off-path views, [(set name "on" | "off", collated batch)]) of ``cfg``'s evaluation
    samples: recorded starts, and off-path starts where every store has their views."""
    sources = [ShardSource.coerce(s) for s in cfg["shards"]]
    common = dict(n_steps=n_steps, length=cfg["samples"], seed=cfg["seed"], split=cfg["split"],
                  holdout=cfg["holdout"], image_size=image_size, radius=cfg["robot"]["radius"],
                  w_limit=cfg["robot"]["w_max"])
    on = ShardDataset(sources, **common)
    has_off = all(ix.offpath is not None and ix.has_offpath_images for ix in on.index)
    sets = [("on", on)] + ([("off", ShardDataset(sources, offpath=1.0, **common))] if has_off else [])
    batches = []
    for name, ds in sets:
        loader = DataLoader(ds, batch_size=cfg["batch_size"], shuffle=False, collate_fn=collate,
                            num_workers=cfg["workers"])
        batches += [(name, batch) for batch in loader]
    return has_off, batches


def _shared(cache: dict | None, key: tuple, make):
    """``make()``, kept in ``cache`` under ``key`` (the methods of one evaluation share it)."""
    if cache is None:
        return make()
    if key not in cache:
        cache[key] = make()
    return cache[key]


def sample_metrics(cfg: dict, model, mask, image_size, n_steps: int, cache: dict | None = None) -> dict:
    """pga_offpath, t1_contact, t1_free (module docstring) of one policy on ``cfg``'s shards;
    ``cache``: the evaluation's dict for what its methods share (the samples, per image size and N_s)."""
    key = ("predictor-samples", tuple(image_size) if image_size else None, int(n_steps))
    has_off, batches = _shared(cache, key, lambda: _sample_batches(cfg, image_size, n_steps))
    arrive, near_fire, free_clear = [], [], []
    for name, batch in batches:
        ic, ig = batch["image_c"], batch["image_g"]
        if mask is not None:
            ic, ig = ic * mask, ig * mask
        with torch.inference_mode():
            out = model(ic, ig, batch["radius"], batch["w_limit"], batch["v_max"], batch["dt"])
        if name == "off":
            goal = batch["goal_pose"]
            err = torch.linalg.norm(out["waypoints"][:, -1, :2] - goal[:, :2], dim=1)
            thr = torch.clamp(cfg["pga_rel"] * torch.linalg.norm(goal[:, :2], dim=1), min=cfg["pga_abs"])
            arrive.append((err <= thr).float())
        trav = out.get("trav") if out.get("trav") is not None else out.get("safety_trav")
        if trav is None:
            continue
        near = start_clearance(batch["cloud_points"], batch["cloud_valid"], batch["band"],
                               batch["radius"]) <= NEAR_CONTACT_M
        t1 = trav[:, 0]
        near_fire.append((t1[near] <= TRAV_THRESHOLD).float())
        free_clear.append((t1[~near] > TRAV_THRESHOLD).float())

    def mean(xs):
        x = torch.cat(xs) if xs else torch.zeros(0)
        return (float(x.mean()) if len(x) else None), int(len(x))

    pga_off, n_off = mean(arrive)
    t1c, n_near = mean(near_fire)
    t1f, n_free = mean(free_clear)
    return {"pga_offpath": pga_off if has_off else None, "offpath_n": n_off if has_off else 0,
            "t1_contact": t1c, "t1_contact_n": n_near, "t1_free": t1f, "t1_free_n": n_free}


def closed_loop_predictors(cfg: dict, model, mask, image_size, n_steps: int, cache: dict | None = None) -> dict:
    """Every predictor of the module docstring for one loaded policy (``model`` as
    :func:`exaug.trainer.loading.load_policy` gives it; ``mask`` (h, w) uint8 or None); ``cfg``
    the offline evaluation's resolved config (its shards, split, samples, robot, ``localisation``);
    ``cache``: a dict the methods of one evaluation share (its episodes' images and samples are
    read once, not once per method)."""
    nav = NavSettings(localisation=cfg.get("localisation", "confirmed"))
    key = ("predictor-episodes", tuple(image_size) if image_size else None, int(n_steps))
    ds = _shared(cache, key, lambda: ShardDataset([ShardSource.coerce(s) for s in cfg["shards"]], n_steps=n_steps,
                                                  length=1, seed=cfg["seed"], split=cfg["split"],
                                                  holdout=cfg["holdout"], image_size=image_size))
    res = localisation_metrics(ds, model, mask, cfg["robot"], nav, cfg["seed"])
    res.update(sample_metrics(cfg, model, mask, image_size, n_steps, cache))
    res["localisation"] = nav.localisation
    return res
