"""The offline metrics of one method on an evaluation set: PGA, PCF, PTA, J and J-dagger.

Definitions (see :mod:`exaug.trainer.evaluate` for the whole evaluation and its config):

* **PGA**: fraction of samples whose last waypoint lies within ``max(pga_abs, pga_rel * |p_gt|)``
  (horizontal distance, m) of the goal position p_gt.  Yaw is not judged.
* **PCF**: fraction of samples whose robot cylinder (radius r_s, the shard's body height band
  above the ground) is clear of the scene at every check point (:func:`check_points`): the
  true world (:class:`~exaug.trainer.scene.TruthScenes`) where every sample's shard has one,
  else I_c's estimated J_geo cloud.
* **PTA**: fraction of (sample, waypoint) entries where ``t_i > 0.5`` equals t_gt_i (from I_c's
  cloud, as in training); ``pta_true`` against the true world.
* **J**, **J_dagger**: the objective with the paper's weights, means over samples.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from exaug.trainer.dataset import ShardDataset, ShardSource, collate
from exaug.trainer.geometry import integrate_unicycle
from exaug.trainer.loading import load_policy
from exaug.trainer.objective import cylinder_mask, objective
from exaug.trainer.policy import random_policy
from exaug.trainer.scene import TruthScenes
from exaug.trainer.stats import interval, paired_difference, unpaired_difference

#: Margin [m] added to the farthest reach of a policy (v_max dt N_s + r_s) when the true
#: scene around I_c is gathered: a point just outside that circle can never be inside the cylinder.
REACH_MARGIN = 0.1
#: N_s of the Random baseline (the trained policies' own N_s is in their checkpoints).
RANDOM_N_STEPS = 8
#: A traversability prediction or target above this counts as "traversable".
TRAV_THRESHOLD = 0.5


def check_points(out: dict) -> torch.Tensor:
    """(B, 2 N_s, 3) poses where collisions are checked: each command's mid-arc pose and its end."""
    vel, dt = out["vel"], out["dt"]
    half = torch.repeat_interleave(vel, 2, dim=1)
    return integrate_unicycle(half, dt * 0.5)


