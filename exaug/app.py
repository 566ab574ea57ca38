"""The DAG of a run manifest, and the ``exaug run`` / ``exaug status`` commands.

For every dataset of a run::

    [synth]  -> ingest -> depth -> clouds -> render x target camera
    (generated datasets only)                       \\
                                                     -> train / evaluate (the trainer)

Depth and clouds are camera-independent and computed once per (dataset,
estimator); each target camera only adds a render stage, so adding a camera
(``--camera NEW.yaml`` or ``make shards CAMERA=...``) renders and nothing else.
Output paths under the run manifest's ``out``: :mod:`exaug.pipeline.layout`.

With an ``experiments`` section the run also trains and evaluates the paper's offline
comparison (Table I[a]: Random, Imitation Learning, ExAug without view augmentation,
without J_geo, full; Table I[c]: dataset subsets; Fig. 6: conditioning) on held-out
episodes seen through held-out cameras by a held-out robot (the Vizbot role).
"Without view augmentation" and imitation learning train on the *source* views: shards
rendered with each dataset's own camera at its own mount (camera name ``source``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import click

from exaug.experiments.schemas import load_run_manifest
from exaug.pipeline.cliutil import handle_errors, on_error_option, overwrite_option, workers_option
from exaug.pipeline.errors import OutputError
from exaug.pipeline.executors import make_executor
from exaug.pipeline.layout import (
    CLOSED_LOOP_TABLES_DIR,
    RUN_CLAIM,
    TABLES_MD,
    closed_loop_dir,
    clouds_path,
    depth_path,
    episodes_path,
    eval_dir,
    pictures_dir,
    shard_path,
    true_views_path,
)
from exaug.pipeline.manifests import ManifestError, RunManifest, validate
from exaug.pipeline.runner import Input, Stage, format_skips, format_warnings, run_stage, summary_table
from exaug.stages.ingest import ingest_options
from exaug.stages.navigate import summary_table as closed_loop_table


@dataclass
class Plan:
    run: RunManifest
    stages: list[Stage] = field(default_factory=list)
    shards: dict[tuple[str, str], Path] = field(default_factory=dict)  # (camera, dataset) -> shard


def _params(run: RunManifest, stage: str) -> dict:
    return dict(run.params.get(stage, {}) or {})


#: Keys of a run manifest's ``params`` that name no stage of their own, and where they belong.
MISPLACED_PARAMS = {
    "clouds": "the J_geo cloud settings are set in params.render (the plan hands them to the clouds stage)",
    "evaluate": "evaluation settings are experiments.evaluate",
    "export": "exaug run writes no exports: run `exaug export --shard SHARD ...`",
}


def check_params(run: RunManifest) -> None:
    """Every key of ``params`` reaches the stage that uses it, or is refused naming the file and key.

    Each stage class validates its own mapping (its ``PARAMS``); ``params.render`` feeds two
    stages (render and clouds), so a key must belong to one of them; ``params.train`` is the
    trainer's, validated by the trainer whether or not the run has experiments."""
    from exaug.stages.clouds import CLOUD_PARAMS  # lazy: the stage modules and the trainer load zarr, torch
    from exaug.stages.depth import DepthStage
    from exaug.stages.ingest import IngestStage
    from exaug.stages.render import RENDER_PARAMS
    from exaug.stages.synth import SynthStage
    from exaug.trainer.train import validate_settings

    for key, why in MISPLACED_PARAMS.items():
        if key in run.params:
            raise ManifestError(run.file, f"params.{key}", f"not a stage with params of its own: {why}")
    schemas = {"synth": SynthStage.PARAMS, "ingest": IngestStage.PARAMS, "depth": DepthStage.PARAMS,
               "render": {**RENDER_PARAMS, **CLOUD_PARAMS}}
    for stage, schema in schemas.items():
        validate(_params(run, stage), schema, run.file, run.file.parent, f"params.{stage}.")
    validate_settings(_params(run, "train"), run.file, "params.train.")
    if run.experiments and run.experiments.get("dvmpc") is not None:
        from exaug.trainer.dvmpc.train import validate_settings as validate_dvmpc  # lazy: loads torch

        validate_dvmpc(run.experiments["dvmpc"], run.file, "experiments.dvmpc.")


