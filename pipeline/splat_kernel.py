"""A compiled CPU kernel for :func:`exaug.pipeline.splat.splat` (same results, bit for bit), and
for the whole per-frame view synthesis around it (:func:`synth_cpu`, the same bytes as torch).

The torch implementation in ``splat.py`` is the portable one (CPU and CUDA) and the
specification; this is the same algorithm as one C loop nest per frame (quantise,
z-buffer, four-corner merge, hole fill); frames are split over
``torch.get_num_threads()`` Python threads (the call releases the GIL).  Every
floating-point operation is the one the torch code does, in the same order, with
FMA contraction off, so the outputs are identical (``tests/test_splat.py`` checks
it).  The source is compiled with the system C compiler on first use into
``$XDG_CACHE_HOME/exaug`` (default ``~/.cache/exaug``), keyed by its hash and the CPU
flags it was built for; when no compiler is available (or ``EXAUG_SPLAT_KERNEL=0``),
:func:`available` is False and ``splat`` (and ``viewsynth.synthesize``) use torch.

:func:`synth_cpu` is the render stage's per-frame chain in the same library: back-projection
with the flying-pixel mask and the sky (``backproject.colored_cloud``), mount to mount and the
target's projection (``viewsynth.lens_keys``: pinhole and Kannala-Brandt lenses, so also each
lens of a ``dual_fisheye``), the splat above, the lens masks and the uint8 image
(``viewsynth.render_frames``), one frame at a time while it is in cache instead of a dozen
passes of torch over float64 temporaries.  It does the torch code's operations in its order
and precision, where torch fuses (``addcmul``, MKL's 3x3 ``matmul``, the float32 ``norm``: fused
multiply-adds) with ``fmaf`` in the same places, so it gives the same bytes; the one
difference is that ``sqrt`` and ``atan2`` of float64 come from libm's correctly rounded
``sqrt`` and a vectorisable fdlibm ``atan2`` (1.3 ulp) where torch uses its vectorised Sleef
(``sqrt`` is not correctly rounded there either); a float64 that differs in its last bit moves
a float32 pixel coordinate with a probability of about 1e-8, and a 1/256-px splat position
with about 1e-11 (never seen: ``tests/test_render.py`` compares the bytes).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import re
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np
import torch

_SRC = r"""
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>

#define SB 8
#define S (1 << SB)
#define FINF 0x7F800000
#define IDMASK 0xFFFFFFFFLL

static inline float quant(float x, int lo, int hi_px) {
    /* torch: q = x * S; nan_to_num(nan=lo*S, posinf=hi*S, neginf=lo*S); round (half even); clamp */
    float q = x * (float)S;
    if (isnan(q)) q = (float)(lo * S);
    else if (isinf(q)) q = q > 0 ? (float)(hi_px * S) : (float)(lo * S);
    /* Round half to even without a libm call: clamp into +-2^22 first (values
       beyond are clamped below anyway), then the 1.5 * 2^23 trick (exact in the
       default rounding mode; no fast-math, so the compiler keeps it). */
    if (q > 4194304.0f) q = 4194304.0f;
    if (q < -4194304.0f) q = -4194304.0f;
    volatile float magic = 12582912.0f;
    q = (q + magic) - magic;
    if (q < (float)(lo * S)) q = (float)(lo * S);
    if (q > (float)(hi_px * S)) q = (float)(hi_px * S);
    return q;
}

static inline int quantv(float x, int lo, int hi_px) {
    /* the same value as quant(), branch-free so that the loop vectorises */
    float q = x * (float)S;
    q = (q != q) ? (float)(lo * S) : q;
    q = q > 4194304.0f ? 4194304.0f : q;
    q = q < -4194304.0f ? -4194304.0f : q;
    q = (q + 12582912.0f) - 12582912.0f;  /* round half to even (|q| <= 2^22) */
    q = q < (float)(lo * S) ? (float)(lo * S) : q;
    q = q > (float)(hi_px * S) ? (float)(hi_px * S) : q;
    return (int)q;
}

static void fill_frame(float *img, const uint8_t *valid0, uint8_t *valid, int C, int H, int W,
                       int maxd, int minn, int32_t *scan) {
    int32_t *left = scan, *right = scan + H * W, *up = scan + 2 * H * W, *down = scan + 3 * H * W;
    for (int y = 0; y < H; y++) {
        int last = -1;
        for (int x = 0; x < W; x++) { if (valid0[y * W + x]) last = x; left[y * W + x] = last; }
        last = W;
        for (int x = W - 1; x >= 0; x--) { if (valid0[y * W + x]) last = x; right[y * W + x] = last; }
    }
    for (int x = 0; x < W; x++) {
        int last = -1;
        for (int y = 0; y < H; y++) { if (valid0[y * W + x]) last = y; up[y * W + x] = last; }
        last = H;
        for (int y = H - 1; y >= 0; y--) { if (valid0[y * W + x]) last = y; down[y * W + x] = last; }
    }
    int need = minn < 1 ? 1 : minn;
    for (int y = 0; y < H; y++) for (int x = 0; x < W; x++) {
        int p = y * W + x;
        if (valid0[p]) continue;
        int at[4] = {left[p], right[p], up[p], down[p]};
        int dist[4] = {x - at[0], at[1] - x, y - at[2], at[3] - y};
        int inside[4] = {at[0] >= 0, at[1] < W, at[2] >= 0, at[3] < H};
        int flat[4];
        int found[4], n = 0;
        float d[4];
        for (int k = 0; k < 4; k++) {
            if (dist[k] < 0) dist[k] = -dist[k];
            found[k] = inside[k] && dist[k] <= maxd;
            d[k] = found[k] ? (float)dist[k] : 0.0f;
            n += found[k];
        }
        if (n < need) continue;
        flat[0] = y * W + (at[0] < 0 ? 0 : at[0]);
        flat[1] = y * W + (at[1] > W - 1 ? W - 1 : at[1]);
        flat[2] = (at[2] < 0 ? 0 : at[2]) * W + x;
        flat[3] = (at[3] > H - 1 ? H - 1 : at[3]) * W + x;
        float L = d[0] + d[1];
        L = L + d[2];
        L = L + d[3];
        float Ls = L > 0 ? L : 1.0f;
        float w[4];
        for (int k = 0; k < 4; k++) {
            float wk = (n == 1) ? 1.0f : (L - d[k]) / Ls;
            w[k] = wk * (found[k] ? 1.0f : 0.0f);
        }
        float ws = w[0] + w[1];
        ws = ws + w[2];
        ws = ws + w[3];
        for (int c = 0; c < C; c++) {
            const float *pl = img + (size_t)c * H * W;
            float acc = pl[flat[0]] * w[0];
            for (int k = 1; k < 4; k++) { float t = pl[flat[k]] * w[k]; acc = acc + t; }
            img[(size_t)c * H * W + p] = acc / ws;
        }
        valid[p] = 1;
    }
}

