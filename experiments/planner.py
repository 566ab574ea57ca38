"""The paper's experiments as stages: a run manifest's ``experiments`` section (validated by
:mod:`exaug.experiments.schemas`) -> the train, evaluate and closed-loop stages of its plan
(Table I[a], I[c], Fig. 6, the single closed loop; the named closed loops:
:mod:`exaug.experiments.closed_loops`).  The stage configs it writes are fingerprinted: a change
here that changes one retrains or re-evaluates.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from exaug.evaluation.methods import OFFPATH_VARIANT, ORACLE_VARIANT, TABLE_A_LABEL
from exaug.evaluation.trials import Settings
from exaug.experiments.closed_loops import named_closed_loops_stages, policy_name, seed_name
from exaug.experiments.schemas import OFFPATH_DEFAULTS, ManifestError
from exaug.pipeline.runner import Input, Stage
from exaug.stages.closed_loop import PredictorRanksStage
from exaug.stages.navigate import closed_loop_stages, split_nav_settings
from exaug.stages.train import DVMPCStage, EvaluateStage, TrainStage

#: How each compared method of Table I[a] trains: (label, variant, trains on the source views).
#: "Without view augmentation" and imitation learning see the datasets' own cameras (the paper's
#: raw images); the ExAug variants train on shards rendered for the target camera.
TABLE_A_METHODS = tuple((TABLE_A_LABEL[v], v, on_source) for v, on_source in (
    ("imitation", True), ("no-aug", True), ("no-geo", False), ("full", False)))
#: ``table_a.offpath``'s row (beyond the paper): full ExAug trained with off-path views (rendered
#: into shards ``<camera>-offpath``) relabelled into the offset frame, and r_s' drawn above r_s.
OFFPATH_LABEL = TABLE_A_LABEL[OFFPATH_VARIANT]


def offpath_render(off: dict) -> dict:
    """The render stage's ``offpath`` config of a ``table_a.offpath`` mapping."""
    off = {**OFFPATH_DEFAULTS, **off}
    return {"lateral": float(off["lateral"]), "yaw": float(off["yaw"]), "seed": int(off["seed"])}


def offpath_train(off: dict) -> dict:
    """The trainer settings of a ``table_a.offpath`` mapping."""
    off = {**OFFPATH_DEFAULTS, **off}
    return {"offpath": float(off["probability"]),
            **({"radius_trav_extra": list(off["radius_trav_extra"])} if off.get("radius_trav_extra") else {}),
            **({"trav_probes": int(off["trav_probes"])} if off.get("trav_probes") else {})}


#: ``table_a.oracle``'s row: full ExAug trained on the evaluation camera's true views (ray-cast in
#: the training datasets' worlds) with the same steps and settings: what augmentation could reach.
ORACLE_LABEL = TABLE_A_LABEL[ORACLE_VARIANT]


#: The camera name of a dataset's own camera at its own mount (shards of the raw views).
SOURCE_CAMERA = "source"
#: r_s [m] at which a true-view shard records how often its paths pass near an obstacle (with the
#: evaluation robot's own radius), when the run has no conditioning probe: Fig. 6's radii.
NEAR_RADII = (0.1, 0.4, 0.7, 1.0)


