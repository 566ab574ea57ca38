"""Depth quality against truth: the standard monocular-depth error measures.

``compute_errors`` follows the definitions used by Eigen et al. and monodepth2:
AbsRel = mean |d - d*| / d*, SqRel = mean (d - d*)^2 / d*, RMSE, RMSE log, and the
fraction of pixels with max(d/d*, d*/d) below 1.25, 1.25^2, 1.25^3.  Evaluated on
pixels with finite truth inside [min_depth, max_depth]; predictions are clipped to
the same range.  "median" scaling multiplies each frame's prediction by
median(truth)/median(prediction) (how monocular methods without scale are judged);
"metric" uses the prediction as is (what ExAug needs).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from exaug.pipeline.layout import DEPTH_DIR, episodes_path

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
METRIC_HEADERS = ("AbsRel", "SqRel", "RMSE", "RMSE log", "δ<1.25", "δ<1.25²", "δ<1.25³")

#: monodepth2's published KITTI Eigen-split figures (Godard et al. 2019, Table 1,
#: "Monodepth2 M", 640x192, median-scaled), for context only: another dataset and protocol.
MONODEPTH2_KITTI = {"abs_rel": 0.115, "sq_rel": 0.903, "rmse": 4.863, "rmse_log": 0.193,
                    "a1": 0.877, "a2": 0.959, "a3": 0.981}


def compute_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """Errors over matching 1-D arrays of valid truth and prediction (metres, > 0)."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25 ** 2)),
        "a3": float(np.mean(thresh < 1.25 ** 3)),
    }


class DepthEvaluator:
    """Accumulates per-frame errors (metric and median-scaled) and averages them over frames.

    ``add(gt, pred)`` with (H, W) or (N, H, W) arrays of z-depth in metres (NaN = no truth).
    """

    def __init__(self, min_depth: float = 0.1, max_depth: float = 80.0):
        self.min_depth, self.max_depth = min_depth, max_depth
        self.rows: dict[str, list] = {"metric": [], "median": []}
        self.ratios: list[float] = []

    def add(self, gt: np.ndarray, pred: np.ndarray) -> None:
        gt = np.asarray(gt, dtype=np.float64)
        pred = np.asarray(pred, dtype=np.float64)
        if gt.shape != pred.shape:
            raise ValueError(f"truth {gt.shape} and prediction {pred.shape} differ in shape")
        if gt.ndim == 2:
            gt, pred = gt[None], pred[None]
        for g, p in zip(gt, pred):
            m = np.isfinite(g) & (g > self.min_depth) & (g < self.max_depth) & np.isfinite(p) & (p > 0)
            if m.sum() < 10:  # a frame with (almost) no truth says nothing
                continue
            g, p = g[m], p[m]
            self.rows["metric"].append(compute_errors(g, np.clip(p, self.min_depth, self.max_depth)))
            ratio = float(np.median(g) / np.median(p))
            self.ratios.append(ratio)
            self.rows["median"].append(compute_errors(g, np.clip(p * ratio, self.min_depth, self.max_depth)))

    @property
    def frames(self) -> int:
        return len(self.rows["metric"])

    def result(self) -> dict:
        """{"metric": {name: mean}, "median": {...}, "frames": n, "scale_ratio": median gt/pred}."""
        out: dict = {"frames": self.frames}
        for kind, rows in self.rows.items():
            out[kind] = {k: float(np.mean([r[k] for r in rows])) for k in METRIC_NAMES} if rows else {}
        r = np.asarray(self.ratios)
        out["scale_ratio"] = float(np.median(r)) if len(r) else float("nan")
        out["scale_ratio_std"] = float(np.std(r / np.median(r))) if len(r) else float("nan")
        return out


def evaluate_stores(depth_store, episode_store, frames: np.ndarray | None = None,
                    min_depth: float = 0.1, max_depth: float = 80.0, batch: int = 64) -> dict:
    """Errors of a depth store against the episode store's ``data/depth_true`` (held-out frames)."""
    if "depth_true" not in episode_store.data:
        raise ValueError(f"{episode_store.path}: no data/depth_true to evaluate against")
    n = episode_store.n_frames
    frames = np.arange(n) if frames is None else np.asarray(frames)
    ev = DepthEvaluator(min_depth, max_depth)
    for i in range(0, len(frames), batch):
        idx = frames[i:i + batch]
        gt = np.asarray(episode_store.data["depth_true"].get_orthogonal_selection((idx,)))
        pr = np.asarray(depth_store.data["depth"].get_orthogonal_selection((idx,)))
        ev.add(gt, pr)
    return ev.result()


