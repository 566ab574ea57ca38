"""The paper's experiments as stages: a run manifest's ``experiments`` section (validated by
:mod:`exaug.experiments.schemas`) -> the train, evaluate and closed-loop stages of its plan
(Table I[a], I[c], Fig. 6, the single closed loop; the named closed loops:
:mod:`exaug.experiments.closed_loops`).  The stage configs it writes are fingerprinted: a change
here that changes one retrains or re-evaluates.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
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


def offpath_render(off: dict, approach: bool = True) -> dict:
    """The render stage's ``offpath`` config of a ``table_a.offpath`` mapping (its near-contact
    ``approach`` views where set and ``approach``; the evaluation's off-path starts leave them out)."""
    off = {**OFFPATH_DEFAULTS, **off}
    out = {"lateral": float(off["lateral"]), "yaw": float(off["yaw"]), "seed": int(off["seed"])}
    if approach and off["approach"] > 0:
        out.update(approach=float(off["approach"]), approach_gap=[float(g) for g in off["approach_gap"]],
                   approach_cone=float(off["approach_cone"]), approach_reach=float(off["approach_reach"]))
    return out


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


#: Table I[a]'s rows beyond the compared methods, each a config entry: (variant: the ``table_a``
#: key that adds the row and the prefix of its policy's name; row label; the suffix of the camera
#: name its shards are kept under; the settings it is in).  Both train full ExAug for the setting's
#: camera: ``offpath`` with off-path views of the same renderer (beyond the paper, shards
#: ``<camera>-offpath``), ``oracle`` on the evaluation camera's true views (the bound; only in the
#: paper's setting, where ExAug trains for the evaluation camera itself; shards ``<camera>-true``).
TABLE_A_EXTRA_ROWS = (
    (OFFPATH_VARIANT, OFFPATH_LABEL, OFFPATH_VARIANT, ("paper", "cross")),
    (ORACLE_VARIANT, ORACLE_LABEL, "true", ("paper",)),
)


def experiment_stages(ex: dict, out: Path, datasets: list[str], target_cameras: list[dict], train: dict,
                      shard: Callable[..., Input], device: str = "cpu",
                      truth: Callable[..., Input] | None = None) -> list[Stage]:
    """The train and evaluate stages of a run manifest's ``experiments`` (Table I[a], I[c], Fig. 6).

    ``shard(camera, camera_name, dataset[, offpath=])`` returns the shard input of ``dataset``
    rendered for ``camera`` (None: the dataset's source camera), adding its render stage to the
    plan once.  ``truth(camera, camera_name, dataset_manifest, radii[, offpath=])`` returns the
    true-view shard input of a held-out dataset (``table_a.eval_datasets``) seen by ``camera``
    (stages/truth_views.py).  ``train`` is ``params.train`` (validated by the trainer); ``device``
    where training runs.

    Table I[a] has up to two settings.  The paper's (``eval_datasets``): ExAug (full, wo geo.)
    trains on shards rendered for the evaluation camera itself, wo aug. and imitation learning on
    the source views, all are scored on the evaluation camera's true views of held-out worlds.
    The cross-camera robustness test (``train_camera``): ExAug trains for another camera and is
    scored through the evaluation camera's renders of the training datasets' held-out episodes.

    The experiments are planned in a fixed order (Table I[a], I[c], the single closed loop, the
    named closed loops): ``shard`` and ``truth`` add their stages to the plan in the order they are
    first asked for, and the stages' order is part of the plan."""
    run = _Run(ex, out, datasets, target_cameras, train, shard, truth, device)
    eval_inputs: dict[str, Input] = {}
    table_a = _table_a(run, ex["table_a"], eval_inputs) if ex.get("table_a") else _TableA()
    ablation: list[dict] = []
    cam_c = None
    if ex.get("table_c"):
        ablation, cam_c = _table_c(run, ex["table_c"], table_a.cam_p, eval_inputs)
    # the evaluation scores the policies planned so far; the closed loops' retrained ones are added
    # only where the evaluation scores them too (_closed_loop_methods)
    inputs = dict(eval_inputs)
    for name, st in run.stages.items():
        inputs[f"policy:{name}"] = Input(st.out, producer=st)
    closed: list[Stage] = []
    cl_variants: dict[str, str] = {}
    if ex.get("closed_loop"):
        cl_variants = _closed_loop_variants(run, ex["closed_loop"], table_a.variants)
        closed = table_a_closed_loop_stages(ex["closed_loop"], out, cl_variants, run.stages)
    if ex.get("closed_loops"):
        closed += _named_closed_loops(run)
    if not (ex.get("table_a") or ex.get("table_c")):  # a closed-loop-only run: no offline tables
        return [*run.stages.values(), *closed]
    cl_methods: list[dict] = []
    cl_kinds: list[str] = []
    if ex.get("closed_loop") and ex.get("table_a"):
        cl_methods, cl_kinds = _closed_loop_methods(run, ex["closed_loop"], cl_variants, inputs)
    evaluate = _evaluate_stage(run, inputs, table_a, ablation, cam_c, cl_methods, cl_kinds)
    if cl_methods:
        closed.append(_predictor_ranks(out, evaluate, closed, cl_methods))
    return [*run.stages.values(), evaluate, *closed]


