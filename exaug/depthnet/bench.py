"""Speed figures of the depth network for ``make bench``.

``bench()`` returns {"depth_infer_fps": .., "depth_infer_fps_flip": .., "depth_infer_fps_frozen": ..,
"depth_train_fps": .., ...}: inference frames/s at 416x128, batched, on the current device
(CPU threads as configured), with and without flip averaging, and training frames/s
(one optimiser step = ``batch`` target frames, each with two source frames).
"""

from __future__ import annotations

import time

import numpy as np
import torch


def _time(fn, repeats: int) -> float:
    fn()  # warm-up (allocations, oneDNN primitive caches)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def bench(batch: int = 16, repeats: int = 3, train_batch: int = 4, train_steps: int = 3,
          device: str | None = None) -> dict:
    from .decoder import DepthDecoderLearnedCamera
    from .infer import DepthPredictor
    from .resnet import ResnetEncoder

    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    enc = ResnetEncoder(18)
    dec = DepthDecoderLearnedCamera(enc.num_ch_enc, [0, 1, 2, 3], 16)
    rgb = np.random.default_rng(0).integers(0, 255, (batch, 128, 416, 3), dtype=np.uint8)
    out = {"depth_device": dev, "depth_threads": torch.get_num_threads(), "depth_batch": batch}
    for name, flip, opt in (("depth_infer_fps", False, False), ("depth_infer_fps_flip", True, False),
                            ("depth_infer_fps_frozen", False, True)):
        p = DepthPredictor(enc, dec, flip=flip, device=dev, optimize=opt)
        out[name] = round(batch / _time(lambda p=p: p.predict(rgb), repeats), 2)
    out.update(_train_bench(train_batch, train_steps, dev))
    return out


def _train_bench(batch: int, steps: int, dev: str) -> dict:
    """Frames/s of full training steps on a synthetic in-memory store at 416x128."""
    import tempfile
    from pathlib import Path

    from exaug.pipeline.stores import EPISODES_SCHEMA, StoreWriter

    from .train import TrainConfig, Trainer

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.zarr"
        n = 12
        rng = np.random.default_rng(0)
        wr = StoreWriter(path, EPISODES_SCHEMA, attrs={"camera": {"model": "pinhole", "width": 416, "height": 128,
                                                                   "fx": 200.0, "fy": 200.0, "cx": 207.5, "cy": 63.5,
                                                                   "mount": {"xyz": [0, 0, 0.5], "rpy": [0, 0, 0]}},
                                                        "episodes": [{"split": "train"}]})
        wr.appender("data/rgb", (n, 128, 416, 3), np.uint8).append(rng.integers(0, 255, (n, 128, 416, 3), np.uint8))
        pose = np.zeros((n, 3))
        pose[:, 0] = np.arange(n) * 0.2
        wr.write("data/pose", pose)
        wr.write("meta/episode_ends", np.array([n], np.int64))
        wr.close()
        (path / "_stage.json").write_text("{}")
        cfg = TrainConfig(episodes=[str(path)], batch=batch, steps=steps + 1, log_every=10 ** 9,
                          checkpoint_every=10 ** 9)
        tr = Trainer(cfg, Path(tmp) / "run", device=dev, stream=None)
        tr.train_step()  # warm-up
        t0 = time.perf_counter()
        for _ in range(steps):
            tr.train_step()
        dt = time.perf_counter() - t0
    return {"depth_train_fps": round(steps * batch / dt, 2), "depth_train_batch": batch}


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(bench(), indent=2))
