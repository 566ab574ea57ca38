"""``exaug depth-train``: train the self-supervised depth network on episode stores.

Training is one long, resumable job rather than a partitioned stage: its state is
``OUT/checkpoint.pt`` (networks, optimiser, step, config), written atomically every
``checkpoint_every`` steps and at the end; ``--resume`` continues it.  ``OUT/train.json``
records the finished run (config, steps, last losses, validation metrics, frames/s).
The checkpoint is what ``exaug depth --estimator selfsup --checkpoint`` reads.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import click

from exaug.pipeline.cliutil import handle_errors, overwrite_option
from exaug.pipeline.errors import StageError
from exaug.pipeline.runner import JobOutput, claim_output


def train_depth(episodes: list[Path], out: Path, resume: bool = False, device: str = "auto", overwrite: bool = False,
                **options) -> dict:
    """Run (or resume) a depth training; returns the summary written to OUT/train.json.

    ``out`` gets the runner's output checks (:func:`~exaug.pipeline.runner.claim_output`): never an
    episode store it reads or a folder holding one, never a folder without this trainer's
    ``checkpoint.pt`` unless ``overwrite`` (which replaces it)."""
    import torch  # lazy: loads torch

    from exaug.depthnet.train import CHECKPOINT, TrainConfig, Trainer  # lazy: loads torch
    from exaug.pipeline.devices import resolve_device  # lazy: loads torch
    from exaug.pipeline.stores import EpisodeStore  # lazy: loads numcodecs, zarr

    if not episodes:
        raise StageError("depth-train needs at least one --episodes store")
    claim_output(JobOutput("depth-train", Path(out), {f"episodes[{i}]": p for i, p in enumerate(episodes)},
                           owns=lambda o: (o / CHECKPOINT).is_file() and not (o / CHECKPOINT).is_symlink()),
                 overwrite)
    first = EpisodeStore(episodes[0])
    h, w = first.data["rgb"].shape[1:3]
    cfg = TrainConfig(episodes=[str(Path(p).resolve()) for p in episodes], width=int(w), height=int(h),
                      **{k: v for k, v in options.items() if v is not None})
    dev = str(resolve_device(device))

    # What the caller asked for must match a resumed checkpoint (a stale preset run is refused).
    require = {"episodes": cfg.episodes, **{k: v for k, v in options.items() if v is not None}}
    trainer = Trainer(cfg, out, device=dev, resume=resume, require=require)
    t0 = time.perf_counter()
    summary = trainer.run()
    model = Path(out) / "model.pt"
    summary = {"config": asdict(trainer.cfg), "device": dev, "threads": torch.get_num_threads(),
               "wall_s": round(time.perf_counter() - t0, 1), "model": str(model),
               "model_bytes": model.stat().st_size if model.is_file() else None,
               "pose_t_init": [float(x) for x in trainer.t_init], **summary}
    (Path(out) / "train.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


@click.command("depth-train")
@click.option("--episodes", "episodes", type=click.Path(path_type=Path), multiple=True,
              help="Episode store(s) (exaug.episodes/1); repeat to train on several datasets at once.")
@click.option("--preset", type=click.Choice(["demo"]), default=None,
              help="demo: the small network on out/depth_train/episodes/{gs,recon,kitti}.zarr (more worlds of the "
                   "embedded default's generators), "
                   "fixed seed and settings; OUT/model.pt is the shippable float16 checkpoint.")
@click.option("--arch", type=click.Choice(["resnet18", "small"]), default=None,
              help="resnet18: monodepth2's network (default); small: half-width (<= 20 MB, faster).")
@click.option("--photo-res", type=click.Choice(["full", "native"]), default=None,
              help="full: every scale's loss at the input size (default); native: scale s at 1/2^s (faster).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Run folder (checkpoint.pt, log.jsonl).")
@click.option("--epochs", type=int, default=None, help="Passes over the training triplets (default 1).")
@click.option("--steps", type=int, default=None, help="Optimiser steps (overrides --epochs).")
@click.option("--batch", type=int, default=None, help="Target frames per step (default 8).")
@click.option("--lr", type=float, default=None, help="Adam learning rate (default 1e-4).")
@click.option("--camera", "camera_mode", type=click.Choice(["learned", "calibrated"]), default=None,
              help="learned: the Depth360 camera head (default); calibrated: the store's camera.")
@click.option("--pose-weight", type=float, default=None, help="Weight of the odometry pose loss (default 1; 0 = no metric scale).")
@click.option("--frame-stride", type=int, default=None, help="Neighbour frames at t +- stride (default 1).")
@click.option("--target-baseline", type=float, default=None,
              help="Per store, the stride whose median odometry step is nearest this many metres "
                   "(slow robots get parallax; --frame-stride is then a minimum). Default 0: off.")
@click.option("--pose-source", type=click.Choice(["net", "odometry", "residual"]), default=None,
              help="Motion the warp uses. net: the pose net, odometry only in the pose loss (monodepth2 + "
                   "ExAug, default); odometry: the planar odometry itself (flat ground, accurate odometry); "
                   "residual: odometry times a learned correction for what planar odometry misses (terrain).")
@click.option("--val-every", type=int, default=None, help="Validate every N steps (default: at the end).")
@click.option("--seed", type=int, default=None)
@click.option("--resume", is_flag=True, help="Continue the checkpoint in --out.")
@click.option("--device", default="auto", show_default=True, help="cpu, cuda, or auto.")
@click.option("--threads", type=int, default=None,
              help="CPU threads for torch (default: all cores; 1 on a busy shared machine).")
@overwrite_option
def depth_train_cmd(episodes, preset, arch, photo_res, out, epochs, steps, batch, lr, camera_mode, pose_weight,
                    frame_stride, target_baseline, pose_source, val_every, seed, resume, device, threads, overwrite):
    """Self-supervised depth + pose training with an odometry pose loss (metric depth)."""
    @handle_errors
    def run():
        from exaug.depthnet.train import PRESET_EPISODES, PRESETS  # lazy: loads torch

        if threads:
            import torch  # lazy: loads torch

            torch.set_num_threads(int(threads))
        eps = list(episodes)
        opts = {}
        if preset:
            opts.update(PRESETS[preset])
            if not eps:
                eps = [Path(p) for p in PRESET_EPISODES[preset]]
                missing = [str(p) for p in eps if not (p / "_stage.json").is_file()]
                if missing:
                    raise StageError(f"--preset {preset} trains on {', '.join(missing)}: not there (or unfinished); "
                                     "make them with: exaug run manifests/runs/depth_train.yaml --only synth --only ingest")
        if not eps:
            raise StageError("depth-train needs --episodes (one or more stores) or --preset")
        given = dict(arch=arch, photo_res=photo_res, epochs=epochs, steps=steps, batch=batch, lr=lr,
                     camera_mode=camera_mode, pose_weight=pose_weight, frame_stride=frame_stride,
                     target_baseline=target_baseline, pose_source=pose_source, val_every=val_every, seed=seed)
        opts.update({k: v for k, v in given.items() if v is not None})  # explicit options override a preset
        s = train_depth(eps, out, resume=resume, device=device, overwrite=overwrite, **opts)
        click.echo(f"trained {s['trained_steps']} steps (now {s['steps']}), {s['frames_per_s']:.1f} frames/s; "
                   f"checkpoint: {Path(out) / 'checkpoint.pt'}; inference model (float16): {Path(out) / 'model.pt'}")

    run()