def experiment_stages(ex: dict, out: Path, datasets: list[str], target_cameras: list[dict], train: dict,
                      shard: Callable[[dict | None, str, str], Input], device: str = "cpu",
                      truth: Callable[[dict, str, object], Input] | None = None) -> list[Stage]:
    """The train and evaluate stages of a run manifest's ``experiments`` (Table I[a], I[c], Fig. 6).

    ``shard(camera, camera_name, dataset)`` returns the shard input of ``dataset`` rendered for
    ``camera`` (None: the dataset's source camera), adding its render stage to the plan once.
    ``truth(camera, camera_name, dataset_manifest)`` returns the true-view shard input of a
    held-out dataset (``table_a.eval_datasets``) seen by ``camera`` (stages/truth_views.py).
    ``train`` is ``params.train`` (validated by the trainer); ``device`` where training runs.

    Table I[a] has up to two settings.  The paper's (``eval_datasets``): ExAug (full, wo geo.)
    trains on shards rendered for the evaluation camera itself, wo aug. and imitation learning on
    the source views, all are scored on the evaluation camera's true views of held-out worlds.
    The cross-camera robustness test (``train_camera``): ExAug trains for another camera and is
    scored through the evaluation camera's renders of the training datasets' held-out episodes."""
    policies: dict[str, TrainStage] = {}
    ds_weights = ex.get("dataset_weights") or {}
    n_seeds = int(ex.get("seeds") or 1)
    seeds: dict[str, list[str]] = {}  # a policy's name -> the names of its training seeds (itself first)
    specs: dict[str, dict] = {}  # a policy's name -> what it trains on (the closed loop retrains from it)
    base_seed = int(train.get("seed") or 0)

    def policy(name: str, variant: str, camera: str, sets: list[str], steps: int | None = None,
               dataset_weights: dict | None = None, cam: dict | None = None, n: int | None = None,
               offpath: dict | None = None, true_views: bool = False) -> str:
        """Add the ``n`` (default: the run's ``seeds``) training seeds of one policy, once; its name.
        ``offpath`` (table_a.offpath): the shards also hold off-path views, the training uses them.
        ``true_views`` (the oracle): the shards are ``cam``'s true views of the datasets' worlds."""
        if name not in policies:
            specs[name] = {"variant": variant, "camera": camera, "sets": list(sets), "cam": cam, "offpath": offpath,
                           "true_views": true_views}
            inputs, weights = {}, {}
            dw = ds_weights if dataset_weights is None else dataset_weights
            cam = cam or next((c for c in target_cameras if c["name"] == camera), None)
            for ds in sets:
                if true_views:
                    inputs[f"shard:{camera}/{ds}"] = truth(cam, cam["name"], ds, [])
                elif offpath:
                    inputs[f"shard:{camera}/{ds}"] = shard(cam, camera, ds, offpath=offpath)
                else:
                    inputs[f"shard:{camera}/{ds}"] = shard(cam, camera, ds)
                if ds in dw:
                    weights[f"shard:{camera}/{ds}"] = float(dw[ds])
            seeds[name] = []
            for k in range(n or n_seeds):
                cfg = {"variant": variant, "train": dict(train, **({"steps": steps} if steps else {}),
                                                         **({"seed": base_seed + k} if k else {}),
                                                         **(offpath_train(offpath) if offpath else {}))}
                if weights:
                    cfg["weights"] = weights
                sname = seed_name(name, k)
                st = TrainStage(out / "train" / sname, inputs=inputs, config=cfg, label=f"train:{sname}")
                st.device = device
                policies[sname] = st
                seeds[name].append(sname)
        return name

    def closed_loop_policy(name: str, variant: str, camera: str, sets: list[str], tr: dict, file, key: str,
                           cam: dict | None = None, offpath: dict | None = None, true_views: bool = False) -> str:
        """Policy ``name`` trained again for a closed loop (``tr``: {steps, datasets}, validated by
        the manifest): ``tr``'s steps on those of ``sets`` it names, equal weights; its name."""
        kept = [d for d in sets if d in tr["datasets"]]
        if not kept:
            raise ManifestError(file, key, f"the {variant} policy trains on {', '.join(sets)}: expected one of them")
        return policy(f"{name}-closed-loop", variant, camera, kept, int(tr["steps"]), {}, cam=cam, offpath=offpath,
                      true_views=true_views)

    def dvmpc_policy(sets: list[str]) -> list[TrainStage]:
        """The run's DVMPC baseline (stages/train.py DVMPCStage) on the source views of ``sets``, one stage per
        training seed, added once."""
        if "dvmpc" not in seeds:
            settings = dvmpc_settings(ex["dvmpc"], train)
            seeds["dvmpc"] = []
            for k in range(n_seeds):
                sname = seed_name("dvmpc", k)
                cfg = dict(settings, **({"seed": int(settings.get("seed") or 0) + k} if k else {}))
                st = DVMPCStage(out / "train" / sname, label=f"train:{sname}",
                                inputs={f"shard:{SOURCE_CAMERA}/{ds}": shard(None, SOURCE_CAMERA, ds) for ds in sets},
                                config={"dvmpc": cfg})
                st.device = device
                policies[sname] = st
                seeds["dvmpc"].append(sname)
        return [policies[n] for n in seeds["dvmpc"]]

    methods, ablation, cond = [], [], None
    variants: dict[str, str] = {}  # Table I[a] variant -> its policy's name
    eval_inputs: dict[str, Input] = {}
    cam_a = cam_c = None
    methods_paper: list[dict] = []
    cam_p = None
    if ex.get("table_a"):
        a = ex["table_a"]
        cam_a = a["eval_camera"]["name"]
        n = a.get("steps")  # the compared policies train equally long
        # the evaluation shards hold off-path views too (the closed-loop predictors' off-path starts,
        # evaluation/predictors.py): table_a.offpath's offsets, else the defaults
        eval_offpath = offpath_render(a.get("offpath") or {})
        train_cam = a.get("train_camera")
        # (the paper's setting: ExAug renders for the evaluation camera; the cross-camera test)
        settings = ([("paper", cam_a, a["eval_camera"])] if a.get("eval_datasets") else []) + \
            ([("cross", train_cam, None)] if train_cam else [])
        tables: dict[str, tuple[list, dict]] = {}
        for setting, tcam, tdict in settings:
            rows, vs = [{"label": TABLE_A_LABEL["random"], "kind": "random"}], {}
            for label, variant, on_source in TABLE_A_METHODS:
                camera = SOURCE_CAMERA if on_source else tcam
                sets = a["imitation_datasets"] if variant == "imitation" else datasets
                name = variant if on_source else f"{variant}-{tcam}"
                rows.append({"label": label, "policies": seeds[policy(name, variant, camera, sets, n,
                                                                      cam=None if on_source else tdict)]})
                vs[variant] = name
            if a.get("offpath"):  # beyond the paper: full ExAug with off-path views of the same renderer
                cam_dict = tdict or next(c for c in target_cameras if c["name"] == tcam)
                name = f"{OFFPATH_VARIANT}-{tcam}"
                rows.append({"label": OFFPATH_LABEL, "policies": seeds[policy(
                    name, "full", f"{tcam}-{OFFPATH_VARIANT}", datasets, n, cam=cam_dict, offpath=a["offpath"])]})
                vs[OFFPATH_VARIANT] = name
            if a.get("oracle") and setting == "paper":  # the bound: trained on the evaluation camera's true views
                name = f"{ORACLE_VARIANT}-{tcam}"
                rows.append({"label": ORACLE_LABEL, "policies": seeds[policy(
                    name, "full", f"{tcam}-true", datasets, n, cam=tdict, true_views=True)]})
                vs[ORACLE_VARIANT] = name
            tables[setting] = (rows, vs)
        methods, variants = tables.get("cross", ([], {}))
        if "paper" in tables:
            methods_paper = tables["paper"][0]
            variants = variants or tables["paper"][1]  # the closed loop drives the cross-camera ones if any
            cam_p = cam_a
            if truth is None:
                raise ValueError("experiment_stages: table_a.eval_datasets needs the truth() shard callback")
            # the evaluation robot's r_s, and the r_s of the conditioning probe (Fig. 6's, by default)
            radii = sorted({float(ex["robot"]["radius"]), *[float(r) for r in
                                                            (ex.get("conditioning") or {}).get("radii", NEAR_RADII)]})
            for ds in a["eval_datasets"]:
                eval_inputs[f"eval_p:{ds.name}"] = truth(a["eval_camera"], cam_a, ds, radii, offpath=eval_offpath)
        if not train_cam:
            cam_a = None
        if ex.get("dvmpc") is not None:  # the DVMPC baseline (stages/train.py DVMPCStage), after IL as in the paper
            dvmpc_policy(a["imitation_datasets"])
            for rows in (methods, methods_paper):
                if rows:
                    rows.insert(2, {"label": TABLE_A_LABEL["dvmpc"], "policies": seeds["dvmpc"]})
            variants["dvmpc"] = "dvmpc"
        if train_cam:
            for ds in datasets:
                eval_inputs[f"eval_a:{ds}"] = shard(a["eval_camera"], f"{cam_a}-{OFFPATH_VARIANT}", ds,
                                                    offpath=eval_offpath)
        if ex.get("conditioning"):
            # the probe: the cross-camera table's full ExAug when the run has it, else the paper setting's
            c = ex["conditioning"]
            pcam, pdict = (train_cam, None) if train_cam else (cam_p, a["eval_camera"])
            probe = seeds[f"full-{pcam}"]
            if c.get("steps") or c.get("dataset_weights"):
                probe = seeds[policy(f"full-{pcam}-conditioning", "full", pcam, datasets,
                                     c.get("steps") or n, c.get("dataset_weights"), cam=pdict)]
            # every training seed of the probe policy is probed (Fig. 6 with an interval over seeds)
            cond = {"radii": c["radii"], "w_limits": c["w_limits"], "policies": probe}
            if not train_cam:
                cond["shards"] = "eval_p:"  # probed on the true views (default: the cross-camera shards)
    if ex.get("table_c"):
        c = ex["table_c"]
        cam_c = c["eval_camera"]["name"]
        for sub in c["subsets"]:
            tag = "+".join(sub)
            ablation.append({"datasets": list(sub), "policies": seeds[policy(f"full-{c['train_camera']}-{tag}", "full",
                                                                             c["train_camera"], sub)]})
        if c.get("true_views"):
            cam_c = cam_p  # scored on table_a's true views (eval_p:), as the paper's Table I[c]
        else:
            for ds in datasets:
                eval_inputs[f"eval_c:{ds}"] = shard(c["eval_camera"], cam_c, ds)
    inputs = dict(eval_inputs)
    for name, st in policies.items():
        inputs[f"policy:{name}"] = Input(st.out, producer=st)
    closed = []
    if ex.get("closed_loop"):
        cl_variants = dict(variants)
        tr = ex["closed_loop"].get("train")
        if tr:  # the closed loop's own training: each learned row again, for its steps on its datasets
            for v in ex["closed_loop"]["policies"]:
                if v == "dvmpc":
                    continue  # DVMPC trains on GS's source views in phases of its own (experiments.dvmpc)
                sp = specs[variants[v]]
                cl_variants[v] = closed_loop_policy(variants[v], sp["variant"], sp["camera"], sp["sets"], tr,
                                                    ex["closed_loop"]["file"], "experiments.closed_loop.train.datasets",
                                                    cam=sp["cam"], offpath=sp["offpath"], true_views=sp["true_views"])
        closed = table_a_closed_loop_stages(ex["closed_loop"], out, cl_variants, policies)
    if ex.get("closed_loops"):
        # Table I[a]'s step count and imitation datasets when the run has it, so the policies are shared
        n_a = ex["table_a"].get("steps") if ex.get("table_a") else None
        il_sets = ex["table_a"]["imitation_datasets"] if ex.get("table_a") else \
            [d for d in datasets if d == "gs"] or list(datasets)

        def cl_policy(spec: dict, tr: dict | None = None) -> list[TrainStage]:
            """The TrainStages of a policy spec, one per training seed (seed 0 first); with ``tr``
            ({steps, datasets}) the policy trained for the closed loop on those datasets only."""
            variant = spec["variant"]
            if variant == "dvmpc":
                if ex.get("dvmpc") is None:
                    raise ManifestError(next(iter(ex["closed_loops"].values()))["file"], "experiments.closed_loops",
                                        "a pair's policy is dvmpc: expected experiments.dvmpc (its settings)")
                return dvmpc_policy(il_sets)  # Table I[a]'s when the run has one
            camera = spec["camera"] or SOURCE_CAMERA
            sets = il_sets if variant == "imitation" else datasets
            oracle = variant == ORACLE_VARIANT  # full ExAug on the camera's true views (table_a.oracle's row)
            kw = {"cam": next(c for c in target_cameras if c["name"] == camera), "true_views": True} if oracle else {}
            tv = (f"{camera}-true",) if oracle else (camera,)
            if tr:
                name = closed_loop_policy(policy_name(spec), "full" if oracle else variant, *tv, sets, tr,
                                          next(iter(ex["closed_loops"].values()))["file"],
                                          "experiments.closed_loops.train.datasets", **kw)
            else:
                name = policy(policy_name(spec), "full" if oracle else variant, *tv, sets, n_a, **kw)
            return [policies[n] for n in seeds[name]]

        closed += named_closed_loops_stages(ex["closed_loops"], out, cl_policy, target_cameras,
                                      next(iter(ex["closed_loops"].values()))["file"])
    if not (ex.get("table_a") or ex.get("table_c")):  # a closed-loop-only run: no offline tables
        return [*policies.values(), *closed]
    cl_methods, cl_kinds = [], []
    if ex.get("closed_loop") and ex.get("table_a"):
        cl_kinds = list(Settings.from_json(split_nav_settings(ex["closed_loop"]["settings"])[0]).kinds)
        # the closed loop's own policies scored offline too: its predictor ranks (stages/closed_loop.py)
        for v in ex["closed_loop"]["policies"]:
            cl_methods.append({"label": v, "policies": seeds[cl_variants[v]]})
            for sname in seeds[cl_variants[v]]:
                inputs[f"policy:{sname}"] = Input(policies[sname].out, producer=policies[sname])
    robot = ex["robot"]
    evaluate = EvaluateStage(
        out / "eval", inputs=inputs, label="evaluate",
        config={"robot": {"name": robot["name"], "radius": robot["radius"], "w_max": robot["w_max"]},
                "methods": methods, "ablation": ablation, "conditioning": cond,
                "settings": dict(ex.get("evaluate") or {}), "camera_a": cam_a, "camera_c": cam_c,
                **({"table_c_true_views": True} if (ex.get("table_c") or {}).get("true_views") else {}),
                **({"methods_paper": methods_paper, "camera_paper": cam_p} if methods_paper else {}),
                **({"closed_loop_methods": cl_methods, "closed_loop_datasets": cl_kinds} if cl_methods else {})})
    if cl_methods:
        nav = {st.config.get("controller") == "policy" and st.out.name: st for st in closed if st.name == "navigate"}
        ranks = PredictorRanksStage(out / "closed_loop" / "predictors", label="closed-loop-predictors",
                                    inputs={"eval": Input(evaluate.out, producer=evaluate),
                                            **{f"navigate:{m['label']}": Input(nav[m["label"]].out,
                                                                                producer=nav[m["label"]])
                                               for m in cl_methods}},
                                    config={"rows": [m["label"] for m in cl_methods]})
        closed.append(ranks)
    return [*policies.values(), evaluate, *closed]


