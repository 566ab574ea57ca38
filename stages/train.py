"""The trainers inside a run: ``TrainStage`` (one policy), ``DVMPCStage`` (the DVMPC baseline,
trained like the other policies) and ``EvaluateStage`` (the tables).

The trainer (``exaug/trainer``) is a separate consumer of shards; these stages only
let ``exaug run`` schedule it like any other stage: fingerprinted (a policy is
retrained only when its shards or settings change), resumable (a killed training
continues from its last checkpoint, kept in the stage's partial folder), published
atomically.  Shard paths are inputs, never config, so moving a run folder keeps the
cache valid.  Which policies a run trains, and how: the experiments layer
(:mod:`exaug.experiments.planner`).

DVMPC (``experiments.dvmpc``) trains on the *source* views of
``experiments.table_a.imitation_datasets`` (the paper: raw GS images, "since sharing
heterogeneous data leads to worse performance"), with the settings of
:func:`exaug.experiments.planner.dvmpc_settings`.  Its resume: checkpoints live in the
partition's state folder, so a killed run continues in the phase it was in.

Outputs::

    OUT/train/<name>/      the trainer's run folder (model.pt, metrics.jsonl, train.json, ...)
    OUT/train/dvmpc/       model.pt of kind dvmpc, metrics.jsonl, fidelity.json, predictions.png, train.json
    OUT/eval/              tables.md, tables.json (Table I[a] and I[c] beside the paper's),
                           conditioning.png
"""

from __future__ import annotations

import json
import shutil
from functools import partial
from pathlib import Path

from exaug.pipeline.runner import PartResult, Stage


class TrainStage(Stage):
    """One policy.  ``inputs``: ``shard:<camera>/<dataset>`` -> shard stores.
    ``config``: {"variant", "train": trainer settings (no paths), "weights": {input: weight}}."""

    name = "train"
    version = "2"  # threads default to the process's cores; the run folder records mask.png, conditioning
    device = "cpu"  # not fingerprinted: where training runs does not change what it learns

    def partitions(self):
        return ["policy"]

    def _trainer_config(self) -> dict:
        cfg = dict(self.config["train"])
        cfg["variant"] = self.config["variant"]
        cfg["name"] = self.out.name
        cfg.setdefault("device", self.device)
        cfg["shards"] = [{"path": str(inp.path), "weight": self.config.get("weights", {}).get(k, 1.0)}
                         for k, inp in sorted(self.inputs.items())]
        return cfg

    def process(self, key, work):
        from exaug.trainer.train import train  # lazy: loads torch

        # Training resumes from the checkpoints of the partition's state folder, which survives a
        # killed run of the same fingerprint (work does not).
        run = train(self._trainer_config(), run_dir=self.state_dir(key), progress=True)
        for p in sorted(run.iterdir()):
            if p.name == "checkpoints":
                continue  # the final model is model.pt; intermediate checkpoints stay behind
            shutil.copy2(p, work / p.name)
        summary = json.loads((work / "train.json").read_text())
        return PartResult(counts={"items_in": 1, "items_out": 1},
                          extra={"steps": summary["steps"], "steps_per_s": summary["steps_per_s"]})

    def finalize(self, results, parts, final):
        for p in sorted(parts["policy"].iterdir()):
            if not p.name.startswith("_"):
                shutil.move(str(p), final / p.name)
        return {"train": results["policy"].extra}


class DVMPCStage(TrainStage):
    """``inputs``: ``shard:source/<dataset>`` -> source-view shard stores; ``config``: {"dvmpc": settings}."""

    version = "dvmpc-1"

    def _trainer_config(self) -> dict:
        cfg = dict(self.config["dvmpc"])
        cfg["name"] = self.out.name
        cfg.setdefault("device", self.device)
        cfg["shards"] = [{"path": str(inp.path)} for _, inp in sorted(self.inputs.items())]
        return cfg

    def process(self, key, work):
        from exaug.trainer.dvmpc.train import train_dvmpc  # lazy: loads cv2, numcodecs, torch, zarr

        run = train_dvmpc(self._trainer_config(), run_dir=self.state_dir(key), progress=True)
        for p in sorted(run.iterdir()):
            if p.name != "checkpoints":
                shutil.copy2(p, work / p.name)
        s = json.loads((work / "train.json").read_text())
        return PartResult(counts={"items_in": 1, "items_out": 1},
                          extra={"steps": s["steps"], "steps_per_s": s["steps_per_s"], "fidelity": s["fidelity"]})


