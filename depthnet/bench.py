"""Speed figures of the depth network for ``make bench`` (``exaug.stages.depth:bench``).

``bench()`` returns a flat dict of named figures, all at 416x128, batched, on the
current device (CPU threads as configured; ``torch.set_num_threads`` before calling):

* ``depth_infer_fps`` / ``depth_infer_fps_flip``: the official layout (ResNet-18 +
  learned-camera decoder, what ``exaug-official`` and a default ``depth-train`` run),
  fused inference path, without / with flip averaging;
* ``depth_infer_fps_eager``: the same network run module by module (the reference);
* ``depth_infer_fps_small`` / ``depth_infer_fps_small_flip``: the ``small`` architecture;
* ``depth_infer_fps_compile``, ``depth_compile_s`` (``compile=True`` only): torch.compile
  of the fused official network; steady state and the one-off compile time;
* ``depth_train_fps``: training frames/s of the ``demo`` preset's settings (small
  architecture, per-scale native-resolution losses, calibrated camera), one optimiser
  step = ``train_batch`` target frames, each with two source frames;
* ``depth_train_fps_resnet18`` (``train_full=True``): the default training settings;
* ``depth_gmac_per_frame`` / ``_small``: multiply-accumulates of one inference;
* ``depth_load_avg``: the 1-minute load average when the bench started (a shared
  machine's figures are only as good as its idleness).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from exaug.depthnet.decoder import DepthDecoderLearnedCamera
from exaug.depthnet.infer import DepthPredictor, _Net
from exaug.depthnet.resnet import ResnetEncoder, arch_width
from exaug.depthnet.train import PRESETS, TrainConfig, Trainer
from exaug.pipeline.devices import resolve_device


def _time(fn, repeats: int) -> float:
    fn()  # warm-up (allocations, oneDNN primitive caches)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def conv_gmacs(module: torch.nn.Module, example: torch.Tensor) -> float:
    """Multiply-accumulates (1e9) of the convolutions and linear layers of one forward pass."""
    total = [0]

    def hook(m, inp, out):
        if isinstance(m, torch.nn.Conv2d):
            k = m.weight[0].numel()  # (C_in / groups) * kh * kw
            total[0] += out.numel() // out.shape[0] * k
        elif isinstance(m, torch.nn.Linear):
            total[0] += m.in_features * m.out_features

    hs = [m.register_forward_hook(hook) for m in module.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    with torch.inference_mode():
        module(example)
    for h in hs:
        h.remove()
    return total[0] / 1e9


def bench(batch: int = 16, repeats: int = 3, train_batch: int = 4, train_steps: int = 2,
          device: str | None = None, compile: bool = False, train_full: bool = False) -> dict:
    dev = str(resolve_device(device))
    out = {"depth_device": dev, "depth_threads": torch.get_num_threads(), "depth_batch": batch,
           "depth_load_avg": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}
    rgb = np.random.default_rng(0).integers(0, 255, (batch, 128, 416, 3), dtype=np.uint8)
    for arch, tag in (("resnet18", ""), ("small", "_small")):
        torch.manual_seed(0)
        wm = arch_width(arch)
        enc = ResnetEncoder(18, width_mult=wm)
        dec = DepthDecoderLearnedCamera(enc.num_ch_enc, [0, 1, 2, 3], 16, width_mult=wm)
        out[f"depth_gmac_per_frame{tag}"] = round(conv_gmacs(_Net(enc, dec).eval(), torch.rand(1, 3, 128, 416)), 3)
        runs = [("", False, "fused"), ("_flip", True, "fused")]
        if arch == "resnet18":
            runs.append(("_eager", False, "eager"))
            if compile:
                runs.append(("_compile", False, "compile"))
        for suffix, flip, opt in runs:
            p = DepthPredictor(enc, dec, flip=flip, device=dev, optimize=opt)
            fps = batch / _time(lambda p=p: p.predict(rgb), repeats)
            if opt == "compile":
                out["depth_compile_s"] = None if p.compile_s is None else round(p.compile_s, 1)
                out["depth_compile_error"] = p.compile_error
            out[f"depth_infer_fps{tag}{suffix}"] = round(fps, 2)

    demo = {k: v for k, v in PRESETS["demo"].items()
            if k in ("arch", "photo_res", "camera_mode", "pose_source", "pose_weight", "init_depth", "target_baseline")}
    out.update(_train_bench(train_batch, train_steps, dev, "depth_train_fps", demo))
    if train_full:
        out.update(_train_bench(2, 1, dev, "depth_train_fps_resnet18", {}))
    return out


def _train_bench(batch: int, steps: int, dev: str, name: str, options: dict) -> dict:
    """Frames/s of full training steps on a synthetic in-memory store at 416x128."""
    from exaug.pipeline.stores import EPISODES_SCHEMA, StoreWriter  # lazy: loads numcodecs, zarr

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
                          checkpoint_every=10 ** 9, **options)
        tr = Trainer(cfg, Path(tmp) / "run", device=dev, stream=None)
        tr.train_step()  # warm-up
        t0 = time.perf_counter()
        for _ in range(steps):
            tr.train_step()
        dt = time.perf_counter() - t0
    return {name: round(steps * batch / dt, 2), f"{name}_batch": batch}


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
    print(json.dumps(bench(compile="--compile" in sys.argv, train_full="--train-full" in sys.argv), indent=2))