@dataclass
class _Run:
    """What a run's experiments are planned from, and the training stages planned so far.

    A policy is trained once however many tables use it (by name: the naming Table I[a] uses, so
    that its rows, Fig. 6's probe and the closed loops share policies); ``stages`` keeps the
    training stages in the order they were first asked for, which is their order in the plan."""

    ex: dict
    out: Path
    datasets: list[str]
    target_cameras: list[dict]
    train: dict
    shard: Callable[..., Input]
    truth: Callable[..., Input] | None
    device: str
    #: a training seed's name -> its TrainStage (or DVMPCStage), in plan order
    stages: dict[str, Stage] = field(default_factory=dict)
    #: a policy's name -> the names of its training seeds (itself first)
    seeds: dict[str, list[str]] = field(default_factory=dict)
    #: a policy's name -> what it trains on (the closed loop retrains from it)
    specs: dict[str, dict] = field(default_factory=dict)

    @property
    def n_seeds(self) -> int:
        """Training seeds per policy (``experiments.seeds``, default 1)."""
        return int(self.ex.get("seeds") or 1)

    def seed_stages(self, name: str) -> list[Stage]:
        """The training stages of policy ``name``, one per seed (seed 0 first)."""
        return [self.stages[n] for n in self.seeds[name]]

    def policy(self, name: str, variant: str, camera: str, sets: list[str], steps: int | None = None,
               dataset_weights: dict | None = None, cam: dict | None = None, offpath: dict | None = None,
               true_views: bool = False) -> str:
        """Add the training seeds (the run's ``seeds``) of one policy, once; its name.

        ``variant`` the trainer's; ``camera`` the name its shards are rendered under (``cam``: that
        camera's manifest, default the target camera of that name); ``sets`` the datasets it trains
        on; ``steps`` (default params.train's) and ``dataset_weights`` (default the run's).
        ``offpath`` (table_a.offpath): the shards also hold off-path views, the training uses them.
        ``true_views`` (the oracle): the shards are ``cam``'s true views of the datasets' worlds."""
        if name not in self.stages:
            self.specs[name] = {"variant": variant, "camera": camera, "sets": list(sets), "cam": cam,
                                "offpath": offpath, "true_views": true_views}
            dw = (self.ex.get("dataset_weights") or {}) if dataset_weights is None else dataset_weights
            cam = cam or next((c for c in self.target_cameras if c["name"] == camera), None)
            inputs, weights = self._shard_inputs(camera, sets, cam, dw, offpath, true_views)
            self.seeds[name] = []
            for k in range(self.n_seeds):
                cfg = {"variant": variant, "train": self._train_settings(k, steps, offpath)}
                if weights:
                    cfg["weights"] = weights
                sname = seed_name(name, k)
                self._add_seed(name, sname, TrainStage(self.out / "train" / sname, inputs=inputs, config=cfg,
                                                       label=f"train:{sname}"))
        return name

    def _shard_inputs(self, camera: str, sets: list[str], cam: dict | None, dw: dict, offpath: dict | None,
                      true_views: bool) -> tuple[dict[str, Input], dict[str, float]]:
        """A policy's shard inputs (``shard:<camera>/<dataset>`` per dataset of ``sets``: rendered
        for ``cam``, with off-path views when ``offpath``, or its true views) and the mixing
        weights ``dw`` gives them (only the datasets it names)."""
        inputs: dict[str, Input] = {}
        weights: dict[str, float] = {}
        for ds in sets:
            key = f"shard:{camera}/{ds}"
            if true_views:
                inputs[key] = self.truth(cam, cam["name"], ds, [])
            elif offpath:
                inputs[key] = self.shard(cam, camera, ds, offpath=offpath)
            else:
                inputs[key] = self.shard(cam, camera, ds)
            if ds in dw:
                weights[key] = float(dw[ds])
        return inputs, weights

    def _train_settings(self, k: int, steps: int | None, offpath: dict | None) -> dict:
        """params.train for training seed ``k``: with ``steps`` when given, params.train.seed + k
        for k > 0, and table_a.offpath's trainer settings when ``offpath``."""
        base_seed = int(self.train.get("seed") or 0)
        return dict(self.train, **({"steps": steps} if steps else {}), **({"seed": base_seed + k} if k else {}),
                    **(offpath_train(offpath) if offpath else {}))

    def _add_seed(self, name: str, sname: str, st: Stage) -> None:
        """Add training stage ``st`` as seed ``sname``, the next training seed of policy ``name``;
        it runs on the run's device."""
        st.device = self.device
        self.stages[sname] = st
        self.seeds[name].append(sname)

    def retrain(self, name: str, variant: str, camera: str, sets: list[str], tr: dict, file, key: str,
                cam: dict | None = None, offpath: dict | None = None, true_views: bool = False) -> str:
        """Policy ``name`` trained again for a closed loop (``tr``: {steps, datasets}, validated by
        the manifest): ``tr``'s steps on those of ``sets`` it names, equal weights; its name.  A
        ManifestError (``file``, ``key``) when ``tr`` names none of ``sets``."""
        kept = [d for d in sets if d in tr["datasets"]]
        if not kept:
            raise ManifestError(file, key, f"the {variant} policy trains on {', '.join(sets)}: expected one of them")
        return self.policy(f"{name}-closed-loop", variant, camera, kept, int(tr["steps"]), {}, cam=cam,
                           offpath=offpath, true_views=true_views)

    def dvmpc(self, sets: list[str]) -> list[Stage]:
        """The run's DVMPC baseline (stages/train.py DVMPCStage) on the source views of ``sets``, one
        stage per training seed, added once."""
        if "dvmpc" not in self.seeds:
            settings = dvmpc_settings(self.ex["dvmpc"], self.train)
            self.seeds["dvmpc"] = []
            for k in range(self.n_seeds):
                sname = seed_name("dvmpc", k)
                cfg = dict(settings, **({"seed": int(settings.get("seed") or 0) + k} if k else {}))
                self._add_seed("dvmpc", sname, DVMPCStage(
                    self.out / "train" / sname, label=f"train:{sname}",
                    inputs={f"shard:{SOURCE_CAMERA}/{ds}": self.shard(None, SOURCE_CAMERA, ds) for ds in sets},
                    config={"dvmpc": cfg}))
        return self.seed_stages("dvmpc")


