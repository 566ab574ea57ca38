"""The schemas of a run manifest's ``experiments`` section (the paper's Table I[a], I[c], Fig. 6,
the closed loops, DVMPC) and their validation: :func:`load_run_manifest` reads a run manifest as
:func:`exaug.pipeline.manifests.load_run` does (which keeps ``experiments`` the raw mapping) and
validates its experiments; every command reads run manifests with it.  The pipeline knows nothing
of the paper's tables.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from exaug.evaluation.methods import BUILTIN_CONTROLLERS, DVMPC, ORACLE_VARIANT
from exaug.pipeline.manifests import (
    Field,
    ManifestError,
    RunManifest,
    _positive,
    _type_error,
    check_name,
    load_camera,
    load_dataset,
    load_robot,
    load_run,
    validate,
)
from exaug.pipeline.viewsynth import APPROACH_CONE, APPROACH_GAP, APPROACH_REACH
from exaug.trainer.variants import VARIANTS

#: The paper's offline evaluation (Table I[a], I[c], Fig. 6) as run by ``exaug run``.
EXPERIMENTS_SCHEMA = {
    "robot": Field("path", required=True),  # the held-out evaluation robot (Vizbot role)
    # training seeds per method (params.train.seed + k): tables give means with 95 % intervals
    "seeds": Field("int", default=1, check=lambda x: None if x >= 1 else f"an integer >= 1, got {x!r}"),
    "table_a": Field("mapping"),
    "table_c": Field("mapping"),
    "conditioning": Field("mapping"),
    "evaluate": Field("mapping", default={}),  # settings passed to the evaluator (samples, seed, ...)
    # sampling weight per dataset name in every policy's mixture (default 1)
    "dataset_weights": Field("mapping", default={}),
    "closed_loop": Field("mapping"),
    # the DVMPC baseline's settings (exaug.trainer.dvmpc.train; {} for its defaults): a Table I[a] row
    "dvmpc": Field("mapping"),
    # named closed-loop experiments (Table I[b], Table II, Fig. 5, new robots): CLOSED_LOOPS_SCHEMA
    "closed_loops": Field("mapping"),
}
#: The closed loop (exaug.sim, the Table I[b] analogue): the run's Table I[a] policies and the
#: built-in controllers driving one robot + camera through held-out worlds (stages/navigate.py).
CLOSED_LOOP_SCHEMA = {
    "robot": Field("path", required=True),
    "camera": Field("path", required=True),
    # Table I[a] methods by variant: imitation, no-aug, no-geo, full
    "policies": Field("list[str]", default=["imitation", "full"]),
    "baselines": Field("list[str]", default=list(BUILTIN_CONTROLLERS)),
    "settings": Field("mapping", default={}),  # exaug.sim.trials.Settings fields (worlds, trials, ...)
    # The closed loop's own training (issue 22): its learned policies are trained again, as their
    # Table I[a] rows are, but for ``steps`` on ``datasets`` only (the world kinds they drive in).
    # Absent: the closed loop drives Table I[a]'s own policies.
    "train": Field("mapping", check=lambda d: _closed_loop_train_check(d)),
}


def _closed_loop_train_check(d: dict) -> str | None:
    if set(d) != {"steps", "datasets"}:
        return f"{{steps: a positive integer, datasets: [dataset names]}}, got {d!r}"
    steps, sets = d["steps"], d["datasets"]
    if isinstance(steps, bool) or not isinstance(steps, int) or steps <= 0:
        return f"steps: a positive integer, got {steps!r}"
    if not isinstance(sets, list) or not sets or not all(isinstance(x, str) for x in sets):
        return f"datasets: a non-empty list of dataset names, got {sets!r}"
    return None
#: One named closed-loop experiment of ``experiments.closed_loops`` (stages/closed_loop.py):
#: several (robot, camera) pairs, each driven by its own policies, under
#: OUT/closed_loop/<experiment>/<pair>/<method>/.  A policy is "variant@train_camera" (trained on
#: the run's shards of that target camera: ExAug), "oracle@camera" (full ExAug trained on that
#: camera's true views of the training worlds: table_a.oracle's row) or a bare "imitation" /
#: "no-aug" (the datasets' source views, as Table I[a] trains them).
CLOSED_LOOPS_SCHEMA = {
    # which table the experiment fills: cameras (Table I[b]), heights (Table II),
    # conditioning (Fig. 5), robots (new robots)
    "table": Field("choice", required=True, choices=("cameras", "heights", "conditioning", "robots")),
    "robot": Field("path"),  # the default robot of the pairs
    "baselines": Field("list[str]", default=[]),  # built-in controllers: replay, random
    "settings": Field("mapping", default={}),  # exaug.sim.trials.Settings fields
    "conditioning": Field("mapping", default={}),  # r_s etc. for every policy: radius, radius_trav, w_limit, dt
    "pairs": Field("any", required=True),  # a list of CLOSED_LOOP_PAIR_SCHEMA
    # as experiments.closed_loop.train: the pairs' learned policies trained for this experiment
    "train": Field("mapping", check=lambda d: _closed_loop_train_check(d)),
}
CLOSED_LOOP_PAIR_SCHEMA = {
    "name": Field("str"),  # its folder (default: the camera's name)
    "label": Field("str"),  # its row label in the table (default: the name), e.g. "spherical", "High (0.6m)"
    "robot": Field("path"),
    "camera": Field("path", required=True),
    "policies": Field("mapping", default={}),  # method name -> "variant@train_camera" | "imitation" | "no-aug"
    "conditions": Field("mapping", default={}),  # method name -> {radius, radius_trav, w_limit, dt} overrides
}
#: The trainer's variants (exaug.trainer.variants), in the order the messages name them.
CLOSED_LOOP_VARIANTS = ("imitation", "no-aug", "no-geo", "full")
assert set(CLOSED_LOOP_VARIANTS) == set(VARIANTS)
CONDITION_KEYS = ("radius", "radius_trav", "w_limit", "dt")
#: Folder names under OUT/closed_loop/ that a named experiment may not take (the single
#: ``closed_loop``'s maps and methods, the tables stage's folder).
RESERVED_CLOSED_LOOP_NAMES = ("maps", "tables", *CLOSED_LOOP_VARIANTS, *BUILTIN_CONTROLLERS)


def parse_policy_spec(spec, file, key: str, camera_names: list[str]) -> dict:
    """``"full@theta_s_spherical"`` -> {"variant": "full", "camera": "theta_s_spherical"};
    ``"imitation"`` -> {"variant": "imitation", "camera": None} (the source views)."""
    if not isinstance(spec, str):
        raise ManifestError(file, key, _type_error("a policy string (variant@train_camera)", spec))
    if spec == DVMPC:  # the run's DVMPC baseline (experiments.dvmpc): trained on source views
        return {"variant": DVMPC, "camera": None}
    variant, _, camera = spec.partition("@")
    if variant not in (*CLOSED_LOOP_VARIANTS, ORACLE_VARIANT):
        raise ManifestError(file, key, f"expected a variant ({', '.join(CLOSED_LOOP_VARIANTS)}, oracle), "
                            f"got {variant!r}")
    if not camera:
        if variant in ("no-geo", "full", "oracle"):
            raise ManifestError(file, key, f"expected {variant}@TRAIN_CAMERA (ExAug trains on rendered target "
                                "views), got {spec!r}")
        return {"variant": variant, "camera": None}
    if camera not in camera_names:
        raise ManifestError(file, key, f"expected a target camera of the run ({', '.join(camera_names)}), "
                            f"got {camera!r}")
    return {"variant": variant, "camera": camera}


def load_closed_loops(d: dict, run_file: Path, base: Path, camera_names: list[str]) -> dict:
    """Validate ``experiments.closed_loops``: name -> experiment with its robots and cameras loaded."""
    out = {}
    for name, raw in d.items():
        key = f"experiments.closed_loops.{name}"
        check_name(str(name), run_file, key)
        if name in RESERVED_CLOSED_LOOP_NAMES:
            raise ManifestError(run_file, key, f"expected a name other than {', '.join(RESERVED_CLOSED_LOOP_NAMES)} "
                                "(those folders of OUT/closed_loop/ belong to experiments.closed_loop)")
        e = validate(raw, CLOSED_LOOPS_SCHEMA, run_file, base, key + ".")
        for b in e["baselines"]:
            if b not in BUILTIN_CONTROLLERS:
                raise ManifestError(run_file, key + ".baselines", f"expected replay or random, got {b!r}")
        for k in e["conditioning"]:
            if k not in CONDITION_KEYS:
                raise ManifestError(run_file, f"{key}.conditioning.{k}", f"unknown key; expected one of "
                                    f"{', '.join(CONDITION_KEYS)}")
        if not isinstance(e["pairs"], list) or not e["pairs"]:
            raise ManifestError(run_file, key + ".pairs", _type_error("a non-empty list of robot/camera pairs",
                                                                       e["pairs"]))
        pairs = []
        for i, rawp in enumerate(e["pairs"]):
            pk = f"{key}.pairs[{i}]"
            p = validate(rawp, CLOSED_LOOP_PAIR_SCHEMA, run_file, base, pk + ".")
            robot_file = p["robot"] or e["robot"]
            if robot_file is None:
                raise ManifestError(run_file, pk + ".robot", f"missing: give {pk}.robot or {key}.robot")
            p["robot"], p["robot_file"] = load_robot(robot_file), str(robot_file)
            p["camera_file"] = str(p["camera"])
            p["camera"] = load_camera(p["camera"])
            p["name"] = check_name(p["name"] or p["camera"]["name"], run_file, pk + ".name")
            p["label"] = p["label"] or p["name"]
            if not p["policies"] and not e["baselines"]:
                raise ManifestError(run_file, pk + ".policies", "expected at least one policy (or baselines)")
            methods = {}
            for m, spec in p["policies"].items():
                check_name(str(m), run_file, f"{pk}.policies.{m}")
                if m in ("maps", *e["baselines"]):
                    raise ManifestError(run_file, f"{pk}.policies.{m}", "expected a method name other than maps "
                                        "and the baselines' (it names a folder)")
                methods[m] = parse_policy_spec(spec, run_file, f"{pk}.policies.{m}", camera_names)
            p["policies"] = methods
            for m, cond in p["conditions"].items():
                if m not in methods:
                    raise ManifestError(run_file, f"{pk}.conditions.{m}", f"expected a method of {pk}.policies "
                                        f"({', '.join(methods)})")
                if not isinstance(cond, dict):
                    raise ManifestError(run_file, f"{pk}.conditions.{m}", _type_error("a mapping", cond))
                for k, v in cond.items():
                    if k not in CONDITION_KEYS:
                        raise ManifestError(run_file, f"{pk}.conditions.{m}.{k}", f"unknown key; expected one of "
                                            f"{', '.join(CONDITION_KEYS)}")
                    if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                        raise ManifestError(run_file, f"{pk}.conditions.{m}.{k}", f"expected a positive number, "
                                            f"got {v!r}")
            pairs.append(p)
        names = [p["name"] for p in pairs]
        if len(set(names)) != len(names):
            raise ManifestError(run_file, key + ".pairs", f"expected distinct pair names (folders), got {names}: "
                                "give each pair a name")
        e["pairs"], e["file"] = pairs, run_file
        out[str(name)] = e
    return out


#: ``experiments.table_a.offpath`` (absent: no off-path row): its keys and defaults.
OFFPATH_DEFAULTS = {"lateral": 0.3, "yaw": 0.4, "seed": 0, "probability": 0.5, "radius_trav_extra": None,
                    "trav_probes": 0, "approach": 0.0, "approach_gap": list(APPROACH_GAP),
                    "approach_cone": APPROACH_CONE, "approach_reach": APPROACH_REACH}


def _metre_range(d: dict, key: str) -> str | None:
    """None, or what is wrong with ``d[key]`` as a [lo, hi] range in metres (absent: fine)."""
    r = d.get(key)
    if r is not None and not (isinstance(r, list) and len(r) == 2 and all(isinstance(x, (int, float)) for x in r)
                              and 0 <= r[0] <= r[1]):
        return f"{key} [lo, hi] m with 0 <= lo <= hi, got {r!r}"
    return None


def _offpath_check(d: dict) -> str | None:
    unknown = sorted(set(d) - set(OFFPATH_DEFAULTS))
    if unknown:
        return f"keys among {', '.join(OFFPATH_DEFAULTS)}, got {unknown[0]!r}"
    num = (int, float)
    for k in ("lateral", "yaw"):
        if k in d and not (isinstance(d[k], num) and not isinstance(d[k], bool) and d[k] >= 0):
            return f"{k} a number >= 0, got {d[k]!r}"
    if "probability" in d and not (isinstance(d["probability"], num) and 0 <= d["probability"] <= 1):
        return f"probability in [0, 1], got {d['probability']!r}"
    bad = _metre_range(d, "radius_trav_extra") or _metre_range(d, "approach_gap")
    if bad:
        return bad
    if "approach" in d and not (isinstance(d["approach"], num) and 0 <= d["approach"] <= 1):
        return f"approach a share in [0, 1] (frames whose off-path view is a near-contact pose), got {d['approach']!r}"
    c = d.get("approach_cone", APPROACH_CONE)
    if not (isinstance(c, num) and 0 < c < 1.5708):
        return f"approach_cone a half-angle in (0, pi/2) rad, got {c!r}"
    m = d.get("approach_reach", APPROACH_REACH)
    if not (isinstance(m, num) and m > 0):
        return f"approach_reach a distance > 0 m, got {m!r}"
    k = d.get("trav_probes", 0)
    if not (isinstance(k, int) and not isinstance(k, bool) and k >= 0):
        return f"trav_probes an integer >= 0 (probe arcs per sample), got {k!r}"
    return None


TABLE_A_SCHEMA = {
    # name of one of the run's target cameras: the cross-camera table (a robustness test: ExAug
    # trained for this camera, scored through eval_camera's renders of held-out episodes)
    "train_camera": Field("str"),
    "eval_camera": Field("path", required=True),  # held-out camera manifest
    # the paper's setting: dataset manifests of held-out synthetic worlds (other seeds, no policy
    # trains on them), seen by eval_camera at its own mount along their recorded trajectories (true
    # views, the Vizbot recordings' analogue); ExAug trains on shards rendered for eval_camera
    "eval_datasets": Field("list[str]"),
    "imitation_datasets": Field("list[str]", default=["gs"]),  # the paper's IL uses raw GS images
    "steps": Field("int", check=_positive),  # optimiser steps of the Table I[a] policies (default params.train)
    # beyond the paper: a row "ExAug + off-path", full ExAug whose I_c is, with ``probability``, a view
    # rendered from a robot offset by dy ~ U(+-lateral) m, dyaw ~ U(+-yaw) rad (goal and J_geo cloud
    # relabelled into that frame), r_s' = r_s + U(radius_trav_extra) for the traversability head, and
    # trav_probes probe arcs per sample that the traversability head learns to score (negatives)
    "offpath": Field("mapping", check=lambda d: _offpath_check(d)),
    # an "Oracle" row: full ExAug trained on eval_camera's true views of the training datasets'
    # worlds (ray-cast; the training datasets must be synthetic): the bound augmentation can reach
    "oracle": Field("bool", default=False),
}
ALL_SUBSETS = [["gs", "recon", "kitti"], ["gs", "recon"], ["gs", "kitti"], ["recon", "kitti"],
               ["gs"], ["recon"], ["kitti"]]
TABLE_C_SCHEMA = {
    "train_camera": Field("str", required=True),
    "eval_camera": Field("path", required=True),
    "subsets": Field("any", default=ALL_SUBSETS),
    # score on table_a's true views of its evaluation datasets (the paper's setting) instead of
    # eval_camera's renders of the training datasets' held-out episodes
    "true_views": Field("bool", default=False),
}
CONDITIONING_SCHEMA = {
    "radii": Field("list[float]", default=[0.1, 0.4, 0.7, 1.0]),
    "w_limits": Field("list[float]", default=[0.5, 1.0, 1.5]),
    # Probe a full-ExAug policy of its own (default: Table I[a]'s): more steps and a mixture that
    # favours the dataset whose scenes put obstacles inside large cylinders (J_geo teaches r_s).
    "steps": Field("int", check=_positive),
    "dataset_weights": Field("mapping"),
}


def _eval_datasets(t: dict, run_file: Path, base: Path, dataset_names: list[str]) -> list:
    """``experiments.table_a.eval_datasets``: synthetic dataset manifests of held-out worlds."""
    out = []
    for i, rel in enumerate(t.get("eval_datasets") or []):
        key = f"experiments.table_a.eval_datasets[{i}]"
        p = (base / rel).resolve()
        if not p.is_file():
            raise ManifestError(run_file, key, f"expected an existing dataset manifest, {rel!r} does not exist")
        ds = load_dataset(p)
        if ds.synth is None:
            raise ManifestError(run_file, key, f"expected a synthetic dataset (a synth: section): true views are "
                                f"ray-cast in its worlds, {p.name} has none")
        if ds.name in dataset_names or ds.name in [o.name for o in out]:
            raise ManifestError(run_file, key, f"expected a dataset name no training dataset or other evaluation "
                                f"dataset has (its outputs are named after it), got {ds.name!r}")
        out.append(ds)
    return out


def load_experiments(d: dict, run_file: Path, base: Path, camera_names: list[str], dataset_names: list[str],
                     synthetic: dict[str, bool] | None = None) -> dict:
    """``synthetic``: training dataset name -> whether it is synthesised (has worlds to ray-cast)."""
    e = validate(d, EXPERIMENTS_SCHEMA, run_file, base, "experiments.")
    e["robot"] = load_robot(e["robot"])
    for key, schema in (("table_a", TABLE_A_SCHEMA), ("table_c", TABLE_C_SCHEMA)):
        if e[key] is None:
            continue
        t = validate(e[key], schema, run_file, base, f"experiments.{key}.")
        if key == "table_a":
            t["eval_datasets"] = _eval_datasets(t, run_file, base, dataset_names)
            if t["train_camera"] is None and not t["eval_datasets"]:
                raise ManifestError(run_file, "experiments.table_a", "expected train_camera (the cross-camera "
                                    "table), eval_datasets (the paper's setting), or both")
            if t["oracle"] and synthetic is not None:
                real = [n for n in dataset_names if not synthetic.get(n)]
                if real:
                    raise ManifestError(run_file, "experiments.table_a.oracle", "expected synthetic training "
                                        "datasets (the oracle trains on true views ray-cast in their worlds), "
                                        f"{', '.join(real)} has no synth: section")
        if t["train_camera"] is not None and t["train_camera"] not in camera_names:
            raise ManifestError(run_file, f"experiments.{key}.train_camera",
                                f"expected one of the run's target cameras ({', '.join(camera_names)}), "
                                f"got {t['train_camera']!r}")
        t["eval_camera"] = load_camera(t["eval_camera"])
        if key == "table_c" and t["true_views"] and not (e["table_a"] or {}).get("eval_datasets"):
            raise ManifestError(run_file, "experiments.table_c.true_views", "expected experiments.table_a."
                                "eval_datasets (the true views Table I[c] is scored on)")
        subsets = t.get("subsets", [t.get("imitation_datasets")])
        if not isinstance(subsets, list) or not all(isinstance(x, list) and x for x in subsets):
            raise ManifestError(run_file, f"experiments.{key}.subsets", "expected a list of dataset-name lists")
        for sub in subsets:
            for name in sub:
                if name not in dataset_names:
                    raise ManifestError(run_file, f"experiments.{key}", f"expected dataset names of the run "
                                        f"({', '.join(dataset_names)}), got {name!r}")
        e[key] = t
    for name, w in (e["dataset_weights"] or {}).items():
        if name not in dataset_names:
            raise ManifestError(run_file, f"experiments.dataset_weights.{name}",
                                f"expected a dataset name of the run ({', '.join(dataset_names)})")
        if isinstance(w, bool) or not isinstance(w, (int, float)) or w <= 0:
            raise ManifestError(run_file, f"experiments.dataset_weights.{name}", f"expected a positive number, got {w!r}")
    if e["closed_loop"] is not None:
        cl = validate(e["closed_loop"], CLOSED_LOOP_SCHEMA, run_file, base, "experiments.closed_loop.")
        if e["table_a"] is None and cl["policies"]:
            raise ManifestError(run_file, "experiments.closed_loop.policies",
                                "expected experiments.table_a, whose policies the closed loop drives")
        for name in cl["policies"]:
            if name == "dvmpc" and e["dvmpc"] is not None:
                continue  # the run's DVMPC baseline
            if name == "offpath" and (e["table_a"] or {}).get("offpath"):
                continue  # table_a's off-path row (beyond the paper)
            if name == "oracle" and (e["table_a"] or {}).get("oracle"):
                continue  # table_a's oracle row (trained on the evaluation camera's true views)
            if name not in CLOSED_LOOP_VARIANTS:
                raise ManifestError(run_file, "experiments.closed_loop.policies",
                                    "expected Table I[a] variants (imitation, no-aug, no-geo, full) or dvmpc "
                                    f"(with experiments.dvmpc), got {name!r}")
        for name in (cl["train"] or {}).get("datasets", []):
            if name not in dataset_names:
                raise ManifestError(run_file, "experiments.closed_loop.train.datasets",
                                    f"expected dataset names of the run ({', '.join(dataset_names)}), got {name!r}")
        for name in cl["baselines"]:
            if name not in BUILTIN_CONTROLLERS:
                raise ManifestError(run_file, "experiments.closed_loop.baselines",
                                    f"expected replay or random, got {name!r}")
        cl["file"] = run_file
        e["closed_loop"] = cl
    if e["dvmpc"] is not None and e["table_a"] is None and e["closed_loops"] is None:
        raise ManifestError(run_file, "experiments.dvmpc", "expected experiments.table_a (DVMPC is a row of "
                            "Table I[a]) or closed_loops whose pairs drive it")
    if e["conditioning"] is not None:
        e["conditioning"] = validate(e["conditioning"], CONDITIONING_SCHEMA, run_file, base,
                                     "experiments.conditioning.")
    if e["closed_loops"] is not None:
        e["closed_loops"] = load_closed_loops(e["closed_loops"], run_file, base, camera_names)
        real = [n for n in dataset_names if synthetic is not None and not synthetic.get(n)]
        for name, ex in e["closed_loops"].items():
            for p in ex["pairs"]:
                if real and any(m.get("variant") == "oracle" for m in p["policies"].values()):
                    raise ManifestError(run_file, f"experiments.closed_loops.{name}", "an oracle policy trains "
                                        "on true views ray-cast in the training worlds: expected synthetic "
                                        f"training datasets, {', '.join(real)} has no synth: section")
        for exp in e["closed_loops"].values():
            for name in (exp.get("train") or {}).get("datasets", []):
                if name not in dataset_names:
                    raise ManifestError(run_file, "experiments.closed_loops.train.datasets",
                                        f"expected dataset names of the run ({', '.join(dataset_names)}), got {name!r}")
    return e


def load_run_manifest(path: str | Path, extra_cameras: list[str | Path] = ()) -> RunManifest:
    """:func:`exaug.pipeline.manifests.load_run`, its ``experiments`` validated (ManifestError naming
    the file and key of a bad one)."""
    run = load_run(path, extra_cameras)
    if run.experiments is None:
        return run
    experiments = load_experiments(run.experiments, run.file, run.file.parent,
                                   [c["name"] for c in run.target_cameras], [ds.name for ds in run.datasets],
                                   {ds.name: ds.synth is not None for ds in run.datasets})
    return dataclasses.replace(run, experiments=experiments)