def render_params(run: RunManifest, schema: dict) -> dict:
    """The part of ``params.render`` that a stage with params ``schema`` (render or clouds) uses."""
    return {k: v for k, v in _params(run, "render").items() if k in schema}


def dataset_config(ds, lens: str | None = None) -> dict:
    """What ingest needs of a dataset manifest (all of it is fingerprinted); ``lens`` (the run's
    ``lens``) replaces a GS dataset's own."""
    options = dict(ds.options, lens=lens) if lens is not None and ds.format == "gs" else ds.options
    return {"format": ds.format, "name": ds.name, "rate": ds.rate, "robot": ds.robot, "camera": ds.camera,
            "options": ingest_options(options)}


def build_plan(run: RunManifest, device: str = "cpu") -> Plan:
    """Every stage of ``run`` in topological order.  ``device`` is where networks run (depth and
    training) and where the render stages synthesise views: not fingerprinted, since it does not
    change what an output means."""
    from exaug.stages.clouds import CLOUD_PARAMS, CloudStage  # lazy: the stage modules load zarr, torch, cv2
    from exaug.stages.depth import DepthStage
    from exaug.stages.ingest import IngestStage
    from exaug.stages.synth import SynthStage

    check_params(run)
    plan = Plan(run)
    renders: dict[str, tuple[Input, Input, Input]] = {}
    out = run.out
    est = run.depth["estimator"]

    def source_stages(ds, est: str, checkpoint, scale, ep: Input | None = None) -> tuple[Input, Input, Input]:
        """[synth ->] ingest -> depth (``est``) -> clouds of one dataset; (episodes, depth, clouds).
        ``ep``: the dataset's episode store where the run ingests it already."""
        if ep is None:
            producer = None
            if ds.synth is not None:
                producer = SynthStage(ds.source, params=_params(run, "synth"),
                                      config={"dataset": ds.format, **ds.synth, "camera": ds.camera,
                                              "robot": ds.robot},
                                      label=f"synth:{ds.name}")
                plan.stages.append(producer)
            ingest = IngestStage(episodes_path(out, ds.name),
                                 inputs={"source": Input(ds.source, producer=producer)},
                                 params=_params(run, "ingest"), config=dataset_config(ds, run.lens),
                                 label=f"ingest:{ds.name}")
            plan.stages.append(ingest)
            ep = Input(ingest.out, producer=ingest)
        depth_inputs = {"episodes": ep}
        if checkpoint is not None:
            depth_inputs["checkpoint"] = Input(checkpoint)
        depth = DepthStage(depth_path(out, ds.name, est), inputs=depth_inputs,
                           params=_params(run, "depth"),
                           config={"estimator": est, "scale": scale},
                           label=f"depth:{ds.name}")
        depth.device = device
        dp = Input(depth.out, producer=depth)
        clouds = CloudStage(clouds_path(out, ds.name, est), inputs={"episodes": ep, "depth": dp},
                            params=render_params(run, CLOUD_PARAMS), label=f"clouds:{ds.name}")
        plan.stages += [depth, clouds]
        return ep, dp, Input(clouds.out, producer=clouds)

    for ds in run.datasets:
        renders[ds.name] = source_stages(ds, est, run.depth.get("checkpoint"), run.depth.get("scale"))
        for cam in run.target_cameras:
            _render(plan, run, ds.name, renders[ds.name], cam, cam["name"])
    if run.experiments:
        from exaug.experiments.planner import experiment_stages  # lazy: the planner's stages load zarr
        from exaug.stages.truth_views import TruthViewStage

        def shard(camera: dict | None, camera_name: str, dataset: str, offpath: dict | None = None) -> Input:
            return _render(plan, run, dataset, renders[dataset], camera, camera_name, offpath=offpath)

        truths: dict[str, tuple[Input, Input, Input]] = {}

        def truth(camera: dict, camera_name: str, ds, radii: list[float], offpath: dict | None = None) -> Input:
            """The true views of dataset ``ds`` by ``camera`` (its clouds from true depth): a held-out
            dataset manifest, or the name of one of the run's (synthetic) training datasets; with
            ``offpath`` ({lateral, yaw, seed}) its off-path views too."""
            if isinstance(ds, str):  # a training dataset: its episodes are the run's own
                ds = next(d for d in run.datasets if d.name == ds)
                if ds.name not in truths:
                    truths[ds.name] = source_stages(ds, "gt", None, None, ep=renders[ds.name][0])
            if ds.name not in truths:
                truths[ds.name] = source_stages(ds, "gt", None, None)
            ep, dp, cl = truths[ds.name]
            path = true_views_path(out, camera_name, ds.name)
            for st in plan.stages:  # one stage per output: the oracle and its closed-loop retraining share it
                if st.name == TruthViewStage.name and st.out == path:
                    if st.config.get("offpath") != offpath or st.config.get("radii") != list(radii):
                        raise ValueError(f"{path}: two true-view shards of different settings")
                    return Input(st.out, producer=st)
            st = TruthViewStage(path,
                                inputs={"episodes": ep, "depth": dp, "clouds": cl},
                                params={k: v for k, v in _params(run, "render").items() if k in TruthViewStage.PARAMS},
                                config={"camera": camera, "camera_name": camera_name, "radii": list(radii),
                                        **({"offpath": dict(offpath)} if offpath else {})},
                                label=f"truth-render:{camera_name}/{ds.name}")
            plan.stages.append(st)
            return Input(st.out, producer=st)

        plan.stages += experiment_stages(run.experiments, run.out, [d.name for d in run.datasets],
                                         run.target_cameras, _params(run, "train"), shard, device=device,
                                         truth=truth)
    for st in plan.stages:
        if st.name == "render":
            st.to_device(device)  # view synthesis too
    add_pictures(plan, run)
    return plan