def table_a_closed_loop_stages(cl: dict, out: Path, variants: dict[str, str],
                               policies: dict[str, TrainStage]) -> list[Stage]:
    """The closed-loop stages of ``experiments.closed_loop``: maps, then one trial set per policy
    (a Table I[a] variant's trained run folder) and per built-in controller, under OUT/closed_loop/."""
    inputs = {}
    for v in cl["policies"]:
        st = policies[variants[v]]
        inputs[v] = Input(st.out, producer=st)  # the run folder: the runner checks its report
    try:
        return closed_loop_stages(out / "closed_loop", inputs, str(cl["robot"]), str(cl["camera"]),
                                  settings=cl["settings"], baselines=tuple(cl["baselines"]))
    except (TypeError, ValueError) as e:  # an unknown Settings field, a bad NavSettings value
        raise ManifestError(cl["file"], "experiments.closed_loop.settings", str(e)) from None


#: params.train keys that DVMPC inherits (same meaning in both trainers).
SHARED_TRAIN_KEYS = ("image_size", "n_steps", "seed", "holdout", "max_points", "workers")


def dvmpc_settings(dvmpc: dict, train: dict) -> dict:
    """experiments.dvmpc over the shared keys of params.train."""
    cfg = {k: train[k] for k in SHARED_TRAIN_KEYS if train.get(k) is not None}
    cfg.update(dvmpc or {})
    return cfg
