"""The DAG of a run manifest, and the ``exaug run`` / ``exaug status`` commands.

For every dataset of a run::

    [synth]  -> ingest -> depth -> clouds -> render x target camera
    (generated datasets only)                       \\
                                                     -> train / evaluate (the trainer)

Depth and clouds are camera-independent and computed once per (dataset,
estimator); each target camera only adds a render stage, so adding a camera
(``--camera NEW.yaml`` or ``make shards CAMERA=...``) renders and nothing else.
Output paths (``OUT`` is the run manifest's ``out``)::

    OUT/raw/<dataset>/                       synthetic native-format datasets + _truth/
    OUT/episodes/<dataset>.zarr              exaug.episodes/1
    OUT/depth/<dataset>/<estimator>.zarr     exaug.depth/1
    OUT/clouds/<dataset>/<estimator>.zarr    exaug.clouds/1
    OUT/shards/<camera>/<dataset>.zarr       exaug.shard/1
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import click

from .cliutil import handle_errors, on_error_option, workers_option
from .executors import make_executor
from .manifests import RunManifest, load_run
from .runner import Input, Stage, format_skips, run_stage, summary_table


@dataclass
class Plan:
    run: RunManifest
    stages: list[Stage] = field(default_factory=list)
    shards: dict[tuple[str, str], Path] = field(default_factory=dict)  # (camera, dataset) -> shard


def _params(run: RunManifest, stage: str) -> dict:
    return dict(run.params.get(stage, {}) or {})


def dataset_config(ds) -> dict:
    """What ingest needs of a dataset manifest (all of it is fingerprinted)."""
    return {"format": ds.format, "name": ds.name, "rate": ds.rate, "robot": ds.robot, "camera": ds.camera,
            "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in ds.options.items()}}


def build_plan(run: RunManifest) -> Plan:
    from exaug.stages.clouds import CloudStage
    from exaug.stages.depth import DepthStage
    from exaug.stages.ingest import IngestStage
    from exaug.stages.render import RenderStage
    from exaug.stages.synth import SynthStage

    plan = Plan(run)
    out = run.out
    est = run.depth["estimator"]
    for ds in run.datasets:
        producer = None
        if ds.synth is not None:
            producer = SynthStage(ds.source, params=_params(run, "synth"),
                                  config={"dataset": ds.format, **ds.synth}, label=f"synth:{ds.name}")
            plan.stages.append(producer)
        ingest = IngestStage(out / "episodes" / f"{ds.name}.zarr",
                             inputs={"source": Input(ds.source, producer=producer)},
                             params=_params(run, "ingest"), config=dataset_config(ds), label=f"ingest:{ds.name}")
        ep = Input(ingest.out, producer=ingest)
        depth_inputs = {"episodes": ep}
        if run.depth.get("checkpoint") is not None:
            depth_inputs["checkpoint"] = Input(run.depth["checkpoint"])
        depth = DepthStage(out / "depth" / ds.name / f"{est}.zarr", inputs=depth_inputs,
                           params=_params(run, "depth"),
                           config={"estimator": est, "scale": run.depth.get("scale")}, label=f"depth:{ds.name}")
        dp = Input(depth.out, producer=depth)
        clouds = CloudStage(out / "clouds" / ds.name / f"{est}.zarr", inputs={"episodes": ep, "depth": dp},
                            params=_params(run, "render"), label=f"clouds:{ds.name}")
        plan.stages += [ingest, depth, clouds]
        for cam in run.target_cameras:
            render = RenderStage(out / "shards" / cam["name"] / f"{ds.name}.zarr",
                                 inputs={"episodes": ep, "depth": dp, "clouds": Input(clouds.out, producer=clouds)},
                                 params=_params(run, "render"),
                                 config={"camera": cam, "camera_name": cam["name"]},
                                 label=f"render:{cam['name']}/{ds.name}")
            plan.stages.append(render)
            plan.shards[(cam["name"], ds.name)] = render.out
    return plan


@click.command("run")
@click.argument("run_manifest", type=click.Path(dir_okay=False))
@click.option("--camera", "cameras", multiple=True, type=click.Path(dir_okay=False),
              help="An extra target camera manifest (repeatable): renders shards for it, reusing depth.")
@click.option("--only", multiple=True, help="Run only these stage kinds (e.g. --only ingest).")
@workers_option
@on_error_option
@handle_errors
def run_cmd(run_manifest, cameras, only, workers, on_error):
    """Run the whole DAG of RUN_MANIFEST; finished stages are cache hits."""
    run = load_run(run_manifest, extra_cameras=cameras)
    plan = build_plan(run)
    executor = make_executor(workers)
    outcomes = []
    try:
        for st in plan.stages:
            if only and st.name not in only:
                continue
            outcomes.append(run_stage(st, executor, on_error=on_error))
    finally:
        if outcomes:
            click.echo("\n" + summary_table(outcomes))
            skips = format_skips(outcomes)
            if skips:
                click.echo(skips)
    click.echo(f"\noutputs: {run.out}")
    for (cam, ds), path in plan.shards.items():
        click.echo(f"  shards {cam:<20} {ds:<12} {path}")


@click.command("status")
@click.argument("run_manifest", type=click.Path(dir_okay=False))
@handle_errors
def status_cmd(run_manifest):
    """Which stages of RUN_MANIFEST are done, stale, partially done or missing."""
    run = load_run(run_manifest)
    plan = build_plan(run)
    rows = [("stage", "status", "output")]
    for st in plan.stages:
        rows.append((st.label, st.status(), str(st.out)))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for i, r in enumerate(rows):
        click.echo("  ".join(c.ljust(w) for c, w in zip(r, widths)))
        if i == 0:
            click.echo("  ".join("-" * w for w in widths))
