"""Fidelity of view synthesis against the truth of the synthetic worlds.

For a synthetic dataset (an episode store whose ``truth`` attribute points at the
generator's ``_truth`` folder) and a target camera: at sampled frames, render the
*source* view (image + z-depth) of the store's source camera in the true world,
synthesise the target view from it exactly as the render stage does
(back-projection with the sky at ``SKY_DEPTH``, mount to mount, splat with the
render stage's defaults), render the *true* target view in the
same world at the same pose, and compare over the pixels valid in both
(synthesised, and inside the target lens): PSNR (dB, 8-bit peak) and SSIM
(Gaussian window sigma 1.5 on each RGB channel, averaged over the compared pixels
eroded by the window radius).

``fidelity_table(episode_stores, cameras)`` returns rows and a Markdown table;
``bench()`` runs it on a finished run (``out/demo`` by default) for the paper's
three target cameras and the evaluation camera (``manifests.EVAL_CAMERA``, the Vizbot's
spherical camera), both splat variants.  Its coverage column is how much of each
camera's lens the renders of each dataset fill (a GS store of both lenses fills both of a
spherical target's).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from exaug.pipeline.errors import StoreError
from exaug.pipeline.image_quality import psnr, ssim
from exaug.pipeline.layout import EPISODES_DIR
from exaug.pipeline.manifests import EVAL_CAMERA, PAPER_TARGET_CAMERAS, load_camera, shipped_manifest
from exaug.pipeline.truth import truth_folder
from exaug.pipeline.viewsynth import render_frames, target_lenses
from exaug.synth import load_episode_world


def frame_views(world, src_cam, tgt_cam, pose, methods=("paper", "nearest"), lenses=None) -> dict:
    """One frame: {"true": (rgb, valid), method: (rgb, valid), "source": (rgb, zdepth)}."""
    import torch  # lazy: loads torch

    from exaug.pipeline.backproject import SKY_DEPTH, colored_cloud  # lazy: loads torch

    rgb, z = world.render(src_cam, pose)
    true_rgb, _ = world.render(tgt_cam, pose)
    true_valid = tgt_cam.valid_mask().numpy()
    out = {"source": (rgb, z), "true": (true_rgb, true_valid)}
    lenses = lenses or target_lenses(tgt_cam)
    with torch.no_grad():
        pts, col, ok = colored_cloud(torch.from_numpy(z[None]), torch.from_numpy(rgb[None]), src_cam,
                                     sky_depth=SKY_DEPTH)
        for m in methods:
            im, v = render_frames(pts, col, ok, tgt_cam, m, lenses=lenses)
            out[m] = (im[0], v[0])
    return out


def fidelity_table(episode_stores, cameras=None, frames: int = 4, methods=("paper", "nearest")):
    """PSNR/SSIM of synthetic vs true target views.

    Args:
        episode_stores: paths of synthetic episode stores (``truth`` attribute set).
        cameras: target camera manifests (paths or validated dicts); default the
            paper's three (manifests/cameras/{realsense_d435i, elp_fisheye, theta_s_spherical}.yaml).
        frames: frames sampled evenly per store.
    Returns:
        (rows, markdown): rows are dicts {dataset, camera, method, psnr, ssim,
        coverage (fraction of lens pixels synthesised), frames}.
    """
    from exaug.pipeline.cameras import Camera  # lazy: loads torch
    from exaug.pipeline.stores import EpisodeStore  # lazy: loads numcodecs, zarr

    cams = []
    for c in cameras or [shipped_manifest("cameras", n) for n in PAPER_TARGET_CAMERAS]:
        d = c if isinstance(c, dict) else load_camera(c)
        cams.append((d["name"], Camera.from_manifest(d)))
    rows = []
    for path in episode_stores:
        es = EpisodeStore(path)
        if truth_folder(es) is None:
            raise StoreError(f"{es.path}: no truth attribute: fidelity needs a synthetic dataset")
        src_cam = es.camera(0) if es.attrs.get("camera_per_episode") else es.camera()
        n = es.n_frames
        picks = np.unique(np.linspace(0, n - 1, min(frames, n)).round().astype(int))
        poses = np.asarray(es.data["pose"][:])
        worlds = {}
        samples = []
        for i in picks:
            e = int(es.episode_of(np.array([i]))[0])
            if e not in worlds:
                worlds[e] = load_episode_world(es, e)
            samples.append((worlds[e], poses[i]))
        for cname, cam in cams:
            lenses = target_lenses(cam)
            acc: dict[str, list] = {m: [] for m in methods}
            for world, pose in samples:
                res = frame_views(world, src_cam, cam, pose, methods, lenses)
                true_rgb, true_valid = res["true"]
                for m in methods:
                    im, v = res[m]
                    both = v & true_valid
                    acc[m].append((psnr(im, true_rgb, both), ssim(im, true_rgb, both),
                                   both.sum() / max(1, true_valid.sum())))
            for m in methods:
                a = np.array(acc[m], dtype=np.float64)
                fin = a[np.isfinite(a[:, 0])]
                rows.append({"dataset": es.attrs.get("dataset"), "camera": cname, "method": m,
                             "psnr": float(np.mean(fin[:, 0])) if len(fin) else float("nan"),
                             "ssim": float(np.nanmean(a[:, 1])), "coverage": float(np.mean(a[:, 2])),
                             "frames": len(samples)})
    return rows, to_markdown(rows)


def to_markdown(rows) -> str:
    lines = ["| dataset | camera | method | PSNR (dB) | SSIM | coverage |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['dataset']} | {r['camera']} | {r['method']} | {r['psnr']:.2f} | {r['ssim']:.3f} | "
                     f"{r['coverage']:.2f} |")
    return "\n".join(lines)


def bench(run_out: str | Path = "out/demo", frames: int = 3) -> dict:
    """Fidelity table on a finished run's synthetic episode stores (``RUN_OUT/episodes/*.zarr``)."""
    stores = sorted(p for p in (Path(run_out) / EPISODES_DIR).glob("*.zarr") if (p / "_stage.json").is_file())
    if not stores:
        return {"fidelity_skipped": f"no finished episode stores under {run_out}/episodes"}
    t0 = time.perf_counter()
    cameras = [shipped_manifest("cameras", n) for n in PAPER_TARGET_CAMERAS + (EVAL_CAMERA,)]
    rows, md = fidelity_table(stores, cameras, frames=frames)
    out = {f"fidelity_{r['dataset']}_{r['camera']}_{r['method']}_psnr": r["psnr"] for r in rows}
    out.update({f"fidelity_{r['dataset']}_{r['camera']}_{r['method']}_ssim": r["ssim"] for r in rows})
    out.update({f"fidelity_{r['dataset']}_{r['camera']}_coverage": r["coverage"] for r in rows
                if r["method"] == "paper"})
    paper_wins = sum(1 for r in rows if r["method"] == "paper" and any(
        q["method"] == "nearest" and q["dataset"] == r["dataset"] and q["camera"] == r["camera"]
        and r["psnr"] > q["psnr"] for q in rows))
    out["fidelity_paper_beats_nearest_psnr_cells"] = paper_wins
    out["fidelity_cells"] = sum(1 for r in rows if r["method"] == "paper")
    out["fidelity_seconds"] = time.perf_counter() - t0
    out["tables"] = {"fidelity": md}
    return out


if __name__ == "__main__":  # pragma: no cover
    import sys

    rows, md = fidelity_table(sys.argv[1:] or sorted(Path("out/demo/episodes").glob("*.zarr")))
    print(md)