/* Scratch of one thread: allocated once per call, not per frame (per-frame malloc of these
   sizes would mmap and fault pages every frame). */
typedef struct {
    int N, C, H, W, paper, visr;
    int64_t *buf;
    float *rec;      /* per point: 4 corner weights then C colours (one cache-friendly record; +1 dummy) */
    int32_t *qu, *qv;
    float *w4;
    int32_t *scan;
    uint8_t *valid0;
    float *zimg;     /* merged depth, padded by visr on each side with +inf (the see-through test) */
} SplatScratch;

static void splat_scratch_free(SplatScratch *s) {
    free(s->buf); free(s->rec); free(s->qu); free(s->qv); free(s->w4); free(s->scan); free(s->valid0);
    free(s->zimg);
}

static int splat_scratch_alloc(SplatScratch *s, int N, int C, int H, int W, int paper, int visr) {
    int Hp = H + 4, Wp = W + 4, planes = paper ? 4 : 1, R = 4 + C;
    int Hz = H + 2 * visr, Wz = W + 2 * visr;
    s->N = N; s->C = C; s->H = H; s->W = W; s->paper = paper; s->visr = visr;
    s->buf = (int64_t *)malloc(sizeof(int64_t) * (size_t)planes * Hp * Wp);
    s->rec = (float *)malloc(sizeof(float) * (size_t)(N + 1) * R);
    s->qu = (int32_t *)malloc(sizeof(int32_t) * (size_t)(N + 1));
    s->qv = (int32_t *)malloc(sizeof(int32_t) * (size_t)(N + 1));
    s->w4 = (float *)malloc(sizeof(float) * 4 * (size_t)(N + 1));
    s->scan = (int32_t *)malloc(sizeof(int32_t) * (size_t)4 * H * W);
    s->valid0 = (uint8_t *)malloc((size_t)H * W);
    s->zimg = (float *)malloc(sizeof(float) * (size_t)Hz * Wz);
    if (s->buf && s->rec && s->qu && s->qv && s->w4 && s->scan && s->valid0 && s->zimg) return 0;
    splat_scratch_free(s);
    return 1;
}

/* One frame: uv (N,2), depth (N), colors (N,C) -> out (C,H,W), vout (H,W). */
static void splat_frame(SplatScratch *sc, const float *fu, const float *fd, const float *fc,
                        int fill, int maxd, int minn, float visf, float *out, uint8_t *vout) {
    const int N = sc->N, C = sc->C, H = sc->H, W = sc->W, paper = sc->paper, visr = sc->visr;
    const int Hp = H + 4, Wp = W + 4, planes = paper ? 4 : 1, R = 4 + C;
    const int Hz = H + 2 * visr, Wz = W + 2 * visr;
    int64_t *buf = sc->buf;
    float *rec = sc->rec, *w4 = sc->w4, *zimg = sc->zimg;
    int32_t *qu = sc->qu, *qv = sc->qv, *scan = sc->scan;
    uint8_t *valid0 = sc->valid0;
    {
        int64_t sentinel = paper ? (((int64_t)FINF << 32) + N) : INT64_MAX;
        for (size_t j = 0; j < (size_t)planes * Hp * Wp; j++) buf[j] = sentinel;
        /* pass 1 (vectorisable): fixed-point coordinates, as splat._quantise */
        for (int i = 0; i < N; i++) {
            qu[i] = quantv(fu[2 * i], -2, W + 1);
            qv[i] = quantv(fu[2 * i + 1], -2, H + 1);
        }
        if (paper) {
            /* pass 2 (vectorisable): corner weights, the float32 sequence of splat._weight_table */
            for (int i = 0; i < N; i++) {
                int fru = qu[i] & (S - 1), frv = qv[i] & (S - 1);
                float fu_ = (float)fru * (1.0f / S), fv_ = (float)frv * (1.0f / S);
                float cu_ = (fru > 0 ? 1.0f : 0.0f) - fu_, cv_ = (frv > 0 ? 1.0f : 0.0f) - fv_;
                float l0 = sqrtf(fu_ * fu_ + fv_ * fv_), l1 = sqrtf(cu_ * cu_ + fv_ * fv_);
                float l2 = sqrtf(fu_ * fu_ + cv_ * cv_), l3 = sqrtf(cu_ * cu_ + cv_ * cv_);
                float L = ((l0 + l1) + l2) + l3;
                int pos = L > 0;
                float Ls = pos ? L : 1.0f;
                w4[4 * i + 0] = pos ? (L - l0) / Ls : 1.0f;
                w4[4 * i + 1] = pos ? (L - l1) / Ls : 1.0f;
                w4[4 * i + 2] = pos ? (L - l2) / Ls : 1.0f;
                w4[4 * i + 3] = pos ? (L - l3) / Ls : 1.0f;
            }
            for (int i = 0; i < N; i++) {
                float *r = rec + (size_t)i * R;
                r[0] = w4[4 * i]; r[1] = w4[4 * i + 1]; r[2] = w4[4 * i + 2]; r[3] = w4[4 * i + 3];
                for (int ch = 0; ch < C; ch++) r[4 + ch] = fc[(size_t)i * C + ch];
            }
        }
        /* pass 3: the z-buffer (min of depth-bits << 32 | index) */
        for (int i = 0; i < N; i++) {
            int32_t bits;
            float dv = fd[i];
            memcpy(&bits, &dv, 4);
            if (bits <= 0 || bits >= FINF) continue;
            int iu = qu[i], iv = qv[i];
            size_t idx;
            if (paper) {
                int cls = ((iu & (S - 1)) != 0) * 2 + ((iv & (S - 1)) != 0);
                idx = ((size_t)cls * Hp + ((iv >> SB) + 2)) * Wp + ((iu >> SB) + 2);
            } else {
                idx = (size_t)(((iv + S / 2) >> SB) + 2) * Wp + (((iu + S / 2) >> SB) + 2);
            }
            int64_t key = ((int64_t)bits << 32) | (int64_t)i;
            int64_t old = buf[idx];
            buf[idx] = key < old ? key : old;  /* branch-free: the outcome is a coin flip */
        }
        if (paper) {
            static const int su_[4] = {0, 1, 0, 1}, sv_[4] = {0, 0, 1, 1};
            for (int j = 0; j < R; j++) rec[(size_t)N * R + j] = 0.0f;  /* the dummy */
            uint32_t finf_bits = FINF;
            float finf;
            memcpy(&finf, &finf_bits, 4);
            if (visr > 0) for (size_t j = 0; j < (size_t)Hz * Wz; j++) zimg[j] = finf;
            for (int y = 0; y < H; y++) for (int x = 0; x < W; x++) {
                float num[16];
                float den = 0.0f;
                int64_t zmin = INT64_MAX;
                for (int k = 0; k < 4; k++) {
                    int64_t z = INT64_MAX;
                    for (int c = 0; c < 4; c++) {
                        int oy = 2 - sv_[k] * (c % 2), ox = 2 - su_[k] * (c / 2);
                        int64_t v = buf[((size_t)c * Hp + y + oy) * Wp + x + ox];
                        if (v < z) z = v;
                    }
                    if (z < zmin) zmin = z;
                    const float *r = rec + (size_t)(z & IDMASK) * R;
                    float w = r[k];
                    for (int ch = 0; ch < C; ch++) {
                        float t = r[4 + ch] * w;
                        num[ch] = k == 0 ? t : num[ch] + t;
                    }
                    den = k == 0 ? w : den + w;
                }
                int ok = den > 0;
                float dd = ok ? den : 1.0f;
                for (int ch = 0; ch < C; ch++) out[(size_t)ch * H * W + y * W + x] = num[ch] / dd;
                vout[y * W + x] = (uint8_t)ok;
                if (visr > 0) {
                    int32_t zb = (int32_t)(zmin >> 32);
                    float zf;
                    memcpy(&zf, &zb, 4);
                    zimg[(size_t)(y + visr) * Wz + x + visr] = zf;
                }
            }
            if (visr > 0) {
                /* see-through test (splat._hide_see_through): reads zimg only, writes valid/out */
                for (int y = 0; y < H; y++) for (int x = 0; x < W; x++) {
                    if (!vout[y * W + x]) continue;
                    const float *zc = zimg + (size_t)(y + visr) * Wz + x + visr;
                    float z0 = *zc;
                    int hide = 0;
                    for (int ax = 0; ax < 2 && !hide; ax++) {
                        ptrdiff_t st = ax == 0 ? 1 : (ptrdiff_t)Wz;
                        float a = finf, b = finf;
                        for (int s = 1; s <= visr; s++) {
                            float pa = zc[s * st], pb = zc[-s * st];
                            a = pa < a ? pa : a;
                            b = pb < b ? pb : b;
                        }
                        float fa = a * visf, fb = b * visf;
                        hide = (z0 > fa) && (z0 > fb);
                    }
                    if (hide) {
                        vout[y * W + x] = 0;
                        for (int ch = 0; ch < C; ch++) out[(size_t)ch * H * W + y * W + x] = 0.0f;
                    }
                }
            }
        } else {
            for (int y = 0; y < H; y++) for (int x = 0; x < W; x++) {
                int64_t z = buf[(size_t)(y + 2) * Wp + x + 2];
                int ok = z != INT64_MAX;
                int id = (int)(z & IDMASK);
                for (int ch = 0; ch < C; ch++)
                    out[(size_t)ch * H * W + y * W + x] = ok ? fc[(size_t)id * C + ch] : 0.0f;
                vout[y * W + x] = (uint8_t)ok;
            }
        }
        if (fill && maxd > 0) {
            memcpy(valid0, vout, (size_t)H * W);
            fill_frame(out, valid0, vout, C, H, W, maxd, minn, scan);
        }
    }
}

