"""``exaug train``: the trainer's command, where a run manifest stands for its train config.

The trainer (:mod:`exaug.trainer.train`) takes a train config and knows nothing of run manifests
or the run's folders; this command resolves a run manifest (``exaug run``'s YAML) into one: its
``params.train``, the shards of its first target camera (``OUT/shards/<camera>/<dataset>.zarr``,
:mod:`exaug.pipeline.layout`) and ``OUT/train/<name>`` as the run folder.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from exaug.pipeline.cliutil import handle_errors, overwrite_option
from exaug.pipeline.layout import shard_path, train_path
from exaug.pipeline.manifests import ManifestError, load_run, read_yaml
from exaug.trainer.train import resolve_config, train


def load_train_config(path: str | Path) -> dict:
    """A train config file, or a run manifest's train config (see the module docstring)."""
    path = Path(path).resolve()
    raw = read_yaml(path)
    if not (isinstance(raw, dict) and "datasets" in raw and "target_cameras" in raw):
        return resolve_config(raw, path.parent, path)
    run = load_run(path)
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
