"""The robot-conditioning check (the paper's Fig. 6): one policy, r_s and w_l swept.

Clearance (the smallest horizontal distance from the path to an in-band point of I_c's
cloud) should grow with r_s; turning (sum_i |w_i| dt) is bounded by w_l dt N_s by
construction (the policy's w = w_l tanh(.)), and should shrink with w_l.
"""

from __future__ import annotations

from pathlib import Path

import torch

from exaug.trainer.dataset import collate
from exaug.trainer.loading import load_policy
from exaug.trainer.metrics import eval_dataset
from exaug.trainer.plots import draw_bev, save_grid, sweep_colors
from exaug.trainer.stats import interval

#: A sweep "increases" when it never drops by more than this [m or rad] from one setting to the
#: next (noise of a few samples) ...
SWEEP_TOLERANCE = 1e-3
#: ... and gains at least this overall [m or rad] from its first setting to its last.
SWEEP_MIN_GAIN = 0.01
#: A plotted sample counts the cloud points within this distance [m] of its r_s = min path: the
#: plots show the samples with the most obstacles near the path.
PLOT_NEAR = 1.0


def increases(xs: list[float]) -> bool:
    """A sweep increases: it never drops by more than SWEEP_TOLERANCE from one setting to the next
    and gains at least SWEEP_MIN_GAIN from the first to the last."""
    return bool(all(b >= a - SWEEP_TOLERANCE for a, b in zip(xs, xs[1:])) and xs[-1] - xs[0] >= SWEEP_MIN_GAIN)


def _clearance(wp: torch.Tensor, pts: torch.Tensor, band: torch.Tensor) -> torch.Tensor:
    """(B,) min over waypoints ``wp`` (B, N, 3) and in-band points (``band`` (B, P)) of ``pts``
    (B, P, 3) of the horizontal distance [m]; inf where a sample has no in-band point."""
    d = torch.cdist(wp[..., :2], pts[..., :2])
    d = torch.where(band[:, None, :], d, torch.full_like(d, float("inf")))
    return d.amin(dim=(1, 2))


def _probe(cfg: dict, c: dict, run: str):
    """One policy's sweep on the probe samples: (ds, batch, by_r, by_w) with by_r / by_w the
    policy's outputs per r_s (at w_l = the robot's) and per w_l (at r_s = the robot's)."""
    model, tcfg = load_policy(run, cfg["device"])
    ds = eval_dataset(dict(cfg, samples=int(c["samples"])), tcfg.get("image_size"), model.n_steps)
    batch = collate([ds[i] for i in range(len(ds))])
    radii, wls = [float(x) for x in c["radii"]], [float(x) for x in c["w_limits"]]
    B = len(ds)
    with torch.no_grad():
        z = model.encode(batch["image_c"], batch["image_g"])

        def run_(r, wl):
            return model.heads(z, torch.full((B,), r), torch.full((B,), wl), batch["v_max"], batch["dt"])

        by_r = [run_(r, cfg["robot"]["w_max"]) for r in radii]
        by_w = [run_(cfg["robot"]["radius"], wl) for wl in wls]
    return ds, batch, by_r, by_w