/* uv (B,N,2) f32, depth (B,N) f32, colors (B,N,C) f32, table (4, S*S+1) f32 -> img (B,C,H,W), valid (B,H,W) */
int exaug_splat(const float *uv, const float *depth, const float *colors, const float *table,
                int B, int N, int C, int H, int W, int paper, int fill, int maxd, int minn,
                float *img, uint8_t *valid, int threads, int visr, float visf) {
    SplatScratch s;
    (void)threads;  /* frames are split across threads by the caller (ctypes drops the GIL) */
    (void)table;    /* the kernel evaluates the weight formula per point (the same float32 sequence) */
    if (splat_scratch_alloc(&s, N, C, H, W, paper, visr)) return 1;
    for (int b = 0; b < B; b++)
        splat_frame(&s, uv + (size_t)b * N * 2, depth + (size_t)b * N, colors + (size_t)b * N * C,
                    fill, maxd, minn, visf, img + (size_t)b * C * H * W, valid + (size_t)b * H * W);
    splat_scratch_free(&s);
    return 0;
}

/* ------------------------------------------------------------------------------------------
   View synthesis of whole frames (viewsynth.synthesize): back-projection with the flying-pixel
   mask and the sky (backproject.colored_cloud), mount to mount and projection with the target
   lens (viewsynth.lens_keys, cameras.Camera.project: pinhole and Kannala-Brandt), the splat
   above, the lens mask and the uint8 image, one frame at a time in cache.  Every operation is
   the torch code's, in its order and precision (float32 where it is float32, float64 where
   Camera.project computes in float64); where torch's CPU kernels fuse (addcmul, the 3x3 matmul,
   the float32 norm) this code calls fmaf in the same places.  libm's sqrt and atan2 stand in
   for torch's vectorised float64 ones, which may differ in the last bit of a double. */

/* The per-point geometry calls fmaf: one instruction where the CPU has FMA, a correct but slow
   libm routine where it has not.  The build sets EXAUG_SIMD on x86-64 CPUs with AVX2 and FMA (2)
   or also AVX-512 (3: double the lanes; the float64 projection is the geometry's cost); only
   these functions are compiled for them, so the splat's code is the same on every CPU.  Vector
   width changes no result: there is no reassociation and no contraction besides the fmaf calls. */
#if defined(EXAUG_SIMD) && EXAUG_SIMD >= 3
#define SYNTH_TARGET __attribute__((target("avx512f,avx512dq,avx512vl,avx512bw,avx2,fma,prefer-vector-width=512")))
#elif defined(EXAUG_SIMD) && EXAUG_SIMD >= 2
#define SYNTH_TARGET __attribute__((target("avx2,fma")))
#else
#define SYNTH_TARGET
#endif

