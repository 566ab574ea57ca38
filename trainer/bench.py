"""Trainer figures for ``make bench``: reader samples/s with 2 DataLoader workers, training steps/s.

``bench()`` builds a synthetic shard store at the target size (128x128, as render writes)
in a temporary folder unless given shard paths, so it runs anywhere in seconds.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from exaug.pipeline.devices import resolve_device
from exaug.trainer.dataset import ShardDataset, collate
from exaug.trainer.synthetic import write_synthetic_shard
from exaug.trainer.train import build_policy, loss_terms, resolve_config


def reader_rate(shards, workers: int = 2, batch_size: int = 32, batches: int = 40, image_size=None,
                cache_mb: int = 0) -> float:
    """Samples/s the loader delivers (collated batches), timed after the first batch (worker start-up).
    ``cache_mb`` = 0 measures the uncached per-frame path, the one a large dataset takes."""
    ds = ShardDataset(shards, length=batch_size * (batches + 1), seed=0, image_size=image_size, cache_mb=cache_mb)
    loader = DataLoader(ds, batch_size=batch_size, collate_fn=collate, num_workers=workers,
                        prefetch_factor=4 if workers else None)
    it = iter(loader)
    next(it)
    t0 = time.perf_counter()
    n = 0
    for b in it:
        n += len(b["radius"])
    return n / (time.perf_counter() - t0)


def train_rate(shards, steps: int = 5, batch_size: int = 32, image_size=(128, 128), width: float = 1.0,
               device: str = "cpu") -> float:
    """Optimiser steps/s of the full objective on pre-loaded batches (the model alone, no loader)."""
    cfg = resolve_config({"shards": [str(s) for s in shards], "batch_size": batch_size, "image_size": list(image_size),
                          "model": {"width": width, "hidden": 256}})
    ds = ShardDataset(shards, length=batch_size * (steps + 1), image_size=image_size)
    batches = [collate([ds[i * batch_size + j] for j in range(batch_size)]) for i in range(steps + 1)]
    dev = torch.device(device)
    model = build_policy(cfg).to(dev).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])

    def step(b):
        loss = loss_terms(model, b, cfg, dev)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    step(batches[0])  # warm-up
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for b in batches[1:]:
        step(b)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return steps / (time.perf_counter() - t0)


def bench(shards=None, workers: int = 2, batch_size: int = 32, device: str | None = None) -> dict:
    """Named figures: ``reader_samples_per_s`` (``workers`` workers, uncached per-frame reads),
    ``reader_cached_samples_per_s`` (images held in the worker cache), ``train_steps_per_s`` at
    128x128 and batch 32 on ``device`` (default cuda if available), and the settings used."""
    device = str(resolve_device(device))
    with tempfile.TemporaryDirectory() as tmp:
        if shards is None:
            shards = [write_synthetic_shard(Path(tmp) / "bench.zarr", episodes=4, frames=150, size=(128, 128),
                                            with_truth=False)]
        shards = [Path(s) for s in shards]
        samples = reader_rate(shards, workers=workers, batch_size=batch_size)
        cached = reader_rate(shards, workers=workers, batch_size=batch_size, cache_mb=512)
        steps = train_rate(shards, steps=3 if device == "cpu" else 20, batch_size=batch_size, device=device)
    return {"reader_samples_per_s": samples, "reader_cached_samples_per_s": cached, "reader_workers": workers, "train_steps_per_s": steps,
            "train_samples_per_s": steps * batch_size, "train_batch_size": batch_size, "train_image_size": [128, 128],
            "train_device": device}


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(bench(), indent=2))
