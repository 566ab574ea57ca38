"""The commands that compose more than one stage or layer (the others live beside their stage).

``exaug render``: a target camera's shards from an episode and a depth store, with the J_geo
clouds computed first (once) when not given: the clouds and render stages, as ``exaug run``
composes them.

``exaug evaluate``: the offline evaluation (:mod:`exaug.trainer.evaluate`) with the closed-loop
predictors of :mod:`exaug.evaluation.predictors` handed in (the trainer imports nothing above it).

``exaug train``: the trainer's command, where a run manifest stands for its train config.  The trainer (:mod:`exaug.trainer.train`) takes a train config and knows nothing of run manifests
or the run's folders; this command resolves a run manifest (``exaug run``'s YAML) into one: its
``params.train``, the shards of its first target camera (``OUT/shards/<camera>/<dataset>.zarr``,
:mod:`exaug.pipeline.layout`) and ``OUT/train/<name>`` as the run folder.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from exaug.evaluation.predictors import closed_loop_predictors
from exaug.experiments.schemas import load_run_manifest
from exaug.pipeline.cliutil import handle_errors, on_error_option, overwrite_option, workers_option
from exaug.pipeline.executors import make_executor
from exaug.pipeline.layout import shard_path, train_path
from exaug.pipeline.manifests import ManifestError, load_camera, read_yaml
from exaug.pipeline.runner import Input, format_skips, format_warnings, run_stage, summary_table
from exaug.stages.clouds import CloudStage
from exaug.stages.render import RenderStage
from exaug.trainer.evaluate import evaluate, load_eval_config
from exaug.trainer.train import resolve_config, train


def load_train_config(path: str | Path) -> dict:
    """A train config file, or a run manifest's train config (see the module docstring)."""
    path = Path(path).resolve()
    raw = read_yaml(path)
    if not (isinstance(raw, dict) and "datasets" in raw and "target_cameras" in raw):
        return resolve_config(raw, path.parent, path)
    run = load_run_manifest(path)
    cfg = dict(run.params.get("train") or {})
    if not run.target_camera_files:
        raise ManifestError(path, "target_cameras", "expected a target camera whose shards to train on")
    cam = run.target_cameras[0].get("name") or run.target_camera_files[0].stem
    cfg.setdefault("shards", [str(shard_path(run.out, cam, d.name)) for d in run.datasets])
    cfg.setdefault("out", str(train_path(run.out, cfg.get("name") or "exaug")))
    return resolve_config(cfg, path.parent, path)


@click.command("train")
@click.argument("config", type=click.Path(dir_okay=False))
@click.option("--out", "out", type=click.Path(file_okay=False), default=None, help="Run folder (overrides 'out').")
@click.option("--steps", type=int, default=None, help="Optimiser steps (overrides 'steps').")
@click.option("--workers", type=int, default=None, help="DataLoader workers (overrides 'workers').")
@click.option("--threads", type=int, default=None,
              help="Intra-op CPU threads (overrides 'threads'; default every core of the process's affinity).")
@click.option("--device", default=None, help="auto | cpu | cuda (overrides 'device').")
@overwrite_option
@handle_errors
def train_cmd(config, out, steps, workers, threads, device, overwrite):
    """Train a policy from a train config (or a run manifest's params.train) on shard stores."""
    cfg = load_train_config(config)
    for k, v in (("steps", steps), ("workers", workers), ("threads", threads), ("device", device)):
        if v is not None:
            cfg[k] = v
    run = train(cfg, run_dir=out, overwrite=overwrite)
    s = json.loads((run / "train.json").read_text())
    click.echo(f"{run}: {s['steps']} steps ({s['variant']}), {s['steps_per_s']:.2f} steps/s, "
               f"final loss {s['final'].get('loss', float('nan')):.4g}", file=sys.stdout)


@click.command("render")
@click.option("--episodes", "episodes", required=True, type=click.Path(file_okay=False),
              help="Episode store (exaug.episodes/1).")
@click.option("--depth", "depth", required=True, type=click.Path(file_okay=False),
              help="Depth store (exaug.depth/1) of those episodes.")
@click.option("--camera", "camera", required=True, type=click.Path(dir_okay=False),
              help="Target camera manifest (YAML).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Shard store to write.")
@click.option("--clouds", "clouds", type=click.Path(file_okay=False),
              help="Clouds store (exaug.clouds/1); default: computed (once) into OUT's folder _clouds/.")
@click.option("--method", type=click.Choice(["paper", "nearest"]), default="paper", show_default=True,
              help="Splatting: the paper's four-corner merge, or a nearest z-buffer.")
@click.option("--depth-scale", type=float, help="Metres per depth unit, for a non-metric depth store.")
@click.option("--device", default="cpu", show_default=True,
              help="Where view synthesis runs: cpu, cuda, cuda:N (not the CPU's bytes to the last bit).")
@workers_option
@on_error_option
@overwrite_option
@handle_errors
def render_cmd(episodes, depth, camera, out, clouds, method, depth_scale, device, workers, on_error, overwrite):
    """Render a target camera's training shards from cached depth (depth is never recomputed)."""
    cam = load_camera(camera)
    shared = {} if depth_scale is None else {"depth_scale": depth_scale}
    params = {"method": method, **shared}
    out = Path(out)
    inputs = {"episodes": Input(Path(episodes)), "depth": Input(Path(depth))}
    executor = make_executor(workers)
    outcomes = []
    if clouds is None:
        dpath = Path(depth)
        cstage = CloudStage(out.parent / "_clouds" / f"{dpath.parent.name}-{dpath.stem}.zarr", inputs=dict(inputs),
                            params=shared, label=f"clouds:{dpath.stem}")
        outcomes.append(run_stage(cstage, executor, on_error=on_error))
        inputs["clouds"] = Input(cstage.out, producer=cstage)
    else:
        inputs["clouds"] = Input(Path(clouds))
    stage = RenderStage(out, inputs=inputs, params=params, config={"camera": cam, "camera_name": cam["name"]},
                        label=f"render:{cam['name']}", device=device)
    outcomes.append(run_stage(stage, executor, on_error=on_error, overwrite=overwrite))
    click.echo(summary_table(outcomes))
    skips = format_skips(outcomes)
    if skips:
        click.echo(skips)
    warnings = format_warnings(outcomes)
    if warnings:
        click.echo(warnings, err=True)
    click.echo(f"shards: {out}")


@click.command("evaluate")
@click.argument("config", type=click.Path(dir_okay=False))
@click.option("--samples", type=int, default=None, help="Evaluation pairs (overrides 'samples').")
@overwrite_option
@handle_errors
def evaluate_cmd(config, samples, overwrite):
    """Evaluate policies offline on held-out shards: Table I[a] (with the closed-loop predictors),
    Table I[c], conditioning plots."""
    cfg = load_eval_config(config)
    if samples is not None:
        cfg["samples"] = samples
    evaluate(cfg, predictors=closed_loop_predictors, overwrite=overwrite)
    click.echo((Path(cfg["out"]) / "tables.md").read_text())