/* flying_pixels on one axis: the five depths m2 m1 c p1 p2 (NaN = no depth).  torch.minimum
   propagates NaN and a comparison with NaN is false, so any NaN among them means no flag. */
SYNTH_TARGET static inline int fly_test(float m2, float m1, float c, float p1, float p2, float rj, float ratio) {
    const int nan = (m2 != m2) | (m1 != m1) | (c != c) | (p1 != p1) | (p2 != p2);
    const float a = fabsf(c - m1), b = fabsf(p1 - c);
    const float g = a < b ? a : b;
    const float e = fabsf(m1 - m2), f = fabsf(p2 - p1);
    const float o = e < f ? e : f;
    return !nan & (g > rj * c) & (g > ratio * o);
}

/* One frame of backproject.colored_cloud, up to the points: depth (H,W) f32, rgb (H,W,3) u8,
   ray_ok (H,W) and sky_ok (H,W) (ray_ok & lens) of the source -> m (N): the depth each pixel's
   ray is walked to (its depth, the sky's, or NaN: no point; the point is origin + m * dir, see
   points_frame), col (N,3) f32, ok (N).  fly: scratch (N).  Loops without branches, so that
   they vectorise. */
SYNTH_TARGET static void cloud_frame(const float *depth, const uint8_t *rgb, const uint8_t *ray_ok,
                                     const uint8_t *sky_ok, int H, int W, int flying, float rj, float ratio,
                                     int sky, float sky_depth, uint8_t *fly, float *m, float *col, uint8_t *ok) {
    const size_t N = (size_t)H * W;
    const float qnan = NAN, finf = INFINITY;
    float *dn = m;  /* first flying_pixels' depth: where(isfinite(d) & (d > 0), d, nan) */
    for (size_t i = 0; i < N; i++) {
        const float d = depth[i];
        dn[i] = (fabsf(d) < finf) & (d > 0) ? d : qnan;
    }
    memset(fly, 0, N);
    if (flying) {
        if (W >= 5) for (int y = 0; y < H; y++) {
            const float *r = dn + (size_t)y * W;
            uint8_t *fr = fly + (size_t)y * W;
            for (int x = 2; x < W - 2; x++)
                fr[x] = (uint8_t)fly_test(r[x - 2], r[x - 1], r[x], r[x + 1], r[x + 2], rj, ratio);
        }
        if (H >= 5) for (int y = 2; y < H - 2; y++) {
            const float *r = dn + (size_t)y * W;
            uint8_t *fr = fly + (size_t)y * W;
            for (int x = 0; x < W; x++)
                fr[x] |= (uint8_t)fly_test(r[x - 2 * W], r[x - W], r[x], r[x + W], r[x + 2 * W], rj, ratio);
        }
    }
    for (size_t i = 0; i < N; i++) {
        const float d = depth[i];
        const int fin = fabsf(d) < finf;
        const int v = (ray_ok[i] != 0) & fin & (d > 0) & (fly[i] == 0);
        const int s = sky & (sky_ok[i] != 0) & !fin;
        ok[i] = (uint8_t)(v | s);
        m[i] = s ? sky_depth : (v ? d : qnan);
    }
    for (size_t i = 0; i < 3 * N; i++) col[i] = (float)rgb[i];
}

/* The robot-frame points origin + m * dirs: torch.addcmul(origin, d, dirs), one fused
   multiply-add (the sky's: addcmul(origin, dirs, sky_depth)); NaN where m is. */
SYNTH_TARGET static void points_frame(const float *m, const float *dirs, const float *origin, size_t N,
                                      float *pts) {
    const float o0 = origin[0], o1 = origin[1], o2 = origin[2];
    for (size_t i = 0; i < N; i++) {
        const float mi = m[i];
        pts[3 * i] = fmaf(mi, dirs[3 * i], o0);
        pts[3 * i + 1] = fmaf(mi, dirs[3 * i + 1], o1);
        pts[3 * i + 2] = fmaf(mi, dirs[3 * i + 2], o2);
    }
}

/* atan2(y, x) for y >= 0 (or NaN), float64, branch-free so that it vectorises (libm's is a call):
   fdlibm's s_atan.c / e_atan2.c algorithm (atan(y/|x|) reduced to |t| < 7/16 around atan(0.5),
   atan(1), atan(1.5) or pi/2 with hi + lo constants, degree-11 odd polynomial), with the interval
   chosen by exact comparisons of y with multiples of |x| and t = num / den formed from y and |x|
   directly (one division).  Within 1.3 ulp of the true value (libm: 0.5, torch's vectorised
   Sleef: 1.0); IEEE's zeros, infinities and NaN. */
SYNTH_TARGET static inline double atan2_pos(double y, double x) {
    const double ax = fabs(x);
    /* from the top interval down: t = num / den, atan(y / |x|) = hi + lo + atan(t) */
    double num = -ax, den = y, hi = 0x1.921fb54442d18p+0, lo = 0x1.1a62633145c07p-54;
    const int c3 = y < 2.4375 * ax, c2 = y < 1.1875 * ax, c1 = y < 0.6875 * ax, c0 = y < 0.4375 * ax;
    num = c3 ? y - 1.5 * ax : num;       den = c3 ? ax + 1.5 * y : den;
    hi = c3 ? 0x1.f730bd281f69bp-1 : hi;  lo = c3 ? 0x1.007887af0cbbdp-56 : lo;
    num = c2 ? y - ax : num;             den = c2 ? y + ax : den;
    hi = c2 ? 0x1.921fb54442d18p-1 : hi;  lo = c2 ? 0x1.1a62633145c07p-55 : lo;
    num = c1 ? 2.0 * y - ax : num;       den = c1 ? 2.0 * ax + y : den;
    hi = c1 ? 0x1.dac670561bb4fp-2 : hi;  lo = c1 ? 0x1.a2b7f222f65e2p-56 : lo;
    num = c0 ? y : num;                  den = c0 ? ax : den;
    const double t = num / den;
    const double z = t * t, w = z * z;
    const double s1 = z * (3.33333333333329318027e-01 + w * (1.42857142725034663711e-01 + w * (9.09088713343650656196e-02
                      + w * (6.66107313738753120669e-02 + w * (4.97687799461593236017e-02 + w * 1.62858201153657823623e-02)))));
    const double s2 = w * (-1.99999999998764832476e-01 + w * (-1.11111104054623557880e-01 + w * (-7.69187620504482999495e-02
                      + w * (-5.83357013379057348645e-02 + w * -3.65315727442169155270e-02))));
    const double ts = t * (s1 + s2);
    const double at = c0 ? t - ts : hi - ((ts - lo) - t);
    /* x < 0: pi - atan; y = x = 0: 0 or pi by the sign of x, as IEEE atan2 */
    const double r = x < 0 ? 0x1.921fb54442d18p+1 - (at - 0x1.1a62633145c07p-53) : at;
    const double r0 = copysign(1.0, x) < 0 ? 0x1.921fb54442d18p+1 : 0.0;
    return (y == 0) & (x == 0) ? r0 : r;
}

