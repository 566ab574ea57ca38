"""``exaug inspect SHARD --frame K``: look at one frame of a shard store.

Writes a PNG contact sheet with, left to right: the source frame and its depth
(when the shard's input stores are still where the shard's ``inputs`` attribute
says), the synthetic target view (pixels that received no colour in magenta),
the true target view rendered in the synthetic world (when the shard's
``truth`` is known), and the frame's J_geo cloud seen from above (robot at the
bottom centre looking up, x forward; points coloured by height in the
collision band, the cloud radius as a circle, 1 m grid).  ``--ply`` exports the
frame's cloud through open3d: the full coloured robot-frame cloud when the
source stores are reachable, else the J_geo cloud (coloured by area weight).
"""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from exaug.pipeline.cliutil import handle_errors
from exaug.pipeline.errors import OutputError, StageError
from exaug.stages.contact_sheet import contact_sheet, source_stores


def export_ply(shard_path, frame: int, path) -> str:
    """Write frame ``frame``'s cloud as PLY via open3d; returns which cloud was written."""
    import open3d as o3d  # lazy: loads open3d
    import torch  # lazy: loads torch

    from exaug.pipeline.backproject import colored_cloud  # lazy: loads torch
    from exaug.pipeline.stores import ShardStore  # lazy: loads numcodecs, zarr

    sh = ShardStore(shard_path)
    es, ds = source_stores(sh)
    pc = o3d.geometry.PointCloud()
    if es is not None:
        e = int(np.asarray(sh.data["episode"][frame]))
        cam = ds.backprojection_camera(es, e)
        depth = np.asarray(ds.data["depth"][frame], np.float32) * float(sh.attrs.get("depth_scale") or 1.0)
        rgb = np.asarray(es.data["rgb"][frame])
        if rgb.shape[:2] != depth.shape:
            import cv2  # lazy: loads cv2

            rgb = cv2.resize(rgb, depth.shape[::-1], interpolation=cv2.INTER_AREA)
        pts, col, ok = colored_cloud(torch.from_numpy(depth), torch.from_numpy(rgb), cam)
        pc.points = o3d.utility.Vector3dVector(pts[ok].double().numpy())
        pc.colors = o3d.utility.Vector3dVector((col[ok] / 255.0).double().numpy())
        kind = "full coloured cloud"
    else:
        pts, w = sh.cloud(frame)
        pc.points = o3d.utility.Vector3dVector(pts.astype(np.float64))
        g = np.clip(w / max(float(np.percentile(w, 95)) if len(w) else 1.0, 1e-9), 0, 1)
        pc.colors = o3d.utility.Vector3dVector(np.stack([g, 0.3 * np.ones_like(g), 1 - g], -1).astype(np.float64))
        kind = "J_geo cloud"
    if not o3d.io.write_point_cloud(str(path), pc):
        raise StageError(f"{path}: open3d could not write the PLY file")
    return kind


def _store_around(path: Path) -> Path | None:
    """The outermost exaug or zarr store that ``path`` would lie in (a folder above it holding
    ``_stage.json`` or ``zarr.json``), or None."""
    for parent in reversed(Path(path).resolve().parents):
        if (parent / "_stage.json").is_file() or (parent / "zarr.json").is_file():
            return parent
    return None


@click.command("inspect")
@click.argument("shard", type=click.Path(file_okay=False))
@click.option("--frame", "frame", type=int, default=0, show_default=True, help="Frame index in the shard.")
@click.option("--out", "out", type=click.Path(dir_okay=False), help="PNG to write (default SHARD-frameK.png).")
@click.option("--ply", "ply", type=click.Path(dir_okay=False), help="Also export the frame's cloud as PLY.")
@handle_errors
def inspect_cmd(shard, frame, out, ply):
    """Contact sheet of one shard frame (source, depth, synthetic and true views, J_geo cloud)."""
    import cv2  # lazy: loads cv2

    out = Path(out) if out else Path(str(Path(shard)).rstrip("/").removesuffix(".zarr") + f"-frame{frame}.png")
    if out.suffix.lower() != ".png":
        raise OutputError(f"--out {out}: expected a .png file name")
    for option, path in (("--out", out), ("--ply", Path(ply) if ply else None)):
        store = _store_around(path) if path is not None else None
        if store is not None:  # a file added inside a store fails its verify and travels with its copies
            raise OutputError(f"{option} {path}: inside the store {store}; write the picture outside it")
    sheet, info = contact_sheet(shard, frame)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet[..., ::-1]):
        raise StageError(f"{out}: could not write the PNG")
    click.echo(f"contact sheet: {out}  ({info['tiles']} tiles, {info['points']} J_geo points, "
               f"{100 * info['valid_fraction']:.0f}% of target pixels synthesised)")
    if "truth_error" in info:
        click.echo(f"  (no true view: {info['truth_error']})")
    if ply:
        kind = export_ply(shard, frame, ply)
        click.echo(f"cloud: {ply} ({kind})")


__all__ = ["inspect_cmd", "export_ply"]