def add_pictures(plan: Plan, run: RunManifest) -> None:
    """Contact sheets of the target cameras' shards (OUT/pictures/<camera>__<dataset>.png)."""
    from exaug.stages.pictures import PicturesStage  # lazy: loads cv2

    inputs = {}
    for st in plan.stages:
        if st.name == "render" and st.config.get("camera_name") in [c["name"] for c in run.target_cameras]:
            inputs[f"{st.config['camera_name']}__{st.out.stem}"] = Input(st.out, producer=st)
    plan.stages.append(PicturesStage(pictures_dir(run.out), inputs=inputs, label="pictures"))


def _render(plan: Plan, run: RunManifest, ds_name: str, inputs, camera: dict | None, name: str,
            offpath: dict | None = None) -> Input:
    """A render stage for (camera, dataset), added once; ``camera=None`` is the dataset's source camera.
    ``offpath`` (``table_a.offpath``): the shards also hold off-path views (RenderStage)."""
    from exaug.experiments.planner import offpath_render  # lazy: the render stage loads torch
    from exaug.stages.render import RENDER_PARAMS, RenderStage

    key = (name, ds_name)
    for st in plan.stages:
        if st.name == "render" and (st.config.get("camera_name"), st.out.stem) == key:
            return Input(st.out, producer=st)
    ep, dp, cl = inputs
    st = RenderStage(shard_path(run.out, name, ds_name),
                     inputs={"episodes": ep, "depth": dp, "clouds": cl}, params=render_params(run, RENDER_PARAMS),
                     config={"camera": camera, "camera_name": name,
                             **({"offpath": offpath_render(offpath)} if offpath else {})},
                     label=f"render:{name}/{ds_name}")
    plan.stages.append(st)
    plan.shards[key] = st.out
    return Input(st.out, producer=st)