@dataclass
class _TableA:
    """What Table I[a] gives the evaluation and the closed loop (empty without ``table_a``)."""

    #: the cross-camera table's rows ({label, policies} or the random row)
    methods: list[dict] = field(default_factory=list)
    #: the paper setting's rows
    methods_paper: list[dict] = field(default_factory=list)
    #: a row's variant -> its policy's name (the cross-camera table's when the run has it)
    variants: dict[str, str] = field(default_factory=dict)
    #: the evaluation camera's name in the cross-camera setting (None without it)
    cam_a: str | None = None
    #: the evaluation camera's name in the paper setting (None without it)
    cam_p: str | None = None
    #: Fig. 6's conditioning probe (the evaluation config's ``conditioning``), None without one
    cond: dict | None = None


def _table_a(run: _Run, a: dict, eval_inputs: dict[str, Input]) -> _TableA:
    """Table I[a]'s policies, rows and evaluation shards (added to ``eval_inputs``: ``eval_p:`` the
    true views of the held-out datasets, ``eval_a:`` the evaluation camera's renders of the
    training datasets), the DVMPC row, and Fig. 6's conditioning probe."""
    cam_a = a["eval_camera"]["name"]
    n = a.get("steps")  # the compared policies train equally long
    # the evaluation shards hold off-path views too (the closed-loop predictors' off-path starts,
    # evaluation/predictors.py): table_a.offpath's offsets, else the defaults
    eval_offpath = offpath_render(a.get("offpath") or {}, approach=False)
    train_cam = a.get("train_camera")
    # (the paper's setting: ExAug renders for the evaluation camera; the cross-camera test)
    settings = ([("paper", cam_a, a["eval_camera"])] if a.get("eval_datasets") else []) + \
        ([("cross", train_cam, None)] if train_cam else [])
    tables = {}
    for setting, tcam, tdict in settings:
        tables[setting] = _table_a_rows(run, a, setting, tcam, tdict, n)
    res = _TableA()
    res.methods, res.variants = tables.get("cross", ([], {}))
    if "paper" in tables:
        res.methods_paper = tables["paper"][0]
        res.variants = res.variants or tables["paper"][1]  # the closed loop drives the cross-camera ones if any
        res.cam_p = cam_a
        if run.truth is None:
            raise ValueError("experiment_stages: table_a.eval_datasets needs the truth() shard callback")
        # the evaluation robot's r_s, and the r_s of the conditioning probe (Fig. 6's, by default)
        radii = sorted({float(run.ex["robot"]["radius"]),
                        *[float(r) for r in (run.ex.get("conditioning") or {}).get("radii", NEAR_RADII)]})
        for ds in a["eval_datasets"]:
            eval_inputs[f"eval_p:{ds.name}"] = run.truth(a["eval_camera"], cam_a, ds, radii, offpath=eval_offpath)
    res.cam_a = cam_a if train_cam else None
    if run.ex.get("dvmpc") is not None:  # the DVMPC baseline (stages/train.py DVMPCStage), after IL as in the paper
        run.dvmpc(a["imitation_datasets"])
        for rows in (res.methods, res.methods_paper):
            if rows:
                rows.insert(2, {"label": TABLE_A_LABEL["dvmpc"], "policies": run.seeds["dvmpc"]})
        res.variants["dvmpc"] = "dvmpc"
    if train_cam:
        for ds in run.datasets:
            eval_inputs[f"eval_a:{ds}"] = run.shard(a["eval_camera"], f"{cam_a}-{OFFPATH_VARIANT}", ds,
                                                    offpath=eval_offpath)
    if run.ex.get("conditioning"):
        res.cond = _conditioning(run, run.ex["conditioning"], a, train_cam, res.cam_p, n)
    return res


