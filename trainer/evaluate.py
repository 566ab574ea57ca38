"""``exaug evaluate``: offline evaluation of trained policies on held-out episodes.

Metrics, per method, over ``samples`` seeded pairs (I_c, I_g) of the held-out split of
the evaluation shards (a robot and camera none of the training datasets had: the paper's
Vizbot role).  The evaluation robot fixes r_s = r_s' = ``robot.radius`` and
w_l = ``robot.w_max``; v_max and dt come from each shard as in training (the goals are the
recorded ones, so they must stay reachable).

* **PGA** (predicted goal arrival): fraction of samples whose last waypoint lies within
  ``max(pga_abs, pga_rel * |p_gt|)`` (horizontal distance, m; defaults 0.2 m and 0.3, i.e.
  30 % of the goal distance for far goals) of the goal position p_gt.  Yaw is not judged.
* **PCF** (predicted collision-free): fraction of samples whose predicted path keeps the
  robot cylinder (radius r_s, the shard's body height band above the ground: its ``height_band``
  attribute, the band its clouds were cut to) clear of the
  scene at every check point: the N_s waypoints and the midpoint of each command's segment
  (the start pose is not checked: the robot is there already).  The scene is the true
  world mesh of the synthetic dataset when the shard names one (``truth`` attribute:
  ``<truth>/<truth_id>/world.ply`` in the episode's odometry frame, robot pose from
  ``data/pose``), sampled at ``mesh_density`` points per m^2 (0.05 m spacing by default:
  contacts shallower than ~0.035 m can be missed); otherwise I_c's estimated J_geo cloud.
  ``pcf_source`` says which.  On the true mesh the body band is measured from the *local*
  ground, not from the ground under the robot at I_c: a surface point's height is its z
  minus the lowest mesh point within ~GROUND_CELL of it (the terrain under it), so a path
  that climbs a slope or crosses a hollow is not taken for a collision with the terrain.
  (Over a cylinder of r_s <= 1 m on a gentle slope the ground under a point and the ground
  under the robot differ by slope * r_s, well inside the 0.2 m band floor.)
* **PTA** (predicted traversability accuracy): fraction of (sample, waypoint) entries where
  ``t_i > 0.5`` equals t_gt_i (t_gt from I_c's cloud and the same cylinder, as in training).
  ``pta_true`` uses the true mesh instead.  Methods without a traversability head: none.
* **J** = J_pose + w_g J_geo + w_d J_diff + w_t J_trav and **J_dagger** (without J_trav, the
  paper's J-dagger, defined for every method), means over samples with the paper's weights.

Eval config (YAML or dict; paths relative to the file)::

    out: ../out/demo/eval
    shards: [../out/demo/shards/vizbot_cam/gs.zarr, ...]
    split: test                     # held-out episodes (see dataset.split_ranges)
    robot: ../manifests/robots/vizbot.yaml     # or {radius: 0.35, w_max: 0.8}
    samples: 256
    seed: 1234
    pga_abs: 0.2
    pga_rel: 0.3
    methods:                        # Table I[a], in this order
      - {label: Random, kind: random}
      - {label: Imitation Learning, run: ../out/demo/train/imitation}
      - {label: ExAug wo data aug., run: ../out/demo/train/no-aug}
      - {label: ExAug wo geo. loss, run: ../out/demo/train/no-geo}
      - {label: ExAug (full), run: ../out/demo/train/full}
    dataset_ablation:               # Table I[c]
      - {datasets: [gs, recon, kitti], run: ../out/demo/train/full}
      - {datasets: [gs], run: ../out/demo/train/gs}
    conditioning: {run: ../out/demo/train/full, radii: [0.1, 0.4, 0.7, 1.0], w_limits: [0.5, 1.0, 1.5]}

Outputs in ``out``: ``tables.md`` and ``tables.json`` (both tables, the definitions and the
conditioning check), ``conditioning.png`` (the Fig. 6 analogue).

This module owns the config and the orchestration; the metrics are in
:mod:`~exaug.trainer.metrics`, the true scene in :mod:`~exaug.trainer.scene`, the conditioning
check in :mod:`~exaug.trainer.conditioning`, the markdown in :mod:`~exaug.trainer.tables`.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from exaug.pipeline.manifests import Field, ManifestError, load_robot, validate
from exaug.pipeline.runner import JobOutput, claim_output
from exaug.trainer.conditioning import conditioning
from exaug.trainer.dataset import ShardSource
from exaug.trainer.metrics import evaluate_seeds, significance
from exaug.trainer.objective import DEFAULT_WEIGHTS
from exaug.trainer.scene import TruthScenes, WorldCache
from exaug.trainer.stats import LEVEL, REPLICATES
from exaug.trainer.tables import DATASETS as DATASETS_ORDER
from exaug.trainer.tables import PAPER_TABLE_A, PAPER_TABLE_C, definitions, render_tables

__all__ = ["EVAL_SETTINGS", "evaluate", "load_eval_config", "render_tables", "resolve_eval_config"]

def _positive(x):
    return None if x > 0 else f"a positive number, got {x!r}"


def _non_negative(x):
    return None if x >= 0 else f"a number >= 0, got {x!r}"


#: The evaluation's settings, in the manifests' typed-schema form.  Paths (``out``, ``shards``,
#: methods' ``run``) and the robot are resolved below, relative to the config's folder.
EVAL_SETTINGS: dict[str, Field] = {
    "out": Field("any"),
    "shards": Field("any"),
    "split": Field("choice", default="test", choices=("train", "test", "all")),
    "holdout": Field("float", default=0.2, check=lambda x: None if 0 <= x < 1 else f"a fraction in [0, 1), got {x}"),
    "robot": Field("any", default={"radius": 0.35, "w_max": 0.8}),  # a robot manifest path or {radius, w_max}
    "samples": Field("int", default=256, check=_positive),
    "seed": Field("int", default=1234, check=_non_negative),
    # PGA: the last waypoint within max(pga_abs, pga_rel * |p_gt|) of the goal
    "pga_abs": Field("float", default=0.2, check=_positive),
    "pga_rel": Field("float", default=0.3, check=_non_negative),
    "batch_size": Field("int", default=64, check=_positive),
    "workers": Field("int", default=0, check=_non_negative),
    "mesh_density": Field("float", default=400.0, check=_positive),  # true-mesh samples per m^2
    "methods": Field("any", default=[]),
    "dataset_ablation": Field("any", default=[]),
    "conditioning": Field("any"),
    "device": Field("str", default="cpu"),
    # intra-op CPU threads of the evaluation: fixed, since a policy's outputs (and so a threshold
    # like PGA's) can move in the last bits with the thread count
    "threads": Field("int", default=1, check=_positive),
    # multiply I_c and I_g by each policy's training coverage mask (its run folder's mask.png /
    # model.pt input_mask), as the closed loop and the authors' inference node do
    "input_mask": Field("bool", default=True),
    # the closed-loop predictors of every trained method (evaluation/predictors.py), with the
    # navigator's localisation rule they replay
    "predictors": Field("bool", default=True),
    "localisation": Field("str", default="confirmed"),  # a NavSettings localisation (checked there)
    "weights": Field("mapping", schema={k: Field("float", default=v, check=_non_negative)
                                        for k, v in DEFAULT_WEIGHTS.items()}),
}


def resolve_eval_config(config: dict, base: Path | None = None, file=None) -> dict:
    base = base or Path.cwd()
    cfg = validate(config, EVAL_SETTINGS, file, base)

    def rel(p):
        p = Path(p)
        return str(p if p.is_absolute() else (base / p).resolve())

    if not cfg["shards"]:
        raise ManifestError(file, "shards", "expected the evaluation shard stores (held-out robot/camera)")
    cfg["shards"] = [{"path": str(ShardSource.coerce(s, base).path), "weight": ShardSource.coerce(s, base).weight,
                      "pair_window": ShardSource.coerce(s, base).pair_window} for s in cfg["shards"]]
    if cfg["out"] is None:
        raise ManifestError(file, "out", "expected the output folder for tables and plots")
    cfg["out"] = rel(cfg["out"])
    robot = cfg["robot"]
    if isinstance(robot, str):
        robot = load_robot(rel(robot))
    if not isinstance(robot, dict) or "radius" not in robot or "w_max" not in robot:
        raise ManifestError(file, "robot", "expected a robot manifest path or {radius, w_max}")
    cfg["robot"] = {"name": robot.get("name", "eval-robot"), "radius": float(robot["radius"]),
                    "w_max": float(robot["w_max"])}
    def runs(m: dict, key: str) -> None:
        """``run`` (one training seed) or ``runs`` (one run folder per seed), resolved in place."""
        if "runs" in m:
            if not isinstance(m["runs"], list) or not m["runs"]:
                raise ManifestError(file, f"{key}.runs", "expected a non-empty list of run folders (one per seed)")
            m["runs"] = [rel(r) for r in m["runs"]]
        elif "run" in m:
            m["run"] = rel(m["run"])

    for i, m in enumerate(cfg["methods"]):
        if not isinstance(m, dict) or "label" not in m or ("run" not in m and "runs" not in m
                                                           and m.get("kind") != "random"):
            raise ManifestError(file, f"methods[{i}]", "expected {label, run}, {label, runs: [...]} or "
                                "{label, kind: random}")
        runs(m, f"methods[{i}]")
    for i, m in enumerate(cfg["dataset_ablation"]):
        if not isinstance(m, dict) or ("run" not in m and "runs" not in m) or not m.get("datasets"):
            raise ManifestError(file, f"dataset_ablation[{i}]", "expected {datasets: [gs, ...], run (or runs)}")
        runs(m, f"dataset_ablation[{i}]")
    if cfg["conditioning"]:
        c = cfg["conditioning"]
        if "run" not in c and "runs" not in c:
            raise ManifestError(file, "conditioning.run", "expected the run folder of the policy to probe")
        runs(c, "conditioning")
        c.setdefault("radii", [0.1, 0.4, 0.7, 1.0])
        c.setdefault("w_limits", [0.5, 1.0, 1.5])
        c.setdefault("samples", 128)
        c.setdefault("plots", 3)
    return cfg


def evaluate(config: dict, base: Path | None = None, worlds: WorldCache | None = None, predictors=None,
             overwrite: bool = False) -> dict:
    """Evaluate the configured methods, dataset ablation and conditioning; write tables.md,
    tables.json and conditioning.png into ``out``; return the result dict (tables.json's content).

    ``worlds``: sampled true worlds to share with other evaluations of the same worlds (a
    :class:`~exaug.trainer.scene.WorldCache` the caller owns); default one for this call.
    ``predictors``: the closed-loop predictors of each trained method of Table I[a]
    (:func:`exaug.evaluation.predictors.closed_loop_predictors`, handed in by the layer above)."""
    cfg = resolve_eval_config(config, base)
    prev = torch.get_num_threads()
    torch.set_num_threads(cfg["threads"])
    try:
        return _evaluate(cfg, worlds, predictors, overwrite)
    finally:
        torch.set_num_threads(prev)


def is_evaluation_folder(out: Path) -> bool:
    """True when ``out`` holds an evaluation of this module (its tables.json, a regular file with
    ``table_a``): a later evaluation replaces its tables there."""
    f = Path(out) / "tables.json"
    if f.is_symlink() or not f.is_file():
        return False
    try:
        done = json.loads(f.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(done, dict) and "table_a" in done


def _evaluate(cfg: dict, worlds: WorldCache | None, predictors=None, overwrite: bool = False) -> dict:
    out = Path(cfg["out"])
    # the runner's output checks, as train's: never a shard it reads, never a folder (a dataset, a
    # user's own tables.json) that is not an evaluation, unless overwrite (which replaces it)
    claim_output(JobOutput("evaluate", out, {f"shards[{i}]": s["path"] for i, s in enumerate(cfg["shards"])},
                           owns=is_evaluation_folder), overwrite)
    out.mkdir(parents=True, exist_ok=True)
    paths = [Path(s["path"]) for s in cfg["shards"]]
    truth = TruthScenes(paths, cfg["mesh_density"], worlds)
    bands = {truth.band(i) for i in range(len(paths))}
    any_truth = any(truth.available(i) for i in range(len(paths)))
    truth = truth if any_truth else None
    cache: dict = {}
    table_a, scores_a = [], []
    for m in cfg["methods"]:
        row, sc = evaluate_seeds(cfg, m, truth, cache=cache, extra=predictors)
        table_a.append(row)
        scores_a.append(sc)
    table_c, scores_c = [], []
    for m in cfg["dataset_ablation"]:
        label = "+".join(m["datasets"])
        # (Table I[c] compares training data offline: no closed-loop predictors)
        row, sc = evaluate_seeds(cfg, {"label": label, **{k: m[k] for k in ("run", "runs") if k in m}}, truth,
                                 cache=cache)
        row["datasets"] = list(m["datasets"])
        table_c.append(row)
        scores_c.append(sc)
    result = {
        "robot": cfg["robot"], "samples": cfg["samples"], "split": cfg["split"], "seed": cfg["seed"],
        "shards": [s["path"] for s in cfg["shards"]], "pga_abs": cfg["pga_abs"], "pga_rel": cfg["pga_rel"],
        "pcf_source": "true world mesh" if truth is not None else "estimated cloud",
        "table_a": table_a, "table_c": table_c,
        # paired differences: full ExAug against every other method; all three datasets against each subset
        "significance_a": significance(table_a, scores_a),
        "significance_c": significance(table_c, scores_c, reference="+".join(DATASETS_ORDER)),
        "interval": {"level": LEVEL, "replicates": REPLICATES, "method": "two-level bootstrap over training seeds "
                     "and evaluation samples (trainer/stats.py); differences paired on the same samples"},
        "definitions": definitions(bands.pop() if len(bands) == 1 else None),
        "paper": {"table_a": PAPER_TABLE_A, "table_c": PAPER_TABLE_C},
    }
    if cfg["conditioning"]:
        result["conditioning"] = conditioning(cfg, out)
    (out / "tables.json").write_text(json.dumps(result, indent=2))
    (out / "tables.md").write_text(render_tables(result))
    return result


def load_eval_config(path: str | Path) -> dict:
    from exaug.pipeline.manifests import read_yaml  # one YAML reader: errors with line and column

    path = Path(path).resolve()
    raw = read_yaml(path)
    return resolve_eval_config(raw, path.parent, path)