def claim_run_out(run: RunManifest, overwrite: bool) -> None:
    """Record ``run``'s manifest as the owner of its out, or refuse (exit 2) where another run
    manifest owns it: the stages' outputs are named by dataset and camera, not by manifest, so a
    second manifest with the same names would replace the first's shards and policies, each run
    rebuilding what the other wrote.  ``--overwrite`` hands the out over to this manifest."""
    claim = run.out / RUN_CLAIM
    mine = {"manifest": str(run.file)}
    if claim.is_file() and not overwrite:
        try:
            owner = json.loads(claim.read_text()).get("manifest")
        except (OSError, ValueError, AttributeError):
            owner = None
        if owner is not None and owner != mine["manifest"]:
            raise OutputError(f"{run.out} holds the outputs of run manifest {owner}; {run.file} writing there would "
                              "replace them: give it another out, or --overwrite to hand the folder over to it")
    run.out.mkdir(parents=True, exist_ok=True)
    claim.write_text(json.dumps(mine) + "\n")


@click.command("run")
@click.argument("run_manifest", type=click.Path(dir_okay=False))
@click.option("--camera", "cameras", multiple=True, type=click.Path(dir_okay=False),
              help="An extra target camera manifest (repeatable): renders shards for it, reusing depth.")
@click.option("--only", multiple=True, help="Run only these stage kinds (e.g. --only ingest).")
@click.option("--device", default="cpu", show_default=True,
              help="Where the networks run (depth inference, training): cpu, cuda, cuda:N.")
@workers_option
@on_error_option
@overwrite_option
@handle_errors
def run_cmd(run_manifest, cameras, only, device, workers, on_error, overwrite):
    """Run the whole DAG of RUN_MANIFEST; finished stages are cache hits."""
    run = load_run_manifest(run_manifest, extra_cameras=cameras)
    plan = build_plan(run, device=device)
    claim_run_out(run, overwrite)
    executor = make_executor(workers)
    outcomes = []
    try:
        for st in plan.stages:
            if only and st.name not in only:
                continue
            outcomes.append(run_stage(st, executor, on_error=on_error, overwrite=overwrite))
    finally:
        if outcomes:
            click.echo("\n" + summary_table(outcomes))
            skips = format_skips(outcomes)
            if skips:
                click.echo(skips)
            warnings = format_warnings(outcomes)
            if warnings:
                click.echo(warnings, err=True)
    click.echo(f"\noutputs: {run.out}")
    for (cam, ds), path in plan.shards.items():
        if (path / "_stage.json").is_file():
            click.echo(f"  shards    {cam:<20} {ds:<8} {path}")
    pictures = pictures_dir(run.out)
    if (pictures / "_stage.json").is_file():
        click.echo(f"  pictures  {pictures}/*.png  (exaug inspect SHARD --frame K for any other frame)")
    tables = eval_dir(run.out) / TABLES_MD
    if tables.is_file():
        click.echo(f"  tables    {tables}  (and tables.json, conditioning.png)")
    closed = sorted(p.parent for p in closed_loop_dir(run.out).glob("*/summary.json"))
    if closed:
        click.echo(f"  closed loop  {closed_loop_dir(run.out)}/<method>/trials/*/{{birdseye.png,video.mp4}}\n")
        summaries = {p.name: json.loads((p / "summary.json").read_text())["summary"] for p in closed}
        click.echo(closed_loop_table(summaries))
    cl_tables = closed_loop_dir(run.out) / CLOSED_LOOP_TABLES_DIR
    if (cl_tables / "_stage.json").is_file():
        # written by the closed-loop-tables stage (experiments.closed_loops), printed as it is
        click.echo(f"\n  closed-loop tables  {cl_tables}/{TABLES_MD}  (and tables.json, paths_*.png; trials under "
                   f"{closed_loop_dir(run.out)}/<experiment>/<pair>/<method>/trials/)\n")
        click.echo((cl_tables / TABLES_MD).read_text())


@click.command("status")
@click.argument("run_manifest", type=click.Path(dir_okay=False))
@handle_errors
def status_cmd(run_manifest):
    """Which stages of RUN_MANIFEST are done, stale, partially done or missing."""
    run = load_run_manifest(run_manifest)
    plan = build_plan(run)
    rows = [("stage", "status", "output")]
    for st in plan.stages:
        rows.append((st.label, st.status(), str(st.out)))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for i, r in enumerate(rows):
        click.echo("  ".join(c.ljust(w) for c, w in zip(r, widths)))
        if i == 0:
            click.echo("  ".join("-" * w for w in widths))
