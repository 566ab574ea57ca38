"""Forward splatting of coloured points into a target image: the ExAug paper's algorithm.

Given, per frame, N points already projected into the target camera at off-grid
pixel coordinates ``uv`` (u along the width, v along the height, pixel centres at
integers), their depth (the ordering key: z-depth for perspective and fisheye
targets, range for an equirectangular one) and their colours, :func:`splat`
produces the synthetic target image.

``method="paper"`` is the appendix "Process of view synthesis" of the paper (steps
1, 2, 3), plus one documented addition (step 2b):

1. **Four intermediate images.**  Each point writes its colour into four images,
   one per corner of the pixel square around it: I_p1 at (ceil u, ceil v), I_p2 at
   (ceil u, floor v), I_p3 at (floor u, ceil v), I_p4 at (floor u, floor v).  In
   each image the nearest point wins a pixel (the paper writes far to near; we
   take the minimum of a key, which is the same thing).
2. **Merge.**  I_p = sum_k w_pk I_pk / sum_k w_pk over the images that filled the
   pixel, where w_pk is the weight of the point that won pixel p of image k:
   w_s = (sum_k l_k - l_s) / sum_k l_k, l_k = distance from (u, v) to its corner k.
   A point exactly on a pixel centre has all l_k = 0 and all four corners on that
   pixel; we give it w = 1 (the limit of the formula is ill-defined; 1 keeps it an
   ordinary contribution).
2b. **See-through test (our addition; ``visibility_radius`` 0 turns it off).**
   When the target magnifies a surface (a narrow field of view, or a camera nearer
   the surface than the source), its points land more than one pixel apart and
   the four corner images leave gaps in it; farther points behind the surface win
   those gaps ("bleeding": the background shows through a foreground surface)
   and, counted as filled, they also keep step 3 from running.  So after the
   merge, with z_p the depth of the nearest of pixel p's four winners: p is made
   blank when, along its row or along its column, *both* sides hold a merged
   pixel within ``visibility_radius`` px (default 3) whose depth is below
   z_p / (1 + ``visibility_tol``) (default 0.2), i.e. p is enclosed by a nearer
   surface.  A true background pixel beside a silhouette has the nearer surface
   on one side only and stays.  The depths tested are those of the merge (a blanked pixel
   still counts as a side for its neighbours), so the result does not depend on
   the order of evaluation.  Blanked pixels are filled by step 3 from the nearer
   surface around them.  Measured on the synthetic worlds (``exaug.stages.fidelity``)
   this is what lets the paper variant beat the nearest z-buffer for a
   narrow-FoV target (RealSense from GS); the nearest variant has no such step.
   (A depth tolerance inside the merge instead, blending only corner winners near
   the nearest one, was tried and lost 1-3 dB: it removes the blend across
   silhouettes that anti-aliases them.)
3. **Hole filling.**  "Fill the blank pixels with a weighted sum of the closest
   four pixels, similar to eq. (wsum)".  Our reading: for a blank pixel, the
   closest four are the nearest *filled* pixel (filled by step 2, not by the fill
   itself) in each of the four axis directions (left, right, up, down) within
   ``max_fill_distance`` pixels; with their distances l_s and L = sum l_s the
   weights are (L - l_s) / L, as in the merge (two neighbours: linear
   interpolation; one neighbour: a copy).  A blank pixel is filled only when at
   least ``fill_min_neighbours`` directions found a pixel (default 2: interior
   holes and sampling gaps are filled, the border of the seen region is not
   extrapolated); farther or less enclosed holes stay invalid.

``method="nearest"`` is the plain z-buffer at the rounded pixel, kept for comparison.

**Determinism.**  The winner of every pixel is decided by one ``scatter_reduce_``
with ``amin`` of an int64 key = (float32 bit pattern of the depth) << 32 | point
index, so the nearest point wins and ties go to the lower point index, never to
the order of duplicate writes; min is order-independent, so results are the same
run to run and on CPU and CUDA.  Colours and weights are then gathered and summed
in a fixed order.

**Speed.**  The four corner images need not be four scatters: a point's corners
follow from its floor cell (floor u, floor v) and whether its fractional parts
are non-zero (a point on a grid line has ceil = floor).  We scatter each point
once into one of four "class" planes of a padded cell buffer (class = (fu > 0,
fv > 0)) and build each intermediate image as the minimum of four shifted
planes; this is exactly the four-image z-buffer at a quarter of the scatter work.
Hole filling uses cumulative max/min index scans along rows and columns, then
flat gathers.  Its oracle is ``tests/splat_reference.py``, a per-point Python/numpy
implementation that follows the paper's text literally (sort far to near, overwrite),
which tests/test_splat.py holds it to.
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from exaug.pipeline import splat_kernel
from exaug.pipeline.render_defaults import (
    FILL_MIN_NEIGHBOURS,
    MAX_FILL_DISTANCE,
    VISIBILITY_RADIUS,
    VISIBILITY_TOL,
)

INT64_MAX = torch.iinfo(torch.int64).max
_ID_MASK = (1 << 32) - 1

__all__ = ["splat", "fill_holes", "bench"]


#: Sub-pixel bits of the target coordinates: positions are rounded to 1/256 px
#: (what GPU rasterisers guarantee), which makes floor/ceil exact integer
#: operations, puts points within 1/512 px of a pixel centre on it (an identity
#: render is exact despite projection round-off) and lets the merge weights come
#: from one small table.
SUBPIXEL_BITS = 8
_S = 1 << SUBPIXEL_BITS
_FINF_BITS = 0x7F800000  # float32 +inf bit pattern
#: Points per chunk: keeps the per-point temporaries in cache (measured optimum).
CHUNK_POINTS = 1 << 18

_WEIGHT_TABLES: dict = {}


def _weight_table(device) -> torch.Tensor:
    """(4, S*S + 1) float32: merge weight of corner k for a point whose sub-pixel code
    is fu_q * S + fv_q (fu = fu_q / S); the last entry is the "no point" dummy (0).
    Corners k = (su, sv) in ((0, 0), (1, 0), (0, 1), (1, 1)), s = 0 floor, 1 ceil.

    Computed in float32 with exactly the operation sequence of the compiled kernel
    (``splat_kernel``), which evaluates the formula per point instead of looking it up."""
    key = str(device)
    t = _WEIGHT_TABLES.get(key)
    if t is None:
        # numpy, not torch: torch's vectorised float32 sqrt is not correctly rounded,
        # numpy's (and the kernel's sqrtf) is, so both backends see the same bits.
        f = np.arange(_S, dtype=np.float32) * np.float32(1.0 / _S)
        fu = np.repeat(f[:, None], _S, 1)
        fv = np.repeat(f[None, :], _S, 0)
        cu = (fu > 0).astype(np.float32) - fu  # ceil - u; zero on a grid line
        cv = (fv > 0).astype(np.float32) - fv
        ls = []
        for su, sv in ((0, 0), (1, 0), (0, 1), (1, 1)):
            a = cu if su else fu
            b = cv if sv else fv
            ls.append(np.sqrt(a * a + b * b))
        L = ((ls[0] + ls[1]) + ls[2]) + ls[3]
        Ls = np.where(L > 0, L, np.float32(1.0))
        w = np.stack([np.where(L > 0, (L - lk) / Ls, np.float32(1.0)) for lk in ls]).astype(np.float32)
        t = torch.from_numpy(np.concatenate([w.reshape(4, _S * _S), np.zeros((4, 1), np.float32)], 1)).to(device)
        _WEIGHT_TABLES[key] = t
    return t


def _check(uv, depth, colors):
    if uv.ndim != 3 or uv.shape[-1] != 2:
        raise ValueError(f"uv must be (B, N, 2), got {tuple(uv.shape)}")
    B, N, _ = uv.shape
    if tuple(depth.shape) != (B, N):
        raise ValueError(f"depth must be (B, N) = {(B, N)}, got {tuple(depth.shape)}")
    if colors.ndim != 3 or tuple(colors.shape[:2]) != (B, N):
        raise ValueError(f"colors must be (B, N, C) with B, N = {(B, N)}, got {tuple(colors.shape)}")
    if N >= 1 << 31:
        raise ValueError("at most 2**31 - 1 points per frame")


def _quantise(uv: torch.Tensor, W: int, H: int, lo: int) -> torch.Tensor:
    """(b, N, 2) float -> int32 fixed point (1/S px), NaN and far-away points
    clamped to ``lo`` px outside the image (where nothing is read)."""
    q = uv.float() * _S
    torch.nan_to_num_(q, nan=lo * _S, posinf=(W + 1) * _S, neginf=lo * _S)
    q.round_()
    q[..., 0].clamp_(lo * _S, (W + 1) * _S)
    q[..., 1].clamp_(lo * _S, (H + 1) * _S)
    return q.to(torch.int32)


def _keys(depth: torch.Tensor) -> torch.Tensor:
    """(b, N) depth -> int64 keys (float32 bits << 32 | point index); no point = INT64_MAX."""
    b, N = depth.shape
    bits = depth.float().contiguous().view(torch.int32)
    # Positive finite float32 bit patterns sort like the floats: an exact key.
    bad = (bits <= 0) | (bits >= _FINF_BITS)  # <= 0 m, -0, negative, inf, NaN
    key = bits.to(torch.int64) << 32
    key |= torch.arange(N, device=depth.device, dtype=torch.int64)
    key.masked_fill_(bad, INT64_MAX)
    return key


def splat(uv: torch.Tensor, depth: torch.Tensor, colors: torch.Tensor, height: int, width: int,
          method: str = "paper", fill_holes: bool = True, *, max_fill_distance: int = MAX_FILL_DISTANCE,
          fill_min_neighbours: int = FILL_MIN_NEIGHBOURS, visibility_radius: int = VISIBILITY_RADIUS, visibility_tol: float = VISIBILITY_TOL,
          mask: torch.Tensor | None = None, backend: str = "auto",
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Splat coloured points into (height, width) target images.

    Args:
        uv: (B, N, 2) target pixel coordinates (u along width, v along height,
            pixel centres at integers), any float dtype; rounded to 1/256 px.
            Points outside the image (or NaN) simply do not land.
        depth: (B, N) ordering key, metres: smaller wins.  inf, NaN or <= 0 = no
            point (a point behind a pinhole target must come in as invalid).
        colors: (B, N, C) colours, any scale (integer dtypes become float32).
        height, width: target image size, px.
        method: "paper" (four corner images + merge, see the module docstring)
            or "nearest" (one z-buffer at the rounded pixel).
        fill_holes: fill blank pixels from the closest four filled pixels.
        max_fill_distance: farthest neighbour the fill looks at, px.
        fill_min_neighbours: directions (of 4) that must find a neighbour.
        visibility_radius, visibility_tol: the see-through test of the paper
            variant (module docstring, step 2b), px and relative depth; radius 0
            turns it off.  Ignored by "nearest".
        mask: optional (H, W) or (B, H, W) bool, the target pixels that exist
            (e.g. inside a fisheye circle); the rest is never valid.
        backend: "torch" (any device), "kernel" (the compiled CPU kernel of
            ``splat_kernel``, identical results) or "auto" (the kernel for float32
            CPU work when it is available, else torch).

    Returns:
        image: (B, C, H, W) float32/float64, contiguous, zero where invalid.
        valid: (B, H, W) bool, pixels that received colour.
    """
    if method not in ("paper", "nearest"):
        raise ValueError(f"method must be 'paper' or 'nearest', got {method!r}")
    _check(uv, depth, colors)
    H, W = int(height), int(width)
    if not colors.is_floating_point():
        colors = colors.float()
    B, N, C = colors.shape
    vis_r = int(visibility_radius) if method == "paper" else 0
    if vis_r < 0 or not visibility_tol >= 0:
        raise ValueError(f"visibility_radius must be >= 0 and visibility_tol >= 0, got {visibility_radius}, "
                         f"{visibility_tol}")
    if backend not in ("auto", "torch", "kernel"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'kernel', got {backend!r}")
    if backend != "torch" and _use_kernel(uv, depth, colors, C, backend):
        img, valid = splat_kernel.splat_cpu(uv, depth, colors, H, W, method == "paper",
                                            fill_holes, max_fill_distance, fill_min_neighbours,
                                            vis_r, _vis_factor(visibility_tol))
        return _apply_mask(img, valid, mask, B, H, W)
    step = max(1, CHUNK_POINTS // max(N, 1))
    imgs, vals = [], []
    for b0 in range(0, B, step):
        sl = slice(b0, min(B, b0 + step))
        if method == "paper":
            img, val, zimg = _paper_chunk(uv[sl], depth[sl], colors[sl], H, W)
            if vis_r > 0:
                img, val = _hide_see_through(img, val, zimg, vis_r, _vis_factor(visibility_tol))
        else:
            img, val = _nearest_chunk(uv[sl], depth[sl], colors[sl], H, W)
        if fill_holes:
            img, val = _fill(img, val, max_fill_distance, fill_min_neighbours)
        imgs.append(img)
        vals.append(val)
    img = imgs[0] if len(imgs) == 1 else torch.cat(imgs)
    valid = vals[0] if len(vals) == 1 else torch.cat(vals)
    return _apply_mask(img, valid, mask, B, H, W)


def _use_kernel(uv, depth, colors, C, backend) -> bool:
    ok = (uv.device.type == "cpu" and depth.device.type == "cpu" and colors.dtype == torch.float32
          and C <= splat_kernel.MAX_CHANNELS and colors.shape[1] < (1 << 31) - 1)
    if backend == "kernel":
        if not ok:
            raise ValueError("backend='kernel' needs CPU tensors, float32 colours and at most 16 channels")
        if not splat_kernel.available():
            raise RuntimeError(f"the render kernel is not available: {splat_kernel.build_error()}")
        return True
    return ok and splat_kernel.available()


def _apply_mask(img, valid, mask, B, H, W):
    if mask is not None:
        m = mask.to(device=img.device, dtype=torch.bool)
        m = m.expand(B, H, W) if m.ndim == 2 else m
        valid = valid & m
        img = img * valid.unsqueeze(1)
    return img, valid


def _planar(colors: torch.Tensor) -> torch.Tensor:
    """(b, N, C) -> (C, b*N) contiguous: 1-D gathers per channel are ~20x faster
    than gathering rows of C values."""
    b, N, C = colors.shape
    return colors.reshape(b * N, C).t().contiguous()


def _nearest_chunk(uv, depth, colors, H, W):
    b, N, C = colors.shape
    dev = colors.device
    q = _quantise(uv, W, H, -2)
    # round half up on the 1/S grid: (q + S/2) >> bits
    cell = (q + (_S // 2)) >> SUBPIXEL_BITS  # in [-2, W+1]
    Hp, Wp = H + 4, W + 4
    bi = torch.arange(b, device=dev, dtype=torch.int32).view(b, 1)
    idx = (bi * Hp + (cell[..., 1] + 2)) * Wp + (cell[..., 0] + 2)
    buf = torch.full((b * Hp * Wp,), INT64_MAX, dtype=torch.int64, device=dev)
    buf.scatter_reduce_(0, idx.reshape(-1).to(torch.int64), _keys(depth).reshape(-1), "amin", include_self=True)
    z = buf.view(b, Hp, Wp)[:, 2:2 + H, 2:2 + W]
    valid = z != INT64_MAX
    base = (torch.arange(b, device=dev, dtype=torch.int64) * N).view(b, 1, 1)
    gid = ((z & _ID_MASK).masked_fill_(~valid, 0) + base).reshape(-1)
    planar = _planar(colors)
    img = torch.stack([planar[c].index_select(0, gid).view(b, H, W) for c in range(C)], dim=1)
    img *= valid.unsqueeze(1)
    return img, valid


def _paper_chunk(uv, depth, colors, H, W):
    b, N, C = colors.shape
    dev = colors.device
    M = b * N
    q = _quantise(uv, W, H, -2)
    cell = q >> SUBPIXEL_BITS  # floor, in [-2, W+1]
    frac = q & (_S - 1)
    # Per point: sub-pixel code (indexes the weight table); one extra entry at
    # the end is the "no point" dummy whose code has weight 0 and colour 0.
    code = torch.empty(M + 1, dtype=torch.int32, device=dev)
    torch.bitwise_or(frac[..., 0] << SUBPIXEL_BITS, frac[..., 1], out=code[:M].view(b, N))
    code[M] = _S * _S
    planar = torch.zeros(C, M + 1, dtype=colors.dtype, device=dev)
    planar[:, :M].view(C, b, N).copy_(colors.permute(2, 0, 1))
    nz = frac != 0
    cls = nz[..., 0].to(torch.int32) * 2 + nz[..., 1]
    # Cells padded by two on each side: floor in [-1, W-1] can put a corner into
    # the image; clamped (far/NaN) points sit in rows/columns that are never read.
    Hp, Wp = H + 4, W + 4
    bi = torch.arange(b, device=dev, dtype=torch.int32).view(b, 1)
    idx = ((bi * 4 + cls) * Hp + (cell[..., 1] + 2)) * Wp + (cell[..., 0] + 2)
    # Empty cells hold a sentinel larger than every real key whose point index
    # resolves to the dummy entry M for that frame (index M - b*N).
    sentinel = (_FINF_BITS << 32) + (M - torch.arange(b, device=dev, dtype=torch.int64) * N)
    buf = sentinel.view(b, 1).expand(b, 4 * Hp * Wp).contiguous().view(-1)
    buf.scatter_reduce_(0, idx.reshape(-1).to(torch.int64), _keys(depth).reshape(-1), "amin", include_self=True)
    P = buf.view(b, 4, Hp, Wp)

    table = _weight_table(dev)
    base = (torch.arange(b, device=dev, dtype=torch.int64) * N).view(b, 1, 1)
    num: list = [None] * C
    den = None
    zmin = None
    for k, (su, sv) in enumerate(((0, 0), (1, 0), (0, 1), (1, 1))):
        # Corner k of a point in cell (v0, u0) of class (du, dv) lands on pixel
        # (v0 + sv*dv, u0 + su*du): pixel q reads cell q - (sv*dv, su*du).
        zk = None
        for c in range(4):
            oy = 2 - sv * (c % 2)
            ox = 2 - su * (c // 2)
            plane = P[:, c, oy:oy + H, ox:ox + W]
            zk = plane if zk is None else torch.minimum(zk, plane)
        zmin = zk if zmin is None else torch.minimum(zmin, zk)
        gid = ((zk & _ID_MASK) + base).view(-1)
        wk = table[k].index_select(0, code.index_select(0, gid)).view(b, H, W).to(colors.dtype)
        for ch in range(C):
            term = planar[ch].index_select(0, gid).view(b, H, W)
            term *= wk
            if num[ch] is None:
                num[ch] = term
            else:
                num[ch] += term
        den = wk if den is None else den + wk
    valid = den > 0  # every real point has a positive weight at each of its corners
    den.masked_fill_(~valid, 1.0)
    img = torch.stack(num, dim=1)
    img /= den.unsqueeze(1)
    # the nearest winner's depth per pixel (+inf where no image has a winner)
    zimg = (zmin >> 32).to(torch.int32).view(torch.float32)
    return img, valid, zimg


def _vis_factor(tol: float) -> float:
    """1 + tol rounded to float32 (both backends multiply by exactly this value)."""
    return float(np.float32(1.0 + float(tol)))


def _hide_see_through(img, valid, zimg, r: int, factor: float):
    """Step 2b: blank merged pixels whose depth exceeds ``factor`` times the nearest
    merged depth on *both* sides along the row or along the column (offsets 1..r).
    img (b, C, H, W), valid (b, H, W), zimg (b, H, W) float32 (+inf = blank)."""
    b, H, W = zimg.shape
    P = torch.nn.functional.pad(zimg.unsqueeze(1), (r, r, r, r), value=float("inf")).squeeze(1)
    f = torch.tensor(factor, dtype=torch.float32, device=zimg.device)
    hide = torch.zeros_like(valid)
    for dy, dx in ((0, 1), (1, 0)):
        sides = []
        for sgn in (1, -1):
            m = None
            for s_ in range(1, r + 1):
                oy, ox = r + sgn * s_ * dy, r + sgn * s_ * dx
                sh = P[:, oy:oy + H, ox:ox + W]
                m = sh if m is None else torch.minimum(m, sh)
            sides.append(m * f)
        hide |= (zimg > sides[0]) & (zimg > sides[1])
    hide &= valid
    if not bool(hide.any()):
        return img, valid
    valid = valid & ~hide
    img = img * valid.unsqueeze(1)
    return img, valid


def fill_holes(image: torch.Tensor, valid: torch.Tensor, max_distance: int = MAX_FILL_DISTANCE, min_neighbours: int = FILL_MIN_NEIGHBOURS):
    """Fill blank pixels of ``image`` (B, C, H, W) from the closest filled pixel in each
    of the four axis directions (see the module docstring).  Returns new (image, valid)."""
    return _fill(image.contiguous(), valid, max_distance, min_neighbours)


def _fill(img: torch.Tensor, valid: torch.Tensor, max_distance: int, min_neighbours: int):
    """img (B, C, H, W) contiguous, valid (B, H, W) -> filled copies (or the inputs
    themselves when nothing is to fill)."""
    B, C, H, W = img.shape
    dev = img.device
    if max_distance <= 0:
        return img, valid
    pos = (~valid).reshape(-1).nonzero().squeeze(1)  # flat (b, v, u) indices of blank pixels
    if pos.numel() == 0 or pos.numel() == valid.numel():
        return img, valid
    it = torch.int32
    jj = torch.arange(W, device=dev, dtype=it).view(1, 1, W)
    ii = torch.arange(H, device=dev, dtype=it).view(1, H, 1)
    # Nearest filled index at or before each pixel by a running max; "after" is
    # the same scan on the flipped mask (index W or H = none).
    left = torch.where(valid, jj, -1).cummax(dim=2).values
    right = (W - 1) - torch.where(valid.flip(2), jj, -1).cummax(dim=2).values.flip(2)
    up = torch.where(valid, ii, -1).cummax(dim=1).values
    down = (H - 1) - torch.where(valid.flip(1), ii, -1).cummax(dim=1).values.flip(1)
    pu = (pos % W).to(it)
    pv = ((pos // W) % H).to(it)
    pb = pos // (H * W)
    rowstart = pos - pu  # flat index of (b, v, 0)
    colstart = pos - pv * W  # flat index of (b, 0, u)
    cands = []
    for arr, horizontal in ((left, True), (right, True), (up, False), (down, False)):
        at = arr.reshape(-1).index_select(0, pos)
        if horizontal:
            dist = (pu - at).abs()
            inside = (at >= 0) & (at < W)
            flat = rowstart + at.clamp(0, W - 1)
        else:
            dist = (pv - at).abs()
            inside = (at >= 0) & (at < H)
            flat = colstart + at.clamp(0, H - 1) * W
        found = inside & (dist <= max_distance)
        cands.append((torch.where(found, dist, 0).to(img.dtype), found, flat))
    n = cands[0][1].to(it) + cands[1][1] + cands[2][1] + cands[3][1]
    ok = n >= max(1, min_neighbours)
    if not bool(ok.any()):
        return img, valid
    sel = ok.nonzero().squeeze(1)
    cands = [(d.index_select(0, sel), f.index_select(0, sel), fl.index_select(0, sel)) for d, f, fl in cands]
    n = n.index_select(0, sel)
    pos = pos.index_select(0, sel)
    pb = pb.index_select(0, sel)
    Ltot = cands[0][0] + cands[1][0] + cands[2][0] + cands[3][0]
    single = n == 1
    Lsafe = torch.where(Ltot > 0, Ltot, 1.0)
    ws = [torch.where(single, 1.0, (Ltot - d) / Lsafe) * f for d, f, _ in cands]
    wsum = ws[0] + ws[1] + ws[2] + ws[3]
    out = img.clone()
    planes = img.reshape(B, C, H * W).transpose(0, 1).reshape(C, B * H * W)  # (C, B*H*W) copy
    # pixel p of frame b, channel c sits at out.view(-1)[(b*C + c)*H*W + (p - b*H*W)]
    dst0 = pos + pb * ((C - 1) * H * W)
    for ch in range(C):
        plane = planes[ch]
        acc = None
        for w, (_, _, flat) in zip(ws, cands):
            term = plane.index_select(0, flat) * w
            acc = term if acc is None else acc + term
        out.view(-1).index_copy_(0, dst0 + ch * H * W, (acc / wsum).to(img.dtype))
    vout = valid.clone()
    vout.view(-1).index_fill_(0, pos, True)
    return out, vout


def _bench_inputs(B: int, src_hw=(128, 416), dst_hw=(128, 128), seed: int = 0, device="cpu"):
    """A plausible workload without a camera model: a 416x128 source grid warped
    smoothly (wide-to-narrow, with a radial term) into the 128x128 target, with
    a depth field that has occlusion edges, so splats collide and leave holes."""
    g = torch.Generator().manual_seed(seed)
    sh, sw = src_hw
    th, tw = dst_hw
    vv, uu = torch.meshgrid(torch.arange(sh, dtype=torch.float32), torch.arange(sw, dtype=torch.float32),
                            indexing="ij")
    x = (uu - (sw - 1) / 2) / (sw / 2)
    y = (vv - (sh - 1) / 2) / (sh / 2)
    r2 = x * x + y * y
    uvs, ds, cs = [], [], []
    for _ in range(B):
        s = 1.0 + 0.3 * float(torch.rand(1, generator=g))
        u = (tw - 1) / 2 + x * (1 + 0.15 * r2) * tw * 0.5 * s + float(torch.randn(1, generator=g))
        v = (th - 1) / 2 + y * (1 + 0.15 * r2) * th * 0.5 * s
        d = 2.0 + 3.0 * (x > 0.2).float() + torch.rand(sh, sw, generator=g) * 0.1
        uvs.append(torch.stack([u, v], -1).reshape(-1, 2))
        ds.append(d.reshape(-1))
        cs.append(torch.rand(sh * sw, 3, generator=g))
    return torch.stack(uvs).to(device), torch.stack(ds).to(device), torch.stack(cs).to(device)


def bench(batch: int = 64, repeats: int = 5, device: str = "cpu", threads: int | None = 2) -> dict:
    """Frames/s of :func:`splat` for a 416x128 source -> 128x128 target, batched,
    hole filling included, measured in the same run: the paper algorithm and the
    nearest z-buffer, each with the compiled CPU kernel (when available) and with
    torch.  Medians of
    ``repeats``.  ``threads`` (default 2, the target machine's cores; None = torch's
    current count) is used for the headline figures; the kernel's paper variant is
    also measured on 1 thread (``splat_paper_kernel_1thread_fps``) to show the
    scaling.  ``load_average`` is the 1-minute load when the run started (the
    figures are only comparable on an otherwise idle machine)."""
    prev_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    uv, d, c = _bench_inputs(batch, device=device)

    def timed(fn, reps):
        ts = []
        for _ in range(reps):
            if device != "cpu":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn()
            if device != "cpu":
                torch.cuda.synchronize()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    out = {"splat_batch": batch, "splat_device": device, "splat_threads": torch.get_num_threads(),
           "splat_kernel_available": device == "cpu" and splat_kernel.available(),
           "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")}
    backends = ["torch"] + (["kernel"] if out["splat_kernel_available"] else [])
    with torch.no_grad():
        for be in backends:
            for m in ("paper", "nearest"):
                splat(uv, d, c, 128, 128, method=m, backend=be)  # warm-up
                t = timed(lambda m=m, be=be: splat(uv, d, c, 128, 128, method=m, backend=be), repeats)
                out[f"splat_{m}_{be}_fps"] = batch / t
        if out["splat_kernel_available"]:
            nt = torch.get_num_threads()
            torch.set_num_threads(1)
            t = timed(lambda: splat(uv, d, c, 128, 128, method="paper", backend="kernel"), repeats)
            out["splat_paper_kernel_1thread_fps"] = batch / t
            torch.set_num_threads(nt)
    best = "kernel" if out["splat_kernel_available"] else "torch"
    out["splat_paper_fps"] = out[f"splat_paper_{best}_fps"]
    out["splat_nearest_fps"] = out[f"splat_nearest_{best}_fps"]
    torch.set_num_threads(prev_threads)
    return out


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(bench(), indent=2))
