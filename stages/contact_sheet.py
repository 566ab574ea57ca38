"""Contact sheets of shard frames: the picture of one frame of a shard store that ``exaug inspect``
writes and the pictures stage makes for every target camera's shards (stages/inspect.py has the
layout of the tiles).
"""

from __future__ import annotations

import numpy as np

from exaug.pipeline.errors import StageError
from exaug.pipeline.truth import truth_folder
from exaug.synth import load_episode_world

TILE_H = 192


def _tile(img: np.ndarray, title: str, h: int = TILE_H) -> np.ndarray:
    import cv2  # lazy: loads cv2

    img = np.ascontiguousarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    scale = h / img.shape[0]
    w = max(1, int(round(img.shape[1] * scale)))
    interp = cv2.INTER_NEAREST if scale >= 1 else cv2.INTER_AREA
    t = cv2.resize(img, (w, h), interpolation=interp)
    bar = np.full((22, w, 3), 32, np.uint8)
    # shrink the font until the title fits the tile (narrow tiles: the top view)
    fs = 0.45
    while fs > 0.25 and cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)[0][0] > w - 8:
        fs -= 0.05
    cv2.putText(bar, title, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, fs, (235, 235, 235), 1, cv2.LINE_AA)
    return np.concatenate([bar, t], 0)


def depth_colour(depth: np.ndarray) -> np.ndarray:
    """z-depth (H, W) m -> RGB uint8 (log depth, turbo colour map, near = red, stretched
    between its 10th and 95th percentiles; black = no depth)."""
    import cv2  # lazy: loads cv2

    d = np.asarray(depth, np.float32)
    ok = np.isfinite(d) & (d > 0)
    ld = np.zeros_like(d)
    ld[ok] = -np.log(d[ok])
    # Percentiles, not min/max: the z-depth of a wide lens tends to 0 at its rim (a thin
    # ring of huge inverse depth), which would flatten the whole interior into one colour.
    lo, hi = (np.percentile(ld[ok], [10, 95]) if ok.any() else (0.0, 1.0))
    g = np.clip((ld - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    c = cv2.applyColorMap(g, cv2.COLORMAP_TURBO)[..., ::-1].copy()
    c[~ok] = 0
    return c


def top_view(points: np.ndarray, radius: float, band: tuple[float, float], size: int = 256) -> np.ndarray:
    """J_geo cloud (P, 3) robot frame -> (size, size, 3) RGB bird's-eye view; band (lo, hi) [m] the
    shard's body height band (shades the points by height within it)."""
    import cv2  # lazy: loads cv2

    img = np.full((size, size, 3), 16, np.uint8)
    extent = max(radius, 1.0) * 1.05
    s = (size - 1) / (2 * extent)
    cx, cy = size / 2, size - 1 - 0.1 * size  # robot near the bottom, looking up
    s = min(s, (size * 0.85) / extent)

    def px(x, y):  # robot x forward -> up; y left -> left
        return (cx - y * s, cy - x * s)

    for m in range(-int(extent) - 1, int(extent) + 2):
        a, b = px(m, -extent), px(m, extent)
        cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (48, 48, 48), 1)
        a, b = px(-extent, m), px(extent, m)
        cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (48, 48, 48), 1)
    cv2.circle(img, (int(cx), int(cy)), int(radius * s), (90, 90, 160), 1, cv2.LINE_AA)
    if len(points):
        u, v = px(points[:, 0], points[:, 1])
        t = np.clip((points[:, 2] - band[0]) / max(band[1] - band[0], 1e-6), 0, 1)
        col = cv2.applyColorMap((t * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS)[:, 0, ::-1]
        ok = (u >= 0) & (u < size) & (v >= 0) & (v < size)
        img[v[ok].astype(int), u[ok].astype(int)] = col[ok]
    cv2.circle(img, (int(cx), int(cy)), 4, (255, 80, 80), -1, cv2.LINE_AA)
    cv2.line(img, (int(cx), int(cy)), (int(cx), int(cy - 14)), (255, 80, 80), 2)
    return img


def source_stores(shard):
    """(EpisodeStore, DepthStore) named by the shard's ``inputs`` attribute, or (None, None)."""
    from exaug.pipeline.stores import DepthStore, EpisodeStore  # lazy: loads numcodecs, zarr

    ins = shard.attrs.get("inputs") or {}
    try:
        es = EpisodeStore((shard.path.parent / ins["episodes"]).resolve())
        ds = DepthStore((shard.path.parent / ins["depth"]).resolve())
        return es, ds
    except Exception:  # noqa: BLE001 - moved or deleted inputs just mean fewer tiles
        return None, None


def contact_sheet(shard_path, frame: int):
    """(sheet RGB uint8, info dict) for frame ``frame`` of a shard store."""
    from exaug.pipeline.cameras import Camera  # lazy: loads torch
    from exaug.pipeline.stores import ShardStore  # lazy: loads numcodecs, zarr

    sh = ShardStore(shard_path)
    if not 0 <= frame < sh.n_frames:
        raise StageError(f"{sh.path}: frame {frame} out of range (the shard has {sh.n_frames} frames)")
    tiles = []
    info = {"frame": frame, "shard": str(sh.path)}
    es, ds = source_stores(sh)
    if es is not None:
        tiles.append(_tile(np.asarray(es.data["rgb"][frame]), f"source {sh.attrs.get('dataset')} #{frame}"))
        tiles.append(_tile(depth_colour(np.asarray(ds.data["depth"][frame], np.float32)),
                           f"depth ({ds.attrs.get('estimator')})"))
    img = sh.image(frame).copy()
    valid = np.asarray(sh.data["valid"][frame])
    img[~valid] = (255, 0, 255)
    tiles.append(_tile(img, f"synthetic {sh.attrs.get('camera_name')} ({sh.attrs.get('method')})"))
    if truth_folder(sh) is not None:
        try:
            world = load_episode_world(sh, int(np.asarray(sh.data["episode"][frame])))
            rgb, _ = world.render(Camera.from_manifest(sh.attrs["camera"]), np.asarray(sh.data["pose"][frame]))
            tiles.append(_tile(rgb, "true target view"))
        except Exception as ex:  # noqa: BLE001 - the sheet is still useful without it
            info["truth_error"] = str(ex)
    pts, w = sh.cloud(frame)
    band = sh.attrs["height_band"]  # every shard records the band its clouds were cut to
    tiles.append(_tile(top_view(pts, float(sh.attrs.get("cloud_radius") or 3.0), band),
                       f"J_geo cloud from above ({len(pts)} pts)"))
    sheet = np.concatenate([np.pad(t, ((0, 0), (0, 6), (0, 0))) for t in tiles], 1)
    info.update(points=int(len(pts)), valid_fraction=float(valid.mean()), tiles=len(tiles))
    return sheet, info

__all__ = ["contact_sheet", "depth_colour", "source_stores", "top_view"]