def _table_a_rows(run: _Run, a: dict, setting: str, tcam: str, tdict: dict | None,
                  steps: int | None) -> tuple[list[dict], dict[str, str]]:
    """One setting's Table I[a] (``setting`` "paper" or "cross"; ExAug trains for camera ``tcam``,
    ``tdict`` its manifest or None for the target camera of that name): the random row, a row per
    method of TABLE_A_METHODS, then TABLE_A_EXTRA_ROWS' rows ``a`` asks for; (rows, each row's
    variant -> its policy's name)."""
    rows, vs = [{"label": TABLE_A_LABEL["random"], "kind": "random"}], {}
    for label, variant, on_source in TABLE_A_METHODS:
        camera = SOURCE_CAMERA if on_source else tcam
        sets = a["imitation_datasets"] if variant == "imitation" else run.datasets
        name = variant if on_source else f"{variant}-{tcam}"
        rows.append({"label": label, "policies": run.seeds[run.policy(name, variant, camera, sets, steps,
                                                                      cam=None if on_source else tdict)]})
        vs[variant] = name
    for variant, label, views, in_settings in TABLE_A_EXTRA_ROWS:
        if not a.get(variant) or setting not in in_settings:
            continue
        cam = tdict or next(c for c in run.target_cameras if c["name"] == tcam)
        name = f"{variant}-{tcam}"
        kw = {"offpath": a["offpath"]} if variant == OFFPATH_VARIANT else {"true_views": True}
        rows.append({"label": label, "policies": run.seeds[run.policy(
            name, "full", f"{tcam}-{views}", run.datasets, steps, cam=cam, **kw)]})
        vs[variant] = name
    return rows, vs