/* Lens parameters (float64, see splat_kernel.lens_params): model (0 pinhole, 1 Kannala-Brandt),
   fx fy cx cy, W - 0.5, H - 0.5, k[4] (pinhole k1 k2 k3), p1 p2, distorted, lim1 lim2 (pinhole:
   rho_lim^2; KB: theta_lim + 1e-12, rd_lim + 1e-12); T (12 f32): optical_from_robot rows. */
#define LENS_DOUBLES 16

/* One frame of viewsynth.lens_keys on the points origin + m * dirs (points_frame, recomputed here:
   cheaper than a round trip through memory) -> uv (N,2) f32, key (N) f32 (NaN = none; uv NaN
   where the point is invalid, i.e. m is NaN).  One branch-free loop per model. */
SYNTH_TARGET static void lens_frame(const float *m, const float *dirs, const float *origin, int N, const double *lp,
                                    const float *T, float *uv, float *key) {
    const int model = (int)lp[0];
    const double fx = lp[1], fy = lp[2], cx = lp[3], cy = lp[4], umax = lp[5], vmax = lp[6];
    const double k0 = lp[7], k1 = lp[8], k2 = lp[9], k3 = lp[10], p1 = lp[11], p2 = lp[12];
    const int distorted = lp[13] != 0.0;
    const double lim1 = lp[14], lim2 = lp[15];
    const float qnan = NAN;
    const float T0 = T[0], T1 = T[1], T2 = T[2], T3 = T[3], T4 = T[4], T5 = T[5], T6 = T[6], T7 = T[7];
    const float T8 = T[8], T9 = T[9], T10 = T[10], T11 = T[11];
    const float o0 = origin[0], o1 = origin[1], o2 = origin[2];
/* the point (points_frame), then (points @ R^T) as MKL's sgemm computes it (a chain of FMAs), + t (add_) */
#define LENS_XYZ \
        const float mi = m[i]; \
        const float px = fmaf(mi, dirs[3 * i], o0), py = fmaf(mi, dirs[3 * i + 1], o1); \
        const float pz = fmaf(mi, dirs[3 * i + 2], o2); \
        const float X = fmaf(pz, T2, fmaf(py, T1, px * T0)) + T3; \
        const float Y = fmaf(pz, T6, fmaf(py, T5, px * T4)) + T7; \
        const float Z = fmaf(pz, T10, fmaf(py, T9, px * T8)) + T11; \
        const double x = X, y = Y, z = Z;
/* Camera._denormalise, Camera._in_image, and torch's float32 norm sqrt(fma(z, z, fma(y, y, x * x))) */
#define LENS_OUT \
        const double u = mx * fx + cx, v = my * fy + cy; \
        vis = vis & (u >= -0.5) & (u <= umax) & (v >= -0.5) & (v <= vmax); \
        const int o = mi == mi; \
        uv[2 * i] = o ? (float)u : qnan; \
        uv[2 * i + 1] = o ? (float)v : qnan; \
        const float nrm = sqrtf(fmaf(Z, Z, fmaf(Y, Y, X * X))); \
        key[i] = (vis & o) ? nrm : qnan;
    if (model == 0 && !distorted) {  /* Camera._project_normalised, pinhole */
        for (int i = 0; i < N; i++) {
            LENS_XYZ
            int vis = z > 0;
            const double zs = vis ? z : 1.0;
            const double mx = x / zs, my = y / zs;
            const double r2 = mx * mx + my * my;
            vis = vis & (r2 <= lim1);
            LENS_OUT
        }
    } else if (model == 0) {  /* pinhole + Camera._distort */
        for (int i = 0; i < N; i++) {
            LENS_XYZ
            int vis = z > 0;
            const double zs = vis ? z : 1.0;
            const double a = x / zs, b = y / zs;
            const double r2 = a * a + b * b;
            vis = vis & (r2 <= lim1);
            const double g = 1.0 + r2 * (k0 + r2 * (k1 + r2 * k2));
            const double mx = (a * g + 2.0 * p1 * a * b) + p2 * (r2 + 2.0 * a * a);
            const double my = (b * g + p1 * (r2 + 2.0 * b * b)) + 2.0 * p2 * a * b;
            LENS_OUT
        }
    } else {  /* Camera._kb_project */
        for (int i = 0; i < N; i++) {
            LENS_XYZ
            const double rho = sqrt(x * x + y * y);
            const double theta = atan2_pos(rho, z);
            const double t2 = theta * theta;
            double acc = 0.0;  /* cameras._poly_odd (Horner from the highest coefficient) */
            acc = (acc + k3) * t2;
            acc = (acc + k2) * t2;
            acc = (acc + k1) * t2;
            acc = (acc + k0) * t2;
            const double rd = theta * (1.0 + acc);
            int vis = (theta <= lim1) & (rd <= lim2) & ((rho > 0) | (z > 0));
            const double s = rd / (rho == 0 ? 1.0 : rho);
            const double mx = s * x, my = s * y;
            LENS_OUT
        }
    }
#undef LENS_XYZ
#undef LENS_OUT
}

/* splat._apply_mask and render_frames' sum of the lenses for lens l of n: valid &= mask, img *= valid,
   out = img (one lens) or out += img (starting from 0), outv |= valid; img (C,P), acc (C,P). */
SYNTH_TARGET static void compose_lens(const float *img, const uint8_t *v, const uint8_t *mk, int l, int n_lens, int C,
                                      size_t P, float *acc, uint8_t *accv) {
    for (size_t p = 0; p < P; p++) {
        const uint8_t vm = (uint8_t)((v[p] != 0) & (mk[p] != 0));
        accv[p] = (uint8_t)((l == 0 ? 0 : accv[p]) | vm);
    }
    for (int ch = 0; ch < C; ch++) {
        const float *src = img + (size_t)ch * P;
        float *dst = acc + (size_t)ch * P;
        if (n_lens == 1) {
            for (size_t p = 0; p < P; p++) dst[p] = src[p] * ((v[p] != 0) & (mk[p] != 0) ? 1.0f : 0.0f);
        } else if (l == 0) {
            for (size_t p = 0; p < P; p++) dst[p] = 0.0f + src[p] * ((v[p] != 0) & (mk[p] != 0) ? 1.0f : 0.0f);
        } else {
            for (size_t p = 0; p < P; p++) dst[p] = dst[p] + src[p] * ((v[p] != 0) & (mk[p] != 0) ? 1.0f : 0.0f);
        }
    }
}