def conditioning(cfg: dict, out_dir: Path) -> dict:
    """Sweep r_s and w_l on one policy (``conditioning.run``) or on every training seed of one
    (``conditioning.runs``); measure clearance and turning; draw the Fig. 6 analogue (seed 0's).

    With several seeds the figures pool the seeds' samples, and ``clearance_gain_ci`` is the 95 %
    interval (bootstrap over seeds and contested samples) of the per-sample clearance gain from
    the smallest r_s to the largest: "clearance grows with r_s beyond the interval" is lo > 0."""
    c = cfg["conditioning"]
    runs = c.get("runs") or [c["run"]]
    radii, wls = [float(x) for x in c["radii"]], [float(x) for x in c["w_limits"]]
    seeds = []
    for run in runs:
        ds, batch, by_r, by_w = _probe(cfg, c, run)
        pts, valid = batch["cloud_points"], batch["cloud_valid"]
        # Each sample's body height band: its shard's, the band its cloud was cut to.
        lo, hi = batch["band"][:, 0:1], batch["band"][:, 1:2]
        band = (pts[..., 2] >= lo) & (pts[..., 2] <= hi) & valid
        has = band.any(dim=1)

        # Only samples where the radius can matter: with the smallest r_s the path passes within the
        # largest r_s of an obstacle (elsewhere J_geo is 0 for every r_s of the sweep, and a policy
        # that keeps its path there is right to).  Clearance over all samples is reported too.
        c_all = [_clearance(o["waypoints"], pts, band) for o in by_r]
        contested = has & (c_all[0] < max(radii))
        seeds.append({"c_all": c_all, "has": has, "contested": contested, "by_r": by_r, "by_w": by_w,
                      "ds": ds, "batch": batch, "band": band})

    def pooled(key_mask, j):
        vals = torch.cat([s["c_all"][j][s[key_mask]] for s in seeds])
        return float(vals.mean()) if len(vals) else None

    clear = [pooled("contested", j) for j in range(len(radii))]
    clear_all = [pooled("has", j) for j in range(len(radii))]
    gains = [(s["c_all"][-1] - s["c_all"][0])[s["contested"]].numpy() for s in seeds]
    gain_ci = interval(gains) if all(len(g) for g in gains) else None
    turning = [float(torch.cat([(s["by_w"][j]["vel"][..., 1].abs() * s["batch"]["dt"][:, None]).sum(1)
                                for s in seeds]).mean()) for j in range(len(wls))]
    lateral = [float(torch.cat([s["by_w"][j]["waypoints"][:, -1, 1].abs() for s in seeds]).mean())
               for j in range(len(wls))]
    res = {
        "run": runs[0], "runs": runs, "seeds": len(runs), "samples": len(seeds[0]["ds"]),
        "samples_with_cloud": int(sum(int(s["has"].sum()) for s in seeds)),
        "samples_contested": int(sum(int(s["contested"].sum()) for s in seeds)),
        "radii": radii, "clearance_m": clear, "clearance_all_m": clear_all,
        "clearance_gain_m": (clear[-1] - clear[0]) if clear[0] is not None else None,
        "clearance_gain_ci": {k: gain_ci[k] for k in ("mean", "lo", "hi")} if gain_ci else None,
        "clearance_increases_with_radius": bool(clear[0] is not None and increases(clear)),
        "clearance_gain_significant": bool(gain_ci is not None and gain_ci["lo"] > 0),
        "w_limits": wls, "turning_rad": turning, "final_lateral_m": lateral,
        "turning_decreases_with_lower_w_limit": increases(turning),
        "definitions": {
            "clearance_m": "mean over contested samples (those whose path at the smallest r_s passes within the "
                           "largest r_s of an in-band point of I_c's cloud) of the smallest horizontal distance "
                           "from any waypoint to the cloud, at w_l = the robot's w_max; clearance_all_m: the same "
                           "over every sample with in-band points; with several training seeds, pooled over "
                           "the seeds' samples",
            "clearance_gain_ci": "95 % interval of the per-sample clearance at the largest r_s minus at the "
                                 "smallest, over contested samples (bootstrap over seeds and samples)",
            "turning_rad": "mean over samples of sum_i |w_i| dt (total absolute heading change), at r_s = the "
                           "robot radius",
        },
    }
    s0 = seeds[0]
    ds, batch, by_r, by_w, band = s0["ds"], s0["batch"], s0["by_r"], s0["by_w"], s0["band"]
    pts, valid = batch["cloud_points"], batch["cloud_valid"]
    # Plots: the samples with the most cloud points close to the r_s = min path.
    near = (torch.cdist(by_r[0]["waypoints"][..., :2], pts[..., :2]) < PLOT_NEAR) & band[:, None, :]
    order = torch.argsort(near.sum(dim=(1, 2)), descending=True)[: int(c["plots"])].tolist()
    rows = []
    for i in order:
        cloud = pts[i][valid[i]].numpy()
        goal = batch["goal_pose"][i].numpy()
        b = ds.index[int(batch["source"][i])].band  # the shard's own floats, not the float32 copy
        col_r, col_w = sweep_colors(len(radii)), sweep_colors(len(wls))
        tr_r = [(o["waypoints"][i].numpy(), col_r[j], f"r_s={radii[j]:.2f} m", radii[j]) for j, o in enumerate(by_r)]
        tr_w = [(o["waypoints"][i].numpy(), col_w[j], f"w_l={wls[j]:.2f} rad/s", None) for j, o in enumerate(by_w)]
        rows.append([draw_bev(cloud, tr_r, goal, f"sample {i}: radius r_s", band=b),
                     draw_bev(cloud, tr_w, goal, f"sample {i}: angular limit w_l", band=b)])
    if rows:
        res["plot"] = str(save_grid(rows, out_dir / "conditioning.png"))
    return res
