"""``make bench``'s reproducibility figures: what torch's CPU capability changes, measured.

The same inputs run in one subprocess per ``ATEN_CPU_CAPABILITY`` (unset, ``avx2``, ``default``;
what machines of this project's kind pick: AVX-512, AVX2, or torch's portable kernels):

* the render (``viewsynth.synthesize`` into each paper camera, on the render kernel) of one and the
  same depth (the unset run's, handed to every run, so that only the render can differ): its bytes'
  sha256 must be the same under every capability (``render_identical_<cap>``: 1 = identical);
* depth inference of the shipped ``models/depth_demo.pt`` (``depthnet.infer.DepthPredictor``, the
  depth stage's network; torch's own kernels, not held to bits): the share of float16 depth values
  that differ from the unset run's (``depth_f16_differ_<cap>``) and the largest relative
  difference (``depth_max_rel_<cap>``).

Inputs are built from integers and one PCG64 stream, so they are the same bits everywhere.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from exaug.pipeline.manifests import PAPER_TARGET_CAMERAS, load_camera, shipped_manifest
from exaug.pipeline.viewsynth import synthesize

REPO = Path(__file__).resolve().parents[1]
CAPABILITIES = ("unset", "avx2", "default")


def _frames(n: int = 8, h: int = 128, w: int = 416) -> np.ndarray:
    """(n, h, w, 3) uint8: a floor, a wall with a doorway and noise, from integers only."""
    rng = np.random.default_rng(3)
    v = np.arange(h)[:, None]
    u = np.arange(w)[None, :]
    img = np.zeros((n, h, w, 3), np.int64)
    img[..., 0] = np.where(v > h // 2, 90 + v // 2, 170)
    img[..., 1] = np.where(v > h // 2, 80 + v // 3, 160 - (np.abs(u - w // 2) < 30) * 100)
    img[..., 2] = 120 + (u // 16 % 2) * 40
    shift = np.arange(n)[:, None, None, None] * 3
    img = img + rng.integers(-20, 21, img.shape) + shift
    return np.clip(img, 0, 255).astype(np.uint8)


def _worker(out: Path, render_depth: Path | None) -> None:
    """Write ``out`` (this run's float16 depth, (n, h, w)) and ``out``.json (the render's sha256).

    The render uses ``render_depth`` (an earlier run's ``out``) where given, else this run's depth.
    """
    import torch  # lazy: loads torch

    from exaug.depthnet.infer import DepthPredictor  # lazy: loads torch
    from exaug.pipeline.backproject import SKY_DEPTH  # lazy: loads torch
    from exaug.pipeline.cameras import Camera  # lazy: loads torch

    torch.set_num_threads(1)
    rgb = _frames()
    pred = DepthPredictor.from_checkpoint(REPO / "models" / "depth_demo.pt", threads=1)
    depth, _ = pred.predict(rgb)
    depth16 = depth.astype(np.float16)
    src = Camera.from_manifest(load_camera(shipped_manifest("cameras", "recon_elp_640.yaml"))).resize(416, 128)
    h = hashlib.sha256()
    rendered = np.load(render_depth) if render_depth is not None else depth16
    d = torch.from_numpy(rendered.astype(np.float32))
    for name in PAPER_TARGET_CAMERAS:
        cam = Camera.from_manifest(load_camera(shipped_manifest("cameras", name)))
        im, v = synthesize(d, torch.from_numpy(rgb), src, cam, sky_depth=SKY_DEPTH)
        h.update(im.tobytes())
        h.update(v.tobytes())
    np.save(out, depth16)
    out.with_suffix(".json").write_text(json.dumps({"render": h.hexdigest()}))


def bench() -> dict:
    out: dict = {}
    runs = {}
    with tempfile.TemporaryDirectory(prefix="exaug-repro-") as tmp:
        for cap in CAPABILITIES:
            env = dict(os.environ)
            env.pop("ATEN_CPU_CAPABILITY", None)
            if cap != "unset":
                env["ATEN_CPU_CAPABILITY"] = cap
            path = Path(tmp) / f"{cap}.npy"
            ref = [] if cap == "unset" else [str(Path(tmp) / "unset.npy")]
            subprocess.run([sys.executable, "-m", "exaug.reproducibility", str(path), *ref], env=env,
                           check=True, timeout=1200)
            runs[cap] = (np.load(path), json.loads(path.with_suffix(".json").read_text())["render"])
    ref, ref_render = runs["unset"]
    out["depth_values"] = int(ref.size)
    for cap in CAPABILITIES[1:]:
        d, render = runs[cap]
        a, b = ref.astype(np.float64), d.astype(np.float64)
        out[f"render_identical_{cap}"] = int(render == ref_render)
        out[f"depth_f16_differ_{cap}"] = float(np.mean(ref.view(np.uint16) != d.view(np.uint16)))
        out[f"depth_max_rel_{cap}"] = float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-6)))
    return out


if __name__ == "__main__":
    _worker(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else None)
