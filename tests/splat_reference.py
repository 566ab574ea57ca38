"""The per-point reference of the splat (pipeline/splat.py): the paper's text, literally (plain
Python loops, far to near, overwrite).  The test oracle of tests/test_splat.py, not shipped."""

from __future__ import annotations

import math

import numpy as np

from exaug.pipeline.render_defaults import (
    FILL_MIN_NEIGHBOURS,
    MAX_FILL_DISTANCE,
    VISIBILITY_RADIUS,
    VISIBILITY_TOL,
)
from exaug.pipeline.splat import _S, _vis_factor


def splat_reference(uv, depth, colors, height: int, width: int, method: str = "paper",
                    fill_holes: bool = True, *, max_fill_distance: int = MAX_FILL_DISTANCE, fill_min_neighbours: int = FILL_MIN_NEIGHBOURS,
                    visibility_radius: int = VISIBILITY_RADIUS, visibility_tol: float = VISIBILITY_TOL):
    """Same contract as :func:`splat` (numpy or torch in, numpy out: image (B, C, H, W)
    float64, valid (B, H, W) bool), one point and one pixel at a time.

    Coordinates are rounded to the same 1/256 px grid.  Points are written far
    to near (ties: higher index first, so the lower index ends on top),
    overwriting, as the paper describes; the see-through test (step 2b) compares
    each merged pixel with its row and column neighbours; the hole fill walks from
    each blank pixel in the four axis directions.  For tests and as the speed
    baseline; it is slow by design.
    """
    uv = np.asarray(uv.cpu() if hasattr(uv, "cpu") else uv, dtype=np.float32)
    depth = np.asarray(depth.cpu() if hasattr(depth, "cpu") else depth, dtype=np.float32)
    colors = np.asarray(colors.cpu() if hasattr(colors, "cpu") else colors, dtype=np.float64)
    B, N, _ = uv.shape
    C = colors.shape[2]
    H, W = int(height), int(width)
    out = np.zeros((B, C, H, W))
    outv = np.zeros((B, H, W), dtype=bool)
    for b in range(B):
        order = sorted(range(N), key=lambda i: (float(depth[b, i]), i), reverse=True)
        if method == "nearest":
            img = np.zeros((H, W, C))
            val = np.zeros((H, W), dtype=bool)
        else:
            imgs = np.zeros((4, H, W, C))
            ws = np.zeros((4, H, W))
            vals = np.zeros((4, H, W), dtype=bool)
            zs = np.zeros((4, H, W), dtype=np.float32)
        for i in order:
            d = float(depth[b, i])
            if not (d > 0 and math.isfinite(d)):
                continue
            u, v = float(uv[b, i, 0]), float(uv[b, i, 1])
            if not (math.isfinite(u) and math.isfinite(v)):
                continue
            # the same 1/256 px fixed point as splat() (round half to even)
            qu = float(np.round(np.float32(u) * np.float32(_S)))
            qv = float(np.round(np.float32(v) * np.float32(_S)))
            u, v = qu / _S, qv / _S
            if method == "nearest":
                pu, pv = math.floor((qu + _S // 2) / _S), math.floor((qv + _S // 2) / _S)  # half up
                if 0 <= pu < W and 0 <= pv < H:
                    img[pv, pu] = colors[b, i]
                    val[pv, pu] = True
                continue
            fl_u, ce_u = math.floor(u), math.ceil(u)
            fl_v, ce_v = math.floor(v), math.ceil(v)
            corners = ((fl_u, fl_v), (ce_u, fl_v), (fl_u, ce_v), (ce_u, ce_v))
            ls = [math.hypot(cu - u, cv - v) for cu, cv in corners]
            L = sum(ls)
            for k, (cu, cv) in enumerate(corners):
                if 0 <= cu < W and 0 <= cv < H:
                    imgs[k, cv, cu] = colors[b, i]
                    zs[k, cv, cu] = d
                    ws[k, cv, cu] = (L - ls[k]) / L if L > 0 else 1.0
                    vals[k, cv, cu] = True
        if method != "nearest":
            img = np.zeros((H, W, C))
            val = vals.any(0)
            for y in range(H):
                for x in range(W):
                    if val[y, x]:
                        wsum = sum(ws[k, y, x] for k in range(4) if vals[k, y, x])
                        img[y, x] = sum(ws[k, y, x] * imgs[k, y, x] for k in range(4) if vals[k, y, x]) / wsum
            if visibility_radius > 0:
                # step 2b: the nearest winner's depth per pixel, then the two-sided test
                zpix = np.where(vals, zs, np.inf).min(0).astype(np.float32)
                f = np.float32(_vis_factor(visibility_tol))
                r = int(visibility_radius)
                hide = np.zeros((H, W), dtype=bool)
                for y in range(H):
                    for x in range(W):
                        if not val[y, x]:
                            continue
                        for dy, dx in ((0, 1), (1, 0)):
                            sides = []
                            for sgn in (1, -1):
                                near = [zpix[y + sgn * s * dy, x + sgn * s * dx] for s in range(1, r + 1)
                                        if 0 <= y + sgn * s * dy < H and 0 <= x + sgn * s * dx < W]
                                sides.append(np.float32(min(near, default=np.inf)) * f)
                            if zpix[y, x] > sides[0] and zpix[y, x] > sides[1]:
                                hide[y, x] = True
                val &= ~hide
                img[hide] = 0
        if fill_holes and max_fill_distance > 0:
            src, srcv = img.copy(), val.copy()
            for y in range(H):
                for x in range(W):
                    if srcv[y, x]:
                        continue
                    found = []
                    for dy, dx in ((0, -1), (0, 1), (-1, 0), (1, 0)):
                        for s in range(1, max_fill_distance + 1):
                            yy, xx = y + dy * s, x + dx * s
                            if not (0 <= yy < H and 0 <= xx < W):
                                break
                            if srcv[yy, xx]:
                                found.append((s, src[yy, xx]))
                                break
                    if len(found) < max(1, fill_min_neighbours):
                        continue
                    L = sum(s for s, _ in found)
                    if len(found) == 1:
                        img[y, x] = found[0][1]
                    else:
                        ww = [(L - s) / L for s, _ in found]
                        img[y, x] = sum(w * c for w, (_, c) in zip(ww, found)) / sum(ww)
                    val[y, x] = True
        out[b] = img.transpose(2, 0, 1)
        outv[b] = val
    return out, outv


# ----------------------------------------------------------------------------
# Benchmark