def quality_table(results: dict[str, dict], reference: bool = True) -> str:
    """Markdown table: one row per (dataset/estimator, scaling) from ``{label: result}``."""
    head = "| dataset | scaling | frames | " + " | ".join(METRIC_HEADERS) + " |"
    sep = "|" + "---|" * (3 + len(METRIC_HEADERS))
    lines = [head, sep]
    for label, res in results.items():
        for kind in ("metric", "median"):
            vals = res.get(kind) or {}
            if not vals:
                continue
            cells = [f"{vals[k]:.3f}" for k in METRIC_NAMES]
            lines.append(f"| {label} | {kind} | {res.get('frames', '')} | " + " | ".join(cells) + " |")
    if reference:
        cells = [f"{MONODEPTH2_KITTI[k]:.3f}" for k in METRIC_NAMES]
        lines.append("| monodepth2 M, KITTI Eigen (published) | median | 697 | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def depth_quality(pairs: dict[str, tuple], min_depth: float = 0.1, max_depth: float = 80.0,
                  held_out_only: bool = True) -> dict:
    """Quality of depth stores against truth, per dataset.

    ``pairs``: {label: (depth_store_path, episode_store_path)}.  Held-out frames are
    those of episodes whose ``split`` attribute is not "train" (all frames when no
    episode is marked).  Returns {"results": {label: result}, "markdown": table}.
    """
    from exaug.pipeline.stores import DepthStore, EpisodeStore  # lazy: loads numcodecs, zarr

    results = {}
    for label, (dpath, epath) in pairs.items():
        ds, es = DepthStore(dpath), EpisodeStore(epath)
        frames = held_out_frames(es) if held_out_only else None
        results[label] = evaluate_stores(ds, es, frames, min_depth, max_depth)
    return {"results": results, "markdown": quality_table(results)}


def run_pairs(run_out: str | Path, estimators: tuple[str, ...] = ("selfsup", "exaug-official")) -> dict[str, tuple]:
    """``{"DATASET/ESTIMATOR": (depth store, episode store)}`` of a run folder (``exaug run``'s
    ``OUT/depth/<dataset>/<estimator>.zarr`` beside ``OUT/episodes/<dataset>.zarr``), for the
    finished depth stores of estimated depth whose episodes carry true depth."""
    from exaug.pipeline.stores import EpisodeStore  # lazy: loads numcodecs, zarr

    run_out = Path(run_out)
    pairs = {}
    for dpath in sorted(run_out.glob(f"{DEPTH_DIR}/*/*.zarr")):
        ds_name, est = dpath.parent.name, dpath.stem
        epath = episodes_path(run_out, ds_name)
        if est not in estimators or not (dpath / "_stage.json").is_file() or not (epath / "_stage.json").is_file():
            continue
        if EpisodeStore(epath).has_depth_true:
            pairs[f"{ds_name}/{est}"] = (dpath, epath)
    return pairs


def episode_splits(store) -> list[str]:
    """"train" or "val" per episode: episodes marked with a split other than train are held out;
    when no episode is marked and there are several, the last one is held out (so a quality
    figure is never measured on training frames)."""
    n = store.n_episodes
    eps = store.attrs.get("episodes") or []
    marks = [e.get("split") if isinstance(e, dict) else None for e in eps] + [None] * max(0, n - len(eps))
    marks = marks[:n]
    if any(m for m in marks):
        return ["train" if m in (None, "train", "all") else "val" for m in marks]
    return ["train"] * (n - 1) + ["val"] if n >= 2 else ["train"] * n


def held_out_frames(store) -> np.ndarray:
    """Frames of the held-out episodes (see :func:`episode_splits`); all frames if none is held out."""
    held = [e for e, sp in enumerate(episode_splits(store)) if sp == "val"]
    if not held:
        return np.arange(store.n_frames)
    return np.concatenate([np.arange(*store.episode_bounds(e)) for e in held])


def main(argv=None) -> int:  # pragma: no cover - thin CLI
    """``python -m exaug.depthnet.metrics LABEL=DEPTH_STORE:EPISODE_STORE ...`` prints the table."""
    ap = argparse.ArgumentParser(description="Depth quality against data/depth_true (held-out episodes).")
    ap.add_argument("pairs", nargs="*", help="LABEL=DEPTH_STORE:EPISODE_STORE")
    ap.add_argument("--run", help="a run folder (out/demo): every estimated-depth store in it with truth")
    ap.add_argument("--max-depth", type=float, default=80.0)
    ap.add_argument("--json", help="also write the results here")
    a = ap.parse_args(argv)
    pairs = dict(run_pairs(a.run)) if a.run else {}
    if not pairs and not a.pairs:
        ap.error(f"no estimated-depth stores with truth under {a.run}/depth" if a.run else "give pairs or --run")
    for item in a.pairs:
        label, _, rest = item.partition("=")
        dpath, _, epath = rest.partition(":")
        pairs[label] = (dpath, epath)
    q = depth_quality(pairs, max_depth=a.max_depth)
    print(q["markdown"])
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(q["results"], fh, indent=2)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