/* The image: acc (3,P) -> im (P,3) uint8, torch's round_ (half to even: rintf in the default
   rounding mode), clamp_(0, 255) and cast. */
SYNTH_TARGET static void to_uint8(const float *acc, size_t P, uint8_t *im) {
    const float *a0 = acc, *a1 = acc + P, *a2 = acc + 2 * P;
    for (size_t p = 0; p < P; p++) {
        float r0 = rintf(a0[p]), r1 = rintf(a1[p]), r2 = rintf(a2[p]);
        r0 = r0 < 0.0f ? 0.0f : (r0 > 255.0f ? 255.0f : r0);
        r1 = r1 < 0.0f ? 0.0f : (r1 > 255.0f ? 255.0f : r1);
        r2 = r2 < 0.0f ? 0.0f : (r2 > 255.0f ? 255.0f : r2);
        im[3 * p] = (uint8_t)r0;
        im[3 * p + 1] = (uint8_t)r1;
        im[3 * p + 2] = (uint8_t)r2;
    }
}

/* Batches of the steps above (for the tests): depth (B,H,W) ... -> pts (B,N,3), col (B,N,3), ok (B,N);
   and pts, ok -> uv (B,N,2), key (B,N) for one lens (the points given as m = 1 or NaN, dirs = pts,
   origin = -0: fma(1, p, -0) = p exactly, zeros' signs included). */
int exaug_cloud(const float *depth, const uint8_t *rgb, const float *dirs, const float *origin,
                const uint8_t *ray_ok, const uint8_t *sky_ok, int B, int H, int W, int flying, float rj,
                float ratio, int sky, float sky_depth, float *pts, float *col, uint8_t *ok) {
    const size_t N = (size_t)H * W;
    float *m = (float *)malloc(sizeof(float) * N);
    uint8_t *fly = (uint8_t *)malloc(N);
    if (!m || !fly) { free(m); free(fly); return 1; }
    for (int b = 0; b < B; b++) {
        cloud_frame(depth + b * N, rgb + b * N * 3, ray_ok, sky_ok, H, W, flying, rj, ratio, sky, sky_depth, fly, m,
                    col + b * N * 3, ok + b * N);
        points_frame(m, dirs, origin, N, pts + b * N * 3);
    }
    free(m); free(fly);
    return 0;
}

int exaug_lens_keys(const float *pts, const uint8_t *ok, int B, int N, const double *lp, const float *T,
                    float *uv, float *key) {
    const float origin[3] = {-0.0f, -0.0f, -0.0f};
    float *m = (float *)malloc(sizeof(float) * (size_t)N);
    if (!m) return 1;
    for (int b = 0; b < B; b++) {
        for (int i = 0; i < N; i++) m[i] = ok[(size_t)b * N + i] ? 1.0f : NAN;
        lens_frame(m, pts + (size_t)b * N * 3, origin, N, lp, T, uv + (size_t)b * N * 2, key + (size_t)b * N);
    }
    free(m);
    return 0;
}

/* The whole synthesis of frames: depth (B,H,W), rgb (B,H,W,3) of the source -> images (B,h,w,3)
   uint8 and valid (B,h,w) of the target, whose n_lens lenses (lp: n_lens x LENS_DOUBLES, T:
   n_lens x 12, masks: n_lens x (h,w) pixels each lens owns) are splatted one after the other,
   masked, summed (one lens: taken as is), rounded half to even and clamped to 0..255. */
int exaug_synth(const float *depth, const uint8_t *rgb, const float *dirs, const float *origin,
                const uint8_t *ray_ok, const uint8_t *sky_ok, int B, int H, int W, int flying, float rj,
                float ratio, int sky, float sky_depth, int n_lens, const double *lp, const float *T,
                const uint8_t *masks, int h, int w, int paper, int fill, int maxd, int minn, int visr,
                float visf, uint8_t *images, uint8_t *valid) {
    const int N = H * W, C = 3;
    const size_t P = (size_t)h * w;
    SplatScratch s;
    if (splat_scratch_alloc(&s, N, C, h, w, paper, visr)) return 1;
    float *m = (float *)malloc(sizeof(float) * (size_t)N);
    uint8_t *fly = (uint8_t *)malloc((size_t)N);
    float *col = (float *)malloc(sizeof(float) * (size_t)N * 3);
    uint8_t *ok = (uint8_t *)malloc((size_t)N);
    float *uv = (float *)malloc(sizeof(float) * (size_t)N * 2);
    float *key = (float *)malloc(sizeof(float) * (size_t)N);
    float *img = (float *)malloc(sizeof(float) * C * P);
    float *acc = (float *)malloc(sizeof(float) * C * P);
    uint8_t *v = (uint8_t *)malloc(P);
    uint8_t *accv = (uint8_t *)malloc(P);
    int err = !(m && fly && col && ok && uv && key && img && acc && v && accv);
    for (int b = 0; b < B && !err; b++) {
        cloud_frame(depth + (size_t)b * N, rgb + (size_t)b * N * 3, ray_ok, sky_ok, H, W, flying, rj, ratio, sky,
                    sky_depth, fly, m, col, ok);
        for (int l = 0; l < n_lens; l++) {
            const uint8_t *mk = masks + (size_t)l * P;
            lens_frame(m, dirs, origin, N, lp + (size_t)l * LENS_DOUBLES, T + (size_t)l * 12, uv, key);
            splat_frame(&s, uv, key, col, fill, maxd, minn, visf, img, v);
            compose_lens(img, v, mk, l, n_lens, C, P, acc, accv);
        }
        to_uint8(acc, P, images + (size_t)b * P * C);
        memcpy(valid + (size_t)b * P, accv, P);
    }
    splat_scratch_free(&s);
    free(m); free(fly); free(col); free(ok); free(uv); free(key); free(img); free(acc); free(v); free(accv);
    return err;
}
"""

_LOCK = threading.Lock()
_LIB = None
_TRIED = False
MAX_CHANNELS = 16


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "exaug"


def _cpu_flags() -> list[str]:
    """-DEXAUG_SIMD=2 where the CPU has AVX2 and FMA, =3 with AVX-512 too (x86-64 Linux:
    /proc/cpuinfo; see the C source); nothing elsewhere."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return []
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    m = re.search(r"^flags\s*:(.*)$", info, re.M)
    flags = set(m.group(1).split()) if m else set()
    if not {"avx2", "fma"} <= flags:
        return []
    return ["-DEXAUG_SIMD=3" if {"avx512f", "avx512dq", "avx512vl", "avx512bw"} <= flags else "-DEXAUG_SIMD=2"]