def _conditioning(run: _Run, c: dict, a: dict, train_cam: str | None, cam_p: str | None,
                  steps: int | None) -> dict:
    """Fig. 6's probe (the evaluation config's ``conditioning``): every training seed of the
    cross-camera table's full ExAug when the run has it, else the paper setting's (probed on its
    true views, ``eval_p:``); a policy of its own when ``c`` sets steps or dataset weights."""
    pcam, pdict = (train_cam, None) if train_cam else (cam_p, a["eval_camera"])
    probe = run.seeds[f"full-{pcam}"]
    if c.get("steps") or c.get("dataset_weights"):
        probe = run.seeds[run.policy(f"full-{pcam}-conditioning", "full", pcam, run.datasets,
                                     c.get("steps") or steps, c.get("dataset_weights"), cam=pdict)]
    # every training seed of the probe policy is probed (Fig. 6 with an interval over seeds)
    cond = {"radii": c["radii"], "w_limits": c["w_limits"], "policies": probe}
    if not train_cam:
        cond["shards"] = "eval_p:"  # probed on the true views (default: the cross-camera shards)
    return cond


def _table_c(run: _Run, c: dict, cam_p: str | None, eval_inputs: dict[str, Input]) -> tuple[list[dict], str | None]:
    """Table I[c]: full ExAug per training-dataset subset; (its ablation rows, the name of the
    camera it is scored on).  Scored on Table I[a]'s true views (camera ``cam_p``, ``eval_p:``)
    with ``true_views``, as the paper's Table I[c], else on the evaluation camera's renders of the
    training datasets (added to ``eval_inputs`` as ``eval_c:``)."""
    cam_c = c["eval_camera"]["name"]
    ablation = []
    for sub in c["subsets"]:
        tag = "+".join(sub)
        ablation.append({"datasets": list(sub), "policies": run.seeds[run.policy(
            f"full-{c['train_camera']}-{tag}", "full", c["train_camera"], sub)]})
    if c.get("true_views"):
        return ablation, cam_p
    for ds in run.datasets:
        eval_inputs[f"eval_c:{ds}"] = run.shard(c["eval_camera"], cam_c, ds)
    return ablation, cam_c


def _closed_loop_variants(run: _Run, cl: dict, variants: dict[str, str]) -> dict[str, str]:
    """``experiments.closed_loop``'s policies: a Table I[a] row's variant -> the policy that drives,
    Table I[a]'s own, or with ``cl.train`` each learned row trained again for its steps on its
    datasets (DVMPC keeps its own: it trains on GS's source views in phases of its own)."""
    cl_variants = dict(variants)
    tr = cl.get("train")
    if tr:
        for v in cl["policies"]:
            if v == "dvmpc":
                continue
            sp = run.specs[variants[v]]
            cl_variants[v] = run.retrain(variants[v], sp["variant"], sp["camera"], sp["sets"], tr, cl["file"],
                                         "experiments.closed_loop.train.datasets", cam=sp["cam"],
                                         offpath=sp["offpath"], true_views=sp["true_views"])
    return cl_variants


def _closed_loops_file(ex: dict):
    """The run manifest file ``experiments.closed_loops`` came from (its errors name it)."""
    return next(iter(ex["closed_loops"].values()))["file"]


def _named_closed_loops(run: _Run) -> list[Stage]:
    """The stages of ``experiments.closed_loops`` (:func:`named_closed_loops_stages`), their
    policies shared with Table I[a] (its step count and imitation datasets when the run has it;
    else imitation learning trains on GS when the run has it, on every dataset if not)."""
    ex = run.ex
    n_a = ex["table_a"].get("steps") if ex.get("table_a") else None
    il_sets = ex["table_a"]["imitation_datasets"] if ex.get("table_a") else \
        [d for d in run.datasets if d == "gs"] or list(run.datasets)
    policy = functools.partial(_named_loop_policy, run, il_sets, n_a)
    return named_closed_loops_stages(ex["closed_loops"], run.out, policy, run.target_cameras, _closed_loops_file(ex))


