"""``exaug depth-train``: train the self-supervised depth network on episode stores.

Training is one long, resumable job rather than a partitioned stage: its state is
``OUT/checkpoint.pt`` (networks, optimiser, step, config), written atomically every
``checkpoint_every`` steps and at the end; ``--resume`` continues it.  ``OUT/train.json``
records the finished run (config, steps, last losses, validation metrics, frames/s).
The checkpoint is what ``exaug depth --estimator selfsup --checkpoint`` reads.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import click


def train_depth(episodes: list[Path], out: Path, resume: bool = False, device: str = "auto", **options) -> dict:
    """Run (or resume) a depth training; returns the summary written to OUT/train.json."""
    import torch

    from exaug.depthnet.train import TrainConfig, Trainer
    from exaug.pipeline.errors import StageError
    from exaug.pipeline.stores import EpisodeStore

    if not episodes:
        raise StageError("depth-train needs at least one --episodes store")
    first = EpisodeStore(episodes[0])
    h, w = first.data["rgb"].shape[1:3]
    cfg = TrainConfig(episodes=[str(Path(p).resolve()) for p in episodes], width=int(w), height=int(h),
                      **{k: v for k, v in options.items() if v is not None})
    dev = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    trainer = Trainer(cfg, out, device=dev, resume=resume)
    summary = trainer.run()
    summary = {"config": asdict(trainer.cfg), "device": dev, **summary}
    (Path(out) / "train.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


@click.command("depth-train")
@click.option("--episodes", "episodes", type=click.Path(path_type=Path), multiple=True, required=True,
              help="Episode store(s) (exaug.episodes/1); repeat to train on several datasets at once.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Run folder (checkpoint.pt, log.jsonl).")
@click.option("--epochs", type=int, default=None, help="Passes over the training triplets (default 1).")
@click.option("--steps", type=int, default=None, help="Optimiser steps (overrides --epochs).")
@click.option("--batch", type=int, default=None, help="Target frames per step (default 8).")
@click.option("--lr", type=float, default=None, help="Adam learning rate (default 1e-4).")
@click.option("--camera", "camera_mode", type=click.Choice(["learned", "calibrated"]), default=None,
              help="learned: the Depth360 camera head (default); calibrated: the store's camera.")
@click.option("--pose-weight", type=float, default=None, help="Weight of the odometry pose loss (default 1; 0 = no metric scale).")
@click.option("--frame-stride", type=int, default=None, help="Neighbour frames at t +- stride (default 1).")
@click.option("--val-every", type=int, default=None, help="Validate every N steps (default: at the end).")
@click.option("--seed", type=int, default=None)
@click.option("--resume", is_flag=True, help="Continue the checkpoint in --out.")
@click.option("--device", default="auto", show_default=True, help="cpu, cuda, or auto.")
def depth_train_cmd(episodes, out, epochs, steps, batch, lr, camera_mode, pose_weight, frame_stride, val_every,
                    seed, resume, device):
    """Self-supervised depth + pose training with an odometry pose loss (metric depth)."""
    from exaug.pipeline.cliutil import handle_errors

    @handle_errors
    def run():
        s = train_depth(list(episodes), out, resume=resume, device=device, epochs=epochs, steps=steps, batch=batch,
                        lr=lr, camera_mode=camera_mode, pose_weight=pose_weight, frame_stride=frame_stride,
                        val_every=val_every, seed=seed)
        click.echo(f"trained {s['trained_steps']} steps (now {s['steps']}), {s['frames_per_s']:.1f} frames/s; "
                   f"checkpoint: {Path(out) / 'checkpoint.pt'}")

    run()