class EvaluateStage(Stage):
    """Offline evaluation on the held-out robot and cameras: Table I[a], Table I[c], conditioning.

    ``inputs``: ``policy:<name>`` -> TrainStage outputs, ``eval_a:<dataset>`` and
    ``eval_c:<dataset>`` -> evaluation shards (the held-out cameras).  ``config``:
    {"robot": dict, "methods": [{label, policy|kind}], "ablation": [{datasets, policy}],
    "conditioning": {policy, radii, w_limits}, "settings": evaluate settings}.
    """

    name = "evaluate"
    version = "3"  # the closed-loop predictors (evaluation/predictors.py) beside Table I[a]

    def partitions(self):
        return ["tables"]

    def _shards(self, prefix: str) -> list[str]:
        return [str(v.path) for k, v in sorted(self.inputs.items()) if k.startswith(prefix)]

    def _run(self, name: str) -> str:
        return str(self.inputs[f"policy:{name}"].path)

    def process(self, key, work):
        from exaug.evaluation.predictors import closed_loop_predictors  # lazy: loads torch
        from exaug.trainer.evaluate import evaluate as evaluate_tables
        from exaug.trainer.evaluate import render_tables

        # Table I[a]'s methods also get the closed-loop predictors (Table I[c]'s rows do not)
        evaluate = partial(evaluate_tables, predictors=closed_loop_predictors)
        from exaug.trainer.scene import WorldCache  # lazy: loads zarr, open3d

        worlds = WorldCache()  # both tables judge collisions in the same true worlds: sample each once

        c = self.config

        def rows(spec):
            return [dict(m) if "kind" in m else {"label": m["label"], "runs": [self._run(n) for n in m["policies"]]}
                    for m in spec]

        common = dict(c["settings"], robot=c["robot"])
        methods = rows(c["methods"])
        cond = c.get("conditioning")
        cond_on = (cond or {}).get("shards", "eval_a:")
        cond_cfg = {k: v for k, v in cond.items() if k not in ("policies", "shards")} if cond else None
        if cond:
            cond_cfg["runs"] = [self._run(n) for n in cond["policies"]]
        res_p = res_a = res_c = None
        if c.get("methods_paper"):
            # every episode of an evaluation dataset is held out: its worlds trained no policy
            res_p = evaluate(dict(common, out=str(work / "p"), shards=self._shards("eval_p:"), split="all",
                                  methods=rows(c["methods_paper"]),
                                  conditioning=cond_cfg if cond_on == "eval_p:" else None), worlds=worlds)
        if self._shards("eval_a:"):
            res_a = evaluate(dict(common, out=str(work / "a"), shards=self._shards("eval_a:"), methods=methods,
                                  conditioning=cond_cfg if cond_on == "eval_a:" else None), worlds=worlds)
        ablation = [{"datasets": a["datasets"], "runs": [self._run(n) for n in a["policies"]]} for a in c["ablation"]]
        if ablation and c.get("table_c_true_views"):
            res_c = evaluate_tables(dict(common, out=str(work / "c"), shards=self._shards("eval_p:"), split="all",
                                  dataset_ablation=ablation), worlds=worlds)
        elif self._shards("eval_c:"):
            res_c = evaluate_tables(dict(common, out=str(work / "c"), shards=self._shards("eval_c:"),
                                  dataset_ablation=ablation), worlds=worlds)
        if c.get("closed_loop_methods"):
            # the closed loop's own policies on the evaluation shards of its world kinds
            prefix = "eval_p:" if c.get("methods_paper") else "eval_a:"
            kinds = set(c.get("closed_loop_datasets") or [])
            shards = [str(v.path) for k, v in sorted(self.inputs.items())
                      if k.startswith(prefix) and (not kinds or k[len(prefix):] in kinds)] or self._shards(prefix)
            res_cl = evaluate(dict(common, out=str(work / "cl"), shards=shards, split="all" if prefix == "eval_p:"
                                   else common.get("split", "test"), methods=rows(c["closed_loop_methods"])),
                              worlds=worlds)
        result = dict(res_a) if res_a else dict(res_p, table_a=[], shards=[], significance_a=[])
        if c.get("closed_loop_methods"):
            result["closed_loop_predictors"] = {"shards": res_cl["shards"], "rows": res_cl["table_a"]}
        result.pop("conditioning", None)
        for res in (res_a, res_p):
            if res and res.get("conditioning"):
                result["conditioning"] = dict(res["conditioning"])
                if result["conditioning"].get("plot"):
                    # the copy beside tables.json (below), not the work folder's, which is removed
                    result["conditioning"]["plot"] = "conditioning.png"
        result["table_c"] = res_c["table_c"] if res_c else []
        result["significance_c"] = res_c["significance_c"] if res_c else []
        result["shards_table_c"] = res_c["shards"] if res_c else []
        cameras = {"table_a": c.get("camera_a"), "table_c": c.get("camera_c")}
        if res_p:
            from exaug.pipeline.stores import ShardStore  # lazy: loads zarr

            cameras["table_a_paper"] = c.get("camera_paper")
            result.update(table_a_paper=res_p["table_a"], shards_table_a_paper=res_p["shards"],
                          significance_a_paper=res_p["significance_a"],
                          pcf_source_paper=res_p["pcf_source"], split_paper=res_p["split"],
                          near_obstacle={Path(p).stem: ShardStore(p).attrs.get("near_obstacle")
                                         for p in res_p["shards"]})
        result["cameras"] = cameras
        (work / "tables.json").write_text(json.dumps(result, indent=2))
        (work / "tables.md").write_text(render_tables(result))
        for sub in ("p", "a"):
            if (work / sub / "conditioning.png").is_file():
                shutil.copy2(work / sub / "conditioning.png", work / "conditioning.png")
        for sub in ("p", "a", "c", "cl"):
            if (work / sub).is_dir():
                shutil.rmtree(work / sub)
        n_items = len(methods) + len(ablation) + len(c.get("methods_paper") or [])
        return PartResult(counts={"items_in": n_items, "items_out": n_items})

    def finalize(self, results, parts, final):
        for p in sorted(parts["tables"].iterdir()):
            if not p.name.startswith("_"):
                shutil.move(str(p), final / p.name)
        return {}