def _named_loop_policy(run: _Run, il_sets: list[str], steps: int | None, spec: dict,
                       tr: dict | None = None) -> list[Stage]:
    """The TrainStages of a named closed loop's policy spec ({variant, camera}), one per training
    seed (seed 0 first); with ``tr`` ({steps, datasets}) the policy trained for the closed loop on
    those datasets only.  ``oracle`` is full ExAug on the camera's true views (table_a.oracle's row)."""
    variant = spec["variant"]
    if variant == "dvmpc":
        if run.ex.get("dvmpc") is None:
            raise ManifestError(_closed_loops_file(run.ex), "experiments.closed_loops",
                                "a pair's policy is dvmpc: expected experiments.dvmpc (its settings)")
        return run.dvmpc(il_sets)  # Table I[a]'s when the run has one
    camera = spec["camera"] or SOURCE_CAMERA
    sets = il_sets if variant == "imitation" else run.datasets
    oracle = variant == ORACLE_VARIANT
    kw = {"cam": next(c for c in run.target_cameras if c["name"] == camera), "true_views": True} if oracle else {}
    shards = f"{camera}-true" if oracle else camera
    if tr:
        name = run.retrain(policy_name(spec), "full" if oracle else variant, shards, sets, tr,
                           _closed_loops_file(run.ex), "experiments.closed_loops.train.datasets", **kw)
    else:
        name = run.policy(policy_name(spec), "full" if oracle else variant, shards, sets, steps, **kw)
    return run.seed_stages(name)


def _closed_loop_methods(run: _Run, cl: dict, cl_variants: dict[str, str],
                         inputs: dict[str, Input]) -> tuple[list[dict], list[str]]:
    """The single closed loop's own policies scored offline too (their predictor ranks,
    stages/closed_loop.py): (their rows for the evaluation, the world kinds the loop drives in);
    their training seeds are added to the evaluation's ``inputs``."""
    cl_kinds = list(Settings.from_json(split_nav_settings(cl["settings"])[0]).kinds)
    cl_methods = []
    for v in cl["policies"]:
        cl_methods.append({"label": v, "policies": run.seeds[cl_variants[v]]})
        for sname in run.seeds[cl_variants[v]]:
            inputs[f"policy:{sname}"] = Input(run.stages[sname].out, producer=run.stages[sname])
    return cl_methods, cl_kinds


def _evaluate_stage(run: _Run, inputs: dict[str, Input], table_a: _TableA, ablation: list[dict],
                    cam_c: str | None, cl_methods: list[dict], cl_kinds: list[str]) -> EvaluateStage:
    """The one evaluate stage of Table I[a], I[c], Fig. 6 (and the closed loop's offline rows)."""
    ex = run.ex
    robot = ex["robot"]
    return EvaluateStage(
        run.out / "eval", inputs=inputs, label="evaluate",
        config={"robot": {"name": robot["name"], "radius": robot["radius"], "w_max": robot["w_max"]},
                "methods": table_a.methods, "ablation": ablation, "conditioning": table_a.cond,
                "settings": dict(ex.get("evaluate") or {}), "camera_a": table_a.cam_a, "camera_c": cam_c,
                **({"table_c_true_views": True} if (ex.get("table_c") or {}).get("true_views") else {}),
                **({"methods_paper": table_a.methods_paper, "camera_paper": table_a.cam_p}
                   if table_a.methods_paper else {}),
                **({"closed_loop_methods": cl_methods, "closed_loop_datasets": cl_kinds} if cl_methods else {})})


def _predictor_ranks(out: Path, evaluate: EvaluateStage, closed: list[Stage], cl_methods: list[dict]) -> Stage:
    """The stage that ranks the closed loop's policies' offline predictors against how they drove:
    the evaluation's report and each policy's navigate stage (among ``closed``)."""
    nav = {st.config.get("controller") == "policy" and st.out.name: st for st in closed if st.name == "navigate"}
    return PredictorRanksStage(out / "closed_loop" / "predictors", label="closed-loop-predictors",
                               inputs={"eval": Input(evaluate.out, producer=evaluate),
                                       **{f"navigate:{m['label']}": Input(nav[m["label"]].out,
                                                                           producer=nav[m["label"]])
                                          for m in cl_methods}},
                               config={"rows": [m["label"] for m in cl_methods]})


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