def _build() -> ctypes.CDLL | None:
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    defs = _cpu_flags()
    h = hashlib.sha256((_SRC + cc + " ".join(defs)).encode()).hexdigest()[:16]
    d = _cache_dir()
    so = d / f"splat-{h}.so"
    if not so.is_file():
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=d) as tmp:
            src = Path(tmp) / "splat.c"
            src.write_text(_SRC)
            out = Path(tmp) / "splat.so"
            base = [cc, "-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-math-errno",
                    # value-safe: no FP exceptions are used; lets ternaries vectorise
                    "-fno-trapping-math", str(src), "-o", str(out)]
            # No OpenMP: a second OpenMP runtime next to torch's spins idle threads;
            # frames are split across Python threads instead (ctypes releases the GIL).
            # A compiler that does not know the vector targets builds the portable code.
            for extra in ([*defs, "-lm"], ["-lm"]) if defs else (["-lm"],):
                r = subprocess.run(base + extra, capture_output=True)
                if r.returncode == 0:
                    break
            if r.returncode != 0:
                return None
            os.replace(out, so)  # atomic: concurrent builders each publish a whole file
    lib = ctypes.CDLL(str(so))
    ptr, i32, f32 = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
    f = lib.exaug_splat
    f.restype = i32
    f.argtypes = [ptr] * 4 + [i32] * 9 + [ptr, ptr, i32] + [i32, f32]
    # depth rgb dirs origin ray_ok sky_ok, B H W, flying rel_jump ratio sky sky_depth
    cloud_args = [ptr] * 6 + [i32] * 3 + [i32, f32, f32, i32, f32]
    f = lib.exaug_cloud
    f.restype = i32
    f.argtypes = cloud_args + [ptr] * 3
    f = lib.exaug_lens_keys
    f.restype = i32
    f.argtypes = [ptr, ptr, i32, i32, ptr, ptr, ptr, ptr]
    f = lib.exaug_synth
    f.restype = i32
    f.argtypes = cloud_args + [i32, ptr, ptr, ptr] + [i32] * 7 + [f32, ptr, ptr]
    return lib


def available() -> bool:
    """True when the kernel is compiled (or compiles now) and not disabled."""
    global _LIB, _TRIED
    if os.environ.get("EXAUG_SPLAT_KERNEL", "1") == "0":
        return False
    with _LOCK:
        if not _TRIED:
            _TRIED = True
            try:
                _LIB = _build()
            except Exception:  # noqa: BLE001 - any failure means: use torch
                _LIB = None
    return _LIB is not None