def pad_clouds(clouds: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """Ragged (P_i, 3) float32 clouds as points (B, P, 3) and valid (B, P), P >= 1 (False on padding)."""
    P = max(max(len(c) for c in clouds), 1)
    pts = torch.zeros(len(clouds), P, 3)
    valid = torch.zeros(len(clouds), P, dtype=torch.bool)
    for i, c in enumerate(clouds):
        pts[i, :len(c)] = torch.from_numpy(c)
        valid[i, :len(c)] = True
    return pts, valid


def eval_dataset(cfg: dict, image_size, n_steps: int) -> ShardDataset:
    """The seeded evaluation pairs of ``cfg`` (its shards, split, samples) for the evaluation robot:
    r_s = r_s' = robot radius, w_l = robot w_max."""
    return ShardDataset([ShardSource.coerce(s) for s in cfg["shards"]], n_steps=n_steps, length=cfg["samples"],
                        seed=cfg["seed"], split=cfg["split"], holdout=cfg["holdout"], image_size=image_size,
                        radius=cfg["robot"]["radius"], w_limit=cfg["robot"]["w_max"])


def eval_batches(cfg: dict, image_size, n_steps: int, truth: TruthScenes | None, cache: dict | None = None):
    """The evaluation set as collated batches, each with its true-scene points (``truth_points``
    (B, P, 3), ``truth_valid`` (B, P)) when every sample's shard has truth.  The set depends on
    the image size and N_s only, so methods that share them share one read (``cache``)."""
    key = (tuple(image_size) if image_size else None, int(n_steps))
    if cache is not None and key in cache:
        return cache[key]
    ds = eval_dataset(cfg, image_size, n_steps)
    loader = DataLoader(ds, batch_size=cfg["batch_size"], shuffle=False, collate_fn=collate,
                        num_workers=cfg["workers"])
    batches = []
    for batch in loader:
        if truth is not None:
            s_idx, f_idx = batch["source"].tolist(), batch["frame_c"].tolist()
            if all(truth.available(s) for s in s_idx):
                # Farthest any policy can get: v_max * dt * N_s, plus the radius and a margin.
                reach = (batch["v_max"] * batch["dt"] * n_steps + batch["radius"] + REACH_MARGIN).tolist()
                tp, tv = pad_clouds([truth.points(s, f, rr) for s, f, rr in zip(s_idx, f_idx, reach)])
                batch["truth_points"], batch["truth_valid"] = tp, tv
        batches.append(batch)
    res = (len(ds), batches)
    if cache is not None:
        cache[key] = res
    return res


def evaluate_method(cfg: dict, method: dict, truth: TruthScenes | None, cache: dict | None = None,
                    extra=None) -> dict:
    """Metrics of one method ({label, run} or {label, kind: random}) on the evaluation set.

    ``cache``: a dict shared by the methods of one evaluation (see :func:`eval_batches`).
    ``extra(cfg, model, mask, image_size, n_steps, cache) -> dict``: more metrics of a trained
    method, kept under ``predictors`` (the closed-loop predictors, exaug.evaluation.predictors);
    it may keep what the methods share in ``cache`` too."""
    device = torch.device(cfg["device"])
    mask = None
    if method.get("kind") == "random":
        model, tcfg = None, {"n_steps": RANDOM_N_STEPS, "image_size": None}
    else:
        model, tcfg = load_policy(method["run"], device)
        if cfg.get("input_mask", True) and tcfg.get("input_mask") is not None:
            mask = torch.from_numpy(np.asarray(tcfg["input_mask"], np.uint8)).to(device)  # (h, w)
        tcfg = {"n_steps": model.n_steps, "image_size": tcfg.get("image_size")}
    n_samples, batches = eval_batches(cfg, tcfg["image_size"], tcfg["n_steps"], truth, cache)
    w = cfg["weights"]
    acc = {k: [] for k in ("arrive", "err", "free", "free_cloud", "pta", "pta_true", "j", "j_dagger", "pose", "geo",
                           "diff", "trav", "source")}
    k_batch = 0
    for batch in batches:
        with torch.inference_mode():
            if model is None:
                out = random_policy(batch, tcfg["n_steps"], seed=cfg["seed"] + k_batch)
            else:
                b = {k: v.to(device) for k, v in batch.items()}
                if mask is not None:  # (B, 3, h, w) uint8 times the (h, w) training coverage
                    b["image_c"], b["image_g"] = b["image_c"] * mask, b["image_g"] * mask
                out = model(b["image_c"], b["image_g"], b["radius"], b["w_limit"], b["v_max"], b["dt"])
                out = {k: (v.cpu() if v is not None else None) for k, v in out.items()}
            k_batch += 1
            terms = objective(out, batch, w["w_g"], w["w_d"], w["w_t"], reduction="none")
        goal = batch["goal_pose"]
        err = torch.linalg.norm(out["waypoints"][:, -1, :2] - goal[:, :2], dim=1)
        thr = torch.clamp(cfg["pga_rel"] * torch.linalg.norm(goal[:, :2], dim=1), min=cfg["pga_abs"])
        acc["arrive"].append((err <= thr).float())
        acc["err"].append(err)
        acc["source"].append(batch["source"])
        cp = check_points({"vel": out["vel"], "dt": batch["dt"]})
        r = batch["radius"]
        m_cloud, _ = cylinder_mask(cp, batch["cloud_points"], batch["cloud_valid"], r, batch["band"])
        free_cloud = ~m_cloud.any(dim=(1, 2))
        acc["free_cloud"].append(free_cloud.float())
        free, trav_true = free_cloud.clone(), None
        if "truth_points" in batch:
            m_true, _ = cylinder_mask(cp, batch["truth_points"], batch["truth_valid"], r, batch["band"])
            free = ~m_true.any(dim=(1, 2))
            trav_true = (~m_true[:, 1::2].any(dim=2)).float()  # at the waypoints (odd check points)
        acc["free"].append(free.float())
        if out.get("trav") is not None:
            pred = out["trav"] > TRAV_THRESHOLD
            acc["pta"].append((pred == (terms["trav_gt"] > TRAV_THRESHOLD)).float().flatten())
            if trav_true is not None:
                acc["pta_true"].append((pred == (trav_true > TRAV_THRESHOLD)).float().flatten())
            acc["trav"].append(terms["trav"])
            acc["j"].append(terms["total"])
        for k in ("j_dagger", "pose", "geo", "diff"):
            acc[k].append(terms[k])
    cat = {k: torch.cat(v) if v else None for k, v in acc.items()}

    def mean(k):
        return float(cat[k].mean()) if cat[k] is not None and len(cat[k]) else None

    # Per evaluation shard (dataset): where a method wins or loses.
    names = [Path(x["path"]).stem for x in cfg["shards"]]
    by_ds = {}
    for i, name in enumerate(names):
        sel = cat["source"] == i
        if sel.any():
            by_ds[name] = {"samples": int(sel.sum()), "pga": float(cat["arrive"][sel].mean()),
                           "pcf": float(cat["free"][sel].mean()), "goal_error_m": float(cat["err"][sel].mean())}
    # Per-sample scores for the intervals (trainer/stats.py); PTA per sample is its waypoints' mean.
    per_sample = {"pga": cat["arrive"].numpy(), "pcf": cat["free"].numpy(), "j_dagger": cat["j_dagger"].numpy()}
    if cat["pta"] is not None:
        per_sample["pta"] = cat["pta"].reshape(n_samples, -1).mean(1).numpy()
    if cat["j"] is not None:
        per_sample["j"] = cat["j"].numpy()
    res = {"label": method["label"], "run": method.get("run"), "samples": n_samples, "by_dataset": by_ds,
           "pga": mean("arrive"), "pcf": mean("free"), "pta": mean("pta"), "pta_true": mean("pta_true"),
           "j": mean("j"), "j_dagger": mean("j_dagger"), "pcf_cloud": mean("free_cloud"),
           "goal_error_m": mean("err"), "terms": {k: mean(k) for k in ("pose", "geo", "diff", "trav")},
           "pcf_source": "mesh" if truth is not None and all(truth.available(i) for i in range(len(cfg["shards"])))
           else "cloud", "per_sample": per_sample}
    if model is not None and extra is not None and cfg.get("predictors", True):
        res["predictors"] = extra(cfg, model, mask, tcfg["image_size"], tcfg["n_steps"], cache)
    return res


#: The metrics a table gives an interval (scores per sample: see :func:`evaluate_method`).
INTERVAL_METRICS = ("pga", "pcf", "pta", "j", "j_dagger")


def evaluate_seeds(cfg: dict, method: dict, truth: TruthScenes | None, cache: dict | None = None,
                   extra=None) -> tuple[dict, dict]:
    """A method trained with several seeds ({label, runs: [run, ...]}; {label, run} or {label, kind}
    is one): (row, scores).  The row's metrics are means over every seed's samples (each seed is
    scored on the same evaluation samples), ``ci`` their 95 % two-level bootstrap intervals
    (over seeds and samples, :func:`exaug.trainer.stats.interval`), ``per_seed`` each seed's row.
    ``scores``: metric -> one per-sample array per seed (for paired differences; not serialised)."""
    runs = method.get("runs") or ([method["run"]] if method.get("run") else [None])
    rows = []
    for run in runs:
        m = dict(method, run=run) if run else dict(method)
        m.pop("runs", None)
        rows.append(evaluate_method(cfg, m, truth, cache=cache, extra=extra))
    scores = {k: [r["per_sample"][k] for r in rows] for k in INTERVAL_METRICS if k in rows[0]["per_sample"]}
    row = dict(rows[0])
    row.pop("per_sample")
    row["runs"] = [r["run"] for r in rows]
    row["seeds"] = len(rows)
    for k in ("pga", "pcf", "pta", "pta_true", "j", "j_dagger", "pcf_cloud", "goal_error_m"):
        vals = [r[k] for r in rows if r[k] is not None]
        row[k] = float(sum(vals) / len(vals)) if vals else None
    row["terms"] = {t: (float(sum(r["terms"][t] for r in rows) / len(rows)) if rows[0]["terms"][t] is not None
                        else None) for t in rows[0]["terms"]}
    row["ci"] = {k: {kk: iv[kk] for kk in ("lo", "hi")} for k, v in scores.items() for iv in [interval(v)]}
    if rows[0].get("predictors"):  # means over seeds (None where a seed has none)
        row["predictors"] = {k: (float(np.mean(v)) if (v := [r["predictors"][k] for r in rows
                                                               if isinstance(r["predictors"].get(k), (int, float))])
                                 else rows[0]["predictors"][k]) for k in rows[0]["predictors"]}
    if len(rows) > 1:
        row["per_seed"] = [{k: r[k] for k in ("run", "pga", "pcf", "pta", "j", "j_dagger")} for r in rows]
        row["by_dataset"] = {ds: {k: float(sum(r["by_dataset"][ds][k] for r in rows) / len(rows))
                                  for k in rows[0]["by_dataset"][ds]} for ds in rows[0]["by_dataset"]}
    return row, scores


def significance(rows: list[dict], scores: list[dict], reference: str = "ExAug (full)",
                 metrics=("pga", "pcf", "j_dagger")) -> list[dict]:
    """Paired differences ``reference`` minus every other row, per metric: mean, 95 % interval and
    whether it excludes 0 (:func:`exaug.trainer.stats.paired_difference`).  Every method is scored
    on the same evaluation samples; seed k of one method is paired with seed k of the other, and a
    method without training seeds (Random) is tiled across the reference's seeds, and two methods
    of different seed counts are compared unpaired (:func:`~exaug.trainer.stats.unpaired_difference`)."""
    ref = next((i for i, r in enumerate(rows) if r["label"] == reference), None)
    if ref is None:
        return []
    out = []
    for i, r in enumerate(rows):
        if i == ref:
            continue
        for k in metrics:
            a, b = scores[ref].get(k), scores[i].get(k)
            if a is None or b is None:
                continue
            if len(b) == 1 and len(a) > 1 and not any(r.get("runs") or []):
                b = b * len(a)  # an untrained baseline (Random) has no seed variance to pair
            paired = len(a) == len(b)
            d = paired_difference(a, b) if paired else unpaired_difference(a, b)
            out.append({"reference": reference, "other": r["label"], "metric": k, "diff": d["mean"],
                        "lo": d["lo"], "hi": d["hi"], "significant": d["significant"], "seeds": d["seeds"],
                        "paired": paired})
    return out
