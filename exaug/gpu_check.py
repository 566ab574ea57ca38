"""``make gpu-check``: the CUDA paths checked against the CPU, and their frames/s, in one script.

What the test suite can only skip on a CPU machine, run where a GPU is lent:

* the splat (``pipeline.splat``): torch on CUDA against the compiled CPU kernel, image and
  mask bit for bit, both methods (the module's claim of identical results);
* the camera models: ``project`` / ``unproject`` on CUDA against the CPU (float64: to 1e-9);
* depth inference (``depthnet.infer.DepthPredictor`` of the shipped ``models/depth_demo.pt``):
  CUDA against CPU, median relative difference <= 1e-3 (cuDNN convolutions sum in another order);
* figures: splat frames/s (paper, nearest) on CUDA, whole view synthesis frames/s per paper
  camera on CUDA, depth inference frames/s on CUDA and CPU.

    python -m exaug.gpu_check --out gpu_check.json

Exits 0 when every check passes (or when there is no CUDA device: it says so), 1 otherwise.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click
import numpy as np

from exaug.pipeline.manifests import PAPER_TARGET_CAMERAS, load_camera, shipped_manifest
from exaug.pipeline.viewsynth import render_frames, target_lenses

REPO = Path(__file__).resolve().parents[1]


def _timed(fn, repeats: int = 5) -> float:
    import torch  # lazy: loads torch

    fn()
    torch.cuda.synchronize()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def check_splat(out: dict) -> list[str]:
    import torch  # lazy: loads torch

    from exaug.pipeline.splat import _bench_inputs, splat  # lazy: loads torch

    fails = []
    uv, d, c = _bench_inputs(8)
    for m in ("paper", "nearest"):
        a, av = splat(uv, d, c, 128, 128, method=m)  # the CPU kernel where it is available
        b, bv = splat(uv.cuda(), d.cuda(), c.cuda(), 128, 128, method=m)
        same = torch.equal(a, b.cpu()) and torch.equal(av, bv.cpu())
        out[f"splat_{m}_cuda_equals_cpu"] = bool(same)
        if not same:
            fails.append(f"splat {m}: CUDA differs from CPU in {int((a != b.cpu()).sum())} values")
    uv, d, c = _bench_inputs(64, device="cuda")
    for m in ("paper", "nearest"):
        out[f"splat_{m}_cuda_fps"] = 64 / _timed(lambda m=m: splat(uv, d, c, 128, 128, method=m))
    return fails


def check_cameras(out: dict) -> list[str]:
    import torch  # lazy: loads torch

    from exaug.pipeline.cameras import Camera  # lazy: loads torch

    fails = []
    worst = 0.0
    for f in sorted((REPO / "manifests" / "cameras").glob("*.yaml")):
        cam = Camera.from_manifest(load_camera(f))
        uv = cam.pixel_grid()
        r, v = cam.unproject(uv)
        rg, vg = cam.unproject(uv.cuda())
        p, pv = cam.project(r * 3.0)
        pg, pvg = cam.project((r * 3.0).cuda())
        if not (torch.equal(v, vg.cpu()) and torch.equal(pv, pvg.cpu())):
            fails.append(f"{f.name}: CUDA validity differs from CPU")
        ok = v & pv
        err = max(float((r - rg.cpu())[v].abs().max()) if v.any() else 0.0,
                  float((p - pg.cpu())[ok].abs().max()) if ok.any() else 0.0)
        worst = max(worst, err)
        if err > 1e-9:
            fails.append(f"{f.name}: CUDA differs from CPU by {err:.3g}")
    out["cameras_cuda_max_abs_diff"] = worst
    return fails


def check_depth(out: dict) -> list[str]:
    import torch  # lazy: loads torch

    from exaug.depthnet.infer import DepthPredictor  # lazy: loads torch

    ckpt = REPO / "models" / "depth_demo.pt"
    if not ckpt.is_file():
        return [f"{ckpt}: missing (make depth-train writes it)"]
    cpu = DepthPredictor.from_checkpoint(ckpt, device="cpu")
    gpu = DepthPredictor.from_checkpoint(ckpt, device="cuda")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (8, cpu.height, cpu.width, 3), dtype=np.uint8)
    a, _ = cpu.predict(rgb)
    b, _ = gpu.predict(rgb)
    ok = np.isfinite(a) & np.isfinite(b) & (a > 0)
    rel = np.abs(a - b)[ok] / a[ok]
    out["depth_cuda_median_rel_diff"] = float(np.median(rel)) if rel.size else float("nan")
    out["depth_cuda_max_rel_diff"] = float(rel.max()) if rel.size else float("nan")
    batch = rng.integers(0, 256, (16, cpu.height, cpu.width, 3), dtype=np.uint8)
    out["depth_cuda_fps"] = 16 / _timed(lambda: gpu.predict(batch), 3)
    t0 = time.perf_counter()
    cpu.predict(batch)
    out["depth_cpu_fps"] = 16 / (time.perf_counter() - t0)
    out["depth_cpu_threads"] = torch.get_num_threads()
    if not rel.size or not out["depth_cuda_median_rel_diff"] <= 1e-3:
        return [f"depth inference: CUDA vs CPU median relative difference {out['depth_cuda_median_rel_diff']:.3g}"]
    return []


def check_viewsynth(out: dict) -> list[str]:
    import torch  # lazy: loads torch

    from exaug.pipeline.backproject import SKY_DEPTH, colored_cloud  # lazy: loads torch
    from exaug.pipeline.cameras import Camera  # lazy: loads torch

    src = Camera.from_manifest({"model": "kannala_brandt", "width": 416, "height": 128, "fx": 130.0, "fy": 40.0,
                                "cx": 207.5, "cy": 63.5, "max_theta": 1.65,
                                "mount": {"xyz": [0.0, 0.0, 0.46], "rpy": [0.0, 0.0, 0.0]}})
    g = torch.Generator().manual_seed(0)
    uu = torch.arange(416.0).expand(128, 416)
    depth = (2.0 + 2.0 * (uu > 250).float() + 0.05 * torch.rand(32, 128, 416, generator=g)).cuda()
    rgb = torch.randint(0, 256, (32, 128, 416, 3), generator=g, dtype=torch.uint8).cuda()
    for name in PAPER_TARGET_CAMERAS:
        cam = Camera.from_manifest(load_camera(shipped_manifest("cameras", name)))
        lenses = [(lens, m.cuda()) for lens, m in target_lenses(cam)]

        def once(cam=cam, lenses=lenses):
            pts, col, ok = colored_cloud(depth, rgb, src, sky_depth=SKY_DEPTH)
            return render_frames(pts, col, ok, cam, "paper", lenses=lenses)

        out[f"render_{Path(name).stem}_cuda_fps"] = 32 / _timed(once, 3)
    return []


CHECKS = {"splat": check_splat, "cameras": check_cameras, "depth": check_depth, "viewsynth": check_viewsynth}


@click.command()
@click.option("--out", default="gpu_check.json", show_default=True)
def main(out):
    import torch  # lazy: loads torch

    if not torch.cuda.is_available():
        click.echo("gpu-check: no CUDA device here (torch.cuda.is_available() is False): nothing checked")
        Path(out).write_text(json.dumps({"cuda": False}, indent=1))
        return
    res = {"cuda": True, "device": torch.cuda.get_device_name(0), "torch": torch.__version__}
    fails = {}
    for name, fn in CHECKS.items():
        click.echo(f"gpu-check {name} ...", err=True)
        try:
            f = fn(res)
        except Exception as e:  # noqa: BLE001 - a check that cannot run is a failure, reported
            f = [f"{type(e).__name__}: {e}"]
        if f:
            fails[name] = f
    res["failures"] = fails
    Path(out).write_text(json.dumps(res, indent=1, sort_keys=True))
    for k, v in res.items():
        if k != "failures":
            click.echo(f"{k:<36} {v:.4g}" if isinstance(v, float) else f"{k:<36} {v}")
    for name, f in fails.items():
        for line in f:
            click.echo(f"FAILED {name}: {line}", err=True)
    click.echo(f"wrote {out}")
    sys.exit(1 if fails else 0)


if __name__ == "__main__":
    main()