def splat_cpu(uv: torch.Tensor, depth: torch.Tensor, colors: torch.Tensor, table: torch.Tensor, H: int, W: int,
              paper: bool, fill: bool, max_fill_distance: int, fill_min_neighbours: int,
              visibility_radius: int = 0, visibility_factor: float = 1.0):
    """Kernel call: float32 CPU tensors uv (B,N,2), depth (B,N), colors (B,N,C), table (4, S*S+1)
    -> image (B,C,H,W) float32, valid (B,H,W) bool.  ``visibility_radius`` > 0 runs the
    paper variant's see-through test with ``visibility_factor`` = float32(1 + tol)."""
    B, N, C = colors.shape
    uv = uv.detach().to(torch.float32).contiguous()
    depth = depth.detach().to(torch.float32).contiguous()
    colors = colors.detach().to(torch.float32).contiguous()
    table = table.contiguous()
    img = torch.empty(B, C, H, W, dtype=torch.float32)
    valid = torch.empty(B, H, W, dtype=torch.uint8)
    threads = max(1, min(B, torch.get_num_threads()))
    bounds = [(B * i // threads, B * (i + 1) // threads) for i in range(threads)]

    def run(a, b):
        if b <= a:
            return 0
        return _LIB.exaug_splat(uv[a:b].data_ptr(), depth[a:b].data_ptr(), colors[a:b].data_ptr(),
                                table.data_ptr(), b - a, N, C, H, W, int(paper), int(fill), int(max_fill_distance),
                                int(fill_min_neighbours), img[a:b].data_ptr(), valid[a:b].data_ptr(), 1,
                                int(visibility_radius) if paper else 0, float(visibility_factor))

    if threads == 1:
        errs = [run(0, B)]
    else:
        errs = list(_pool(threads).map(lambda ab: run(*ab), bounds))
    if any(errs):
        raise MemoryError("splat kernel: out of memory")
    return img, valid.to(torch.bool)


#: Target lens models whose projection the kernel has (``viewsynth.synthesize`` uses torch for others).
LENS_MODELS = ("pinhole", "kannala_brandt")
_LENS_DOUBLES = 16


def lens_params(lens) -> tuple[np.ndarray, np.ndarray]:
    """A pinhole or Kannala-Brandt ``Camera``'s projection for the kernel: (16,) float64 (the
    layout of the C source's ``lens_frame``: the very numbers ``Camera.project`` uses) and (12,)
    float32, the first three rows of ``optical_from_robot`` in float32 as ``viewsynth.lens_keys``
    rounds it."""
    if lens.model not in LENS_MODELS:
        raise ValueError(f"the kernel projects {', '.join(LENS_MODELS)} lenses, not {lens.model}")
    p = lens.params
    lp = np.zeros(_LENS_DOUBLES, np.float64)
    lp[1:7] = (p["fx"], p["fy"], p["cx"], p["cy"], lens.width - 0.5, lens.height - 0.5)
    if lens.model == "pinhole":
        lp[7:10] = lens._k
        lp[11:14] = (p["p1"], p["p2"], float(lens._distorted))
        lp[14] = lens._rho_lim ** 2
    else:
        lp[0] = 1.0
        lp[7:11] = lens._k
        lp[14] = lens._theta_lim + 1e-12
        lp[15] = lens._rd_lim + 1e-12
    T = lens.optical_from_robot.to(torch.float32)[:3].contiguous().numpy().reshape(12)
    return lp, T


def _lib() -> ctypes.CDLL:
    if not available():
        raise RuntimeError("the compiled kernel is not available (no C compiler, or EXAUG_SPLAT_KERNEL=0)")
    return _LIB


def _u8(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(torch.uint8).contiguous()


def _f32(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(torch.float32).contiguous()


def _cloud_args(depth, rgb, dirs, origin, ray_ok, sky_ok, flying, rel_jump, ratio, sky_depth):
    B, H, W = depth.shape
    return ([depth.data_ptr(), rgb.data_ptr(), dirs.data_ptr(), origin.data_ptr(), ray_ok.data_ptr(),
             sky_ok.data_ptr(), B, H, W, int(bool(flying)), float(rel_jump), float(ratio), int(sky_depth is not None),
             float(sky_depth) if sky_depth is not None else 0.0])


def cloud_cpu(depth, rgb, dirs, origin, ray_ok, sky_ok, *, flying: bool = True, rel_jump: float = 0.05,
              ratio: float = 3.0, sky_depth: float | None = None):
    """Kernel version of ``backproject.colored_cloud`` (the same bits): depth (B, H, W) float32 [m],
    rgb (B, H, W, 3) uint8, the source's robot-frame rays ``dirs`` (H, W, 3) float32 and ``origin``
    (3,), ``ray_ok`` (H, W) and ``sky_ok`` = ray_ok & lens (H, W) -> points (B, H*W, 3) float32
    (NaN where invalid), colours (B, H*W, 3) float32, valid (B, H*W) bool."""
    depth, rgb, dirs, origin = _f32(depth), _u8(rgb), _f32(dirs), _f32(origin)
    ray_ok, sky_ok = _u8(ray_ok), _u8(sky_ok)
    B, H, W = depth.shape
    pts = torch.empty(B, H * W, 3)
    col = torch.empty(B, H * W, 3)
    ok = torch.empty(B, H * W, dtype=torch.uint8)
    args = _cloud_args(depth, rgb, dirs, origin, ray_ok, sky_ok, flying, rel_jump, ratio, sky_depth)
    if _lib().exaug_cloud(*args, pts.data_ptr(), col.data_ptr(), ok.data_ptr()):
        raise MemoryError("synthesis kernel: out of memory")
    return pts, col, ok.to(torch.bool)


def lens_keys_cpu(points, ok, lens):
    """Kernel version of ``viewsynth.lens_keys`` (the same bits where the key is finite; NaN pixels
    where the point is invalid): points (B, N, 3) float32 robot frame, ok (B, N) -> uv (B, N, 2),
    key (B, N) float32."""
    points, ok = _f32(points), _u8(ok)
    B, N, _ = points.shape
    lp, T = lens_params(lens)
    uv = torch.empty(B, N, 2)
    key = torch.empty(B, N)
    if _lib().exaug_lens_keys(points.data_ptr(), ok.data_ptr(), B, N, lp.ctypes.data, T.ctypes.data, uv.data_ptr(),
                              key.data_ptr()):
        raise MemoryError("synthesis kernel: out of memory")
    return uv, key


def synth_cpu(depth, rgb, dirs, origin, ray_ok, sky_ok, lenses, height: int, width: int, paper: bool, fill: bool,
              max_fill_distance: int, fill_min_neighbours: int, visibility_radius: int = 0,
              visibility_factor: float = 1.0, *, flying: bool = True, rel_jump: float = 0.05, ratio: float = 3.0,
              sky_depth: float | None = None):
    """The whole synthesis (``cloud_cpu``, then per lens ``lens_keys_cpu``, ``splat_cpu`` and its mask,
    the lenses summed, rounded and clamped as ``viewsynth.render_frames`` does), one frame at a time:
    ``lenses`` [(pinhole / Kannala-Brandt lens ``Camera``, (height, width) bool mask)].  Returns images
    (B, height, width, 3) uint8 and valid (B, height, width) bool, numpy.  Frames are split over
    ``torch.get_num_threads()`` Python threads, as in ``splat_cpu``."""
    depth, rgb, dirs, origin = _f32(depth), _u8(rgb), _f32(dirs), _f32(origin)
    ray_ok, sky_ok = _u8(ray_ok), _u8(sky_ok)
    B, H, W = depth.shape
    h, w = int(height), int(width)
    packed = [lens_params(lens) for lens, _ in lenses]
    lp = np.ascontiguousarray(np.stack([a for a, _ in packed]))
    T = np.ascontiguousarray(np.stack([t for _, t in packed]))
    masks = torch.stack([_u8(m.to("cpu").expand(h, w)) for _, m in lenses]).contiguous()
    images = np.empty((B, h, w, 3), np.uint8)
    valid = np.empty((B, h, w), np.bool_)
    threads = max(1, min(B, torch.get_num_threads()))
    bounds = [(B * i // threads, B * (i + 1) // threads) for i in range(threads)]
    N = H * W
    lib = _lib()

    def run(a, b):
        if b <= a:
            return 0
        args = _cloud_args(depth[a:b], rgb[a:b], dirs, origin, ray_ok, sky_ok, flying, rel_jump, ratio, sky_depth)
        return lib.exaug_synth(*args, len(lenses), lp.ctypes.data, T.ctypes.data, masks.data_ptr(), h, w,
                               int(paper), int(fill), int(max_fill_distance), int(fill_min_neighbours),
                               int(visibility_radius) if paper else 0, float(visibility_factor),
                               images[a:b].ctypes.data, valid[a:b].ctypes.data)

    if N * 3 >= 1 << 31:
        raise ValueError(f"synthesis kernel: {H}x{W} source pixels per frame is too many")
    if threads == 1:
        errs = [run(0, B)]
    else:
        errs = list(_pool(threads).map(lambda ab: run(*ab), bounds))
    if any(errs):
        raise MemoryError("synthesis kernel: out of memory")
    return images, valid


_POOLS: dict = {}


def _pool(n: int):
    from concurrent.futures import ThreadPoolExecutor

    if n not in _POOLS:
        _POOLS[n] = ThreadPoolExecutor(n, thread_name_prefix="exaug-splat")
    return _POOLS[n]


__all__ = ["available", "splat_cpu", "cloud_cpu", "lens_keys_cpu", "synth_cpu", "lens_params", "LENS_MODELS",
           "MAX_CHANNELS"]
