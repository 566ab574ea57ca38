/* exaug's render kernel: the canonical definition of every rendered byte.

   The render stage's per-frame work, in C: a source camera's rays (every camera model), the
   back-projection of a z-depth image with its flying-pixel mask and sky, mount to mount, the
   target's projection (every camera model), the splat (quantise, z-buffer, four-corner merge,
   see-through test, hole fill), the lens masks and the uint8 image.

   Why C is the definition and not torch: torch's float results depend on the CPU.  Its
   vectorised kernels are compiled per instruction set (ATEN_CPU_CAPABILITY), with FMA
   contraction in some (addcmul, norm) and not others, its transcendental functions come from
   Sleef or libm by build, and its matmul from MKL, whose kernel depends on the CPU.  Here every
   floating-point result is a fixed sequence of IEEE operations: +, -, *, /, sqrt (all correctly
   rounded), rint, comparisons, and conversions; no fused multiply-add (the build passes
   -ffp-contract=off and no fast-math), no libm transcendental function (sin, cos and atan2 are
   the polynomials below).  Vectorisation changes no result (no reassociation), so the portable,
   AVX2 and AVX-512 builds of this file give the same bytes (tests/test_render_bytes.py holds
   them to golden sha256s).  The torch code in splat.py, viewsynth.py and cameras.py does the
   same maths for CUDA and for machines without a C compiler, within a stated tolerance.

   Built by pipeline/splat_kernel.py with the system C compiler (-Wall -Wextra, clean). */

#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>

#define SB 8
#define S (1 << SB)
#define FINF 0x7F800000
#define IDMASK 0xFFFFFFFFLL

static inline int quantv(float x, int lo, int hi_px) {
    /* torch: q = x * S; nan_to_num(nan=lo*S); round half to even; clamp.  Branch-free so that the
       loop vectorises; |q| is clamped to 2^22 first so that the 1.5 * 2^23 trick rounds exactly. */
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


/* uv (B,N,2) f32, depth (B,N) f32, colors (B,N,C) f32 -> img (B,C,H,W) f32, valid (B,H,W) u8.
   visr > 0: the paper variant's see-through test with factor visf.  0 = done, 1 = out of memory. */
int exaug_splat(const float *uv, const float *depth, const float *colors, int B, int N, int C, int H, int W,
                int paper, int fill, int maxd, int minn, int visr, float visf, float *img, uint8_t *valid) {
    SplatScratch s;
    if (splat_scratch_alloc(&s, N, C, H, W, paper, visr)) return 1;
    for (int b = 0; b < B; b++)
        splat_frame(&s, uv + (size_t)b * N * 2, depth + (size_t)b * N, colors + (size_t)b * N * C,
                    fill, maxd, minn, visf, img + (size_t)b * C * H * W, valid + (size_t)b * H * W);
    splat_scratch_free(&s);
    return 0;
}

/* ------------------------------------------------------------------------------------------
   Portable elementary functions (float64).  Each is a fixed sequence of IEEE operations, the
   same on every CPU and compiler; accuracy ~1 ulp, which is all a definition needs. */

/* The build sets EXAUG_SIMD (splat_kernel.py): 2 = AVX2 + FMA, 3 = AVX-512 too.  Only the
   vector width of the loops below changes; -ffp-contract=off keeps FMA instructions out of the
   arithmetic, so every variant computes the same bits. */
#if defined(EXAUG_SIMD) && EXAUG_SIMD >= 3
#define SYNTH_TARGET __attribute__((target("avx512f,avx512dq,avx512vl,avx512bw,avx2,fma,prefer-vector-width=512")))
#elif defined(EXAUG_SIMD) && EXAUG_SIMD >= 2
#define SYNTH_TARGET __attribute__((target("avx2,fma")))
#else
#define SYNTH_TARGET
#endif

#define PI_D 0x1.921fb54442d18p+1
#define PIO2_HI 0x1.921fb544p+0           /* pi/2, its first 33 bits: k * PIO2_HI is exact for |k| < 2^20 */
#define PIO2_LO 0x1.0b4611a626331p-34     /* pi/2 - PIO2_HI */

/* atan2(y, x) for y >= 0 (or NaN), branch-free so that it vectorises: atan(y / |x|) reduced to
   |t| < 7/16 around atan(0.5), atan(1), atan(1.5) or pi/2 (hi + lo constants), an odd degree-23
   polynomial in t, the interval chosen by exact comparisons of y with multiples of |x|; IEEE's
   zeros, infinities and NaN. */
SYNTH_TARGET static inline double atan2_pos(double y, double x) {
    const double ax = fabs(x);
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
    const double r = x < 0 ? PI_D - (at - 0x1.1a62633145c07p-53) : at;
    const double r0 = copysign(1.0, x) < 0 ? PI_D : 0.0;
    return (y == 0) & (x == 0) ? r0 : r;
}

/* atan2(y, x) for any y: the sign of y (zeros' included) on atan2_pos(|y|, x). */
SYNTH_TARGET static inline double p_atan2(double y, double x) { return copysign(atan2_pos(fabs(y), x), y); }

/* sin and cos of x (|x| < 2^20 rad): x = k pi/2 + r, |r| <= pi/4 (two-part pi/2), then the
   Taylor polynomials to r^19 and r^20 (truncation < 1e-19 on that interval), swapped and
   signed by the quadrant k mod 4. */
SYNTH_TARGET static inline void p_sincos(double x, double *s_out, double *c_out) {
    const double k = rint(x * 0x1.45f306dc9c883p-1);
    const double r = (x - k * PIO2_HI) - k * PIO2_LO;
    const double z = r * r;
    const double sp = -0.16666666666666666 + z * (0.008333333333333333 + z * (-0.0001984126984126984
                      + z * (2.7557319223985893e-06 + z * (-2.505210838544172e-08 + z * (1.6059043836821613e-10
                      + z * (-7.647163731819816e-13 + z * (2.8114572543455206e-15 + z * -8.22063524662433e-18)))))));
    const double cp = 0.041666666666666664 + z * (-0.001388888888888889 + z * (2.48015873015873e-05
                      + z * (-2.755731922398589e-07 + z * (2.08767569878681e-09 + z * (-1.1470745597729725e-11
                      + z * (4.779477332387385e-14 + z * (-1.5619206968586225e-16 + z * 4.110317623312165e-19)))))));
    const double sn = r + (r * z) * sp;
    const double cs = (1.0 - 0.5 * z) + (z * z) * cp;
    const long q = (long)k & 3;
    const double s1 = (q & 1) ? cs : sn, c1 = (q & 1) ? sn : cs;
    *s_out = (q == 2 || q == 3) ? -s1 : s1;
    *c_out = (q == 1 || q == 2) ? -c1 : c1;
}

/* ------------------------------------------------------------------------------------------
   Camera description: DESC_DOUBLES float64 per (lens) camera, packed by splat_kernel.describe()
   from Camera.model_constants():
     [0] model (MODEL_*), [1..4] fx fy cx cy, [5] W - 0.5, [6] H - 0.5,
     [7..10] k (pinhole k1 k2 k3; Kannala-Brandt k1..k4), [11] p1, [12] p2, [13] distorted,
     [14] pinhole rho_lim^2 / KB theta_lim, [15] KB rd_lim,
     [16] alpha, [17] beta (1 for UCM), [18] xi, [19] w1 (UCM, EUCM) / w2 (double sphere),
     [20..23] ellipse ex ey ax ay (learned), [24] lines n, [25..] a[n] then b[n] (learned). */
#define DESC_DOUBLES 96
#define MAX_LINES 35
enum { MODEL_PINHOLE = 0, MODEL_KB = 1, MODEL_UCM = 2, MODEL_DS = 3, MODEL_EQUIRECT = 4, MODEL_LEARNED = 5 };
#define NEWTON_ITERS 30
#define NEWTON_TOL 1e-9

SYNTH_TARGET static inline double poly_odd(double t, const double *k) {
    /* t (1 + k0 t^2 + k1 t^4 + ...), Horner from the highest coefficient (cameras._poly_odd) */
    const double t2 = t * t;
    double acc = 0.0;
    acc = (acc + k[3]) * t2;
    acc = (acc + k[2]) * t2;
    acc = (acc + k[1]) * t2;
    acc = (acc + k[0]) * t2;
    return t * (1.0 + acc);
}

SYNTH_TARGET static inline double poly_odd_deriv(double t, const double *k) {
    const double t2 = t * t;
    double acc = 0.0;
    acc = (acc + 9.0 * k[3]) * t2;
    acc = (acc + 7.0 * k[2]) * t2;
    acc = (acc + 5.0 * k[1]) * t2;
    acc = (acc + 3.0 * k[0]) * t2;
    return 1.0 + acc;
}

static inline void pinhole_distort(const double *c, double a, double b, double *xd, double *yd) {
    const double r2 = a * a + b * b;
    const double g = 1.0 + r2 * (c[7] + r2 * (c[8] + r2 * c[9]));
    *xd = (a * g + 2.0 * c[11] * a * b) + c[12] * (r2 + 2.0 * a * a);
    *yd = (b * g + c[11] * (r2 + 2.0 * b * b)) + 2.0 * c[12] * a * b;
}

/* One pixel (u, v) -> unit ray (optical frame) and whether the camera sees through it; the
   ray is (0, 0, 1) where it does not (Camera.unproject). */
static int unproject_pixel(const double *c, double u, double v, double *ray) {
    const int model = (int)c[0];
    const double mx = (u - c[3]) / c[1], my = (v - c[4]) / c[2];
    double x = 0.0, y = 0.0, z = 1.0;
    int ok = 0;
    if (model == MODEL_PINHOLE) {
        double a = mx, b = my;
        ok = 1;
        if (c[13] != 0.0) {  /* Newton on distort(a, b) = (mx, my) (Camera._undistort) */
            const double k1 = c[7], k2 = c[8], k3 = c[9], p1 = c[11], p2 = c[12];
            for (int it = 0; it < NEWTON_ITERS; it++) {
                const double r2 = a * a + b * b;
                const double g = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
                const double dg = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
                double xd, yd;
                pinhole_distort(c, a, b, &xd, &yd);
                const double fx_ = xd - mx, fy_ = yd - my;
                const double j11 = ((g + 2.0 * a * a * dg) + 2.0 * p1 * b) + 6.0 * p2 * a;
                const double j12 = (2.0 * a * b * dg + 2.0 * p1 * a) + 2.0 * p2 * b;
                const double j22 = ((g + 2.0 * b * b * dg) + 6.0 * p1 * b) + 2.0 * p2 * a;
                double det = j11 * j22 - j12 * j12;
                det = fabs(det) < 1e-15 ? 1e-15 : det;
                const double da = (j22 * fx_ - j12 * fy_) / det, db = (j11 * fy_ - j12 * fx_) / det;
                a = a - da;
                b = b - db;
                if (!(fabs(da) >= 1e-14) && !(fabs(db) >= 1e-14)) break;
            }
            double xd, yd;
            pinhole_distort(c, a, b, &xd, &yd);
            ok = (fabs(xd - mx) < NEWTON_TOL) & (fabs(yd - my) < NEWTON_TOL) & isfinite(a) & isfinite(b);
        }
        ok = ok & (a * a + b * b <= c[14]);
        const double n = sqrt((a * a + b * b) + 1.0);
        x = a / n; y = b / n; z = 1.0 / n;
    } else if (model == MODEL_KB) {
        const double rd = sqrt(mx * mx + my * my);
        const double theta_lim = c[14], rd_lim = c[15];
        ok = rd <= rd_lim + 1e-12;
        double theta = rd;
        if (c[7] != 0.0 || c[8] != 0.0 || c[9] != 0.0 || c[10] != 0.0) {
            /* theta with poly_odd(theta) = rd on [0, theta_lim]: Newton safeguarded by bisection */
            const double r = rd < rd_lim ? rd : rd_lim;
            double lo = 0.0, hi = theta_lim;
            theta = r < theta_lim ? r : theta_lim;
            for (int it = 0; it < NEWTON_ITERS; it++) {
                const double f = poly_odd(theta, c + 7) - r;
                lo = f < 0 ? theta : lo;
                hi = f > 0 ? theta : hi;
                const double df = poly_odd_deriv(theta, c + 7);
                double nw = theta - f / (df > 0 ? df : 1.0);
                nw = (df <= 0) | (nw < lo) | (nw > hi) ? 0.5 * (lo + hi) : nw;
                const double delta = fabs(nw - theta);
                theta = nw;
                if (!(delta >= 1e-14)) break;
            }
            ok = ok & (fabs(poly_odd(theta, c + 7) - r) < NEWTON_TOL);
        }
        double st, ct;
        p_sincos(theta, &st, &ct);
        const double s = st / (rd == 0 ? 1.0 : rd);
        x = s * mx; y = s * my; z = ct;
    } else if (model == MODEL_UCM) {
        const double alpha = c[16], beta = c[17];
        const double r2 = mx * mx + my * my;
        const double arg = 1.0 - (2.0 * alpha - 1.0) * beta * r2;
        const double mz = (1.0 - beta * alpha * alpha * r2) / ((alpha * sqrt(arg > 0 ? arg : 0.0) + 1.0) - alpha);
        const double n = sqrt((mx * mx + my * my) + mz * mz);
        x = mx / n; y = my / n; z = mz / n;
        const double d = sqrt(beta * (x * x + y * y) + z * z);
        ok = (arg >= 0) & (z > -c[19] * d);
    } else if (model == MODEL_DS) {
        const double xi = c[18], alpha = c[16];
        const double r2 = mx * mx + my * my;
        const double arg = 1.0 - (2.0 * alpha - 1.0) * r2;
        const double mz = (1.0 - alpha * alpha * r2) / ((alpha * sqrt(arg > 0 ? arg : 0.0) + 1.0) - alpha);
        const double arg2 = mz * mz + (1.0 - xi * xi) * r2;
        const double fac = (mz * xi + sqrt(arg2 > 0 ? arg2 : 0.0)) / (mz * mz + r2);
        const double rx = fac * mx, ry = fac * my, rz = fac * mz - xi;
        const double n = sqrt((rx * rx + ry * ry) + rz * rz);
        x = rx / n; y = ry / n; z = rz / n;
        ok = (arg >= 0) & (arg2 >= 0) & (z > -c[19]);
    } else if (model == MODEL_EQUIRECT) {
        double sp, cp, ss, cs;
        ok = (fabs(mx) <= PI_D) & (fabs(my) <= 0.5 * PI_D);
        p_sincos(mx, &sp, &cp);
        p_sincos(my, &ss, &cs);
        x = cs * sp; y = ss; z = cs * cp;
    } else if (model == MODEL_LEARNED) {
        const int n = (int)c[24];
        const double *la = c + 25, *lb = c + 25 + n;
        const double r = sqrt(mx * mx + my * my);
        double h = la[0] * r + lb[0];
        for (int k = 1; k < n; k++) { const double hk = la[k] * r + lb[k]; h = hk < h ? hk : h; }
        h = h < 0.0 ? 0.0 : (h > 1.0 ? 1.0 : h);
        const double ex = (mx - c[20]) / c[22], ey = (my - c[21]) / c[23];
        ok = (r < 1.0) & (h > 0) & (ex * ex + ey * ey <= 1.0 + 1e-12);
        const double hz = ok ? h : 1.0;
        const double nn = sqrt((mx * mx + my * my) + hz * hz);
        x = mx / nn; y = my / nn; z = hz / nn;
    }
    ok = ok & isfinite(x) & isfinite(y) & isfinite(z);
    ray[0] = ok ? x : 0.0;
    ray[1] = ok ? y : 0.0;
    ray[2] = ok ? z : 1.0;
    return ok;
}

/* A source camera's rays (backproject.robot_rays): per pixel of the H x W grid, the robot-frame
   direction of a unit z-depth step, dirs = R (ray / ray_z) in float32 (R, t: the robot-from-
   optical mount, 12 float64, rows), origin = t in float32, and ok: the pixel has a ray with
   ray_z > cos_max, i.e. within the incidence limit of the optical axis (cos_max: cos of
   backproject.MAX_INCIDENCE_DEG, a literal, or of a set max_incidence_deg, from the portable cosine).
   ``owner`` (H*W, or NULL): pixels this lens owns (one lens of a dual fisheye); the others get no
   ray.  rays (H*W*3) f64, lens_ok (H*W): the unit optical-frame rays and the camera's own validity
   (Camera.ray_grid). */
int exaug_rays(const double *c, const double *Rt, const uint8_t *owner, int H, int W, double cos_max, float *dirs,
               float *origin, uint8_t *ok, double *rays, uint8_t *lens_ok) {
    for (int v = 0; v < H; v++) for (int u = 0; u < W; u++) {
        const size_t i = (size_t)v * W + u;
        double *ray = rays + 3 * i;
        int vis = unproject_pixel(c, (double)u, (double)v, ray);
        lens_ok[i] = (uint8_t)vis;
        vis = vis & (owner == NULL || owner[i] != 0) & (ray[2] > cos_max);
        const double rz = vis ? ray[2] : 1.0;
        const double zx = ray[0] / rz, zy = ray[1] / rz, zz = ray[2] / rz;
        dirs[3 * i] = (float)((Rt[0] * zx + Rt[1] * zy) + Rt[2] * zz);
        dirs[3 * i + 1] = (float)((Rt[4] * zx + Rt[5] * zy) + Rt[6] * zz);
        dirs[3 * i + 2] = (float)((Rt[8] * zx + Rt[9] * zy) + Rt[10] * zz);
        ok[i] = (uint8_t)vis;
    }
    origin[0] = (float)Rt[3]; origin[1] = (float)Rt[7]; origin[2] = (float)Rt[11];
    return 0;
}

/* flying_pixels on one axis: the five depths m2 m1 c p1 p2 (NaN = no depth); any NaN among them
   means no flag (torch.minimum propagates NaN and a comparison with NaN is false). */
SYNTH_TARGET static inline int fly_test(float m2, float m1, float c, float p1, float p2, float rj, float ratio) {
    const int nan = (m2 != m2) | (m1 != m1) | (c != c) | (p1 != p1) | (p2 != p2);
    const float a = fabsf(c - m1), b = fabsf(p1 - c);
    const float g = a < b ? a : b;
    const float e = fabsf(m1 - m2), f = fabsf(p2 - p1);
    const float o = e < f ? e : f;
    return !nan & (g > rj * c) & (g > ratio * o);
}

/* One frame of backproject.colored_cloud, up to the points: depth (H,W) f32, rgb (H,W,3) u8,
   ray_ok (H,W) of the source -> m (N): the z-depth each pixel's ray is walked to (its depth,
   the sky's where the depth is not finite and sky is set, or NaN: no point; the point is
   origin + m * dir, see points_frame), col (N,3) f32, ok (N).  fly: scratch (N). */
SYNTH_TARGET static void cloud_frame(const float *depth, const uint8_t *rgb, const uint8_t *ray_ok, int H, int W,
                                     int flying, float rj, float ratio, int sky, float sky_depth, uint8_t *fly,
                                     float *m, float *col, uint8_t *ok) {
    const size_t N = (size_t)H * W;
    const float qnan = NAN, finf = INFINITY;
    float *dn = m;  /* flying_pixels' depth first: where(isfinite(d) & (d > 0), d, nan) */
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
        const int s = sky & (ray_ok[i] != 0) & !fin;
        ok[i] = (uint8_t)(v | s);
        m[i] = s ? sky_depth : (v ? d : qnan);
    }
    for (size_t i = 0; i < 3 * N; i++) col[i] = (float)rgb[i];
}

/* The robot-frame points m * dirs + origin (a product, then a sum: the torch code's order). */
SYNTH_TARGET static void points_frame(const float *m, const float *dirs, const float *origin, size_t N,
                                      float *pts) {
    const float o0 = origin[0], o1 = origin[1], o2 = origin[2];
    for (size_t i = 0; i < N; i++) {
        const float mi = m[i];
        pts[3 * i] = mi * dirs[3 * i] + o0;
        pts[3 * i + 1] = mi * dirs[3 * i + 1] + o1;
        pts[3 * i + 2] = mi * dirs[3 * i + 2] + o2;
    }
}

/* The target lens's projection of the points m * dirs + origin (recomputed here: cheaper than a
   round trip through memory): T (12 f32) the optical-from-robot rows in float32, P = R p + t in
   float32, then the camera model in float64 -> uv (N,2) f32 (NaN where m is NaN) and the splat
   key (N) f32, the range |P| from the optical centre (NaN where the lens does not see the point).
   One branch-free loop per model (Camera.project). */
SYNTH_TARGET static void lens_frame(const float *m, const float *dirs, const float *origin, int N, const double *c,
                                    const float *T, float *uv, float *key) {
    const int model = (int)c[0];
    const double fx = c[1], fy = c[2], cx = c[3], cy = c[4], umax = c[5], vmax = c[6];
    const double k0 = c[7], k1 = c[8], k2 = c[9], p1 = c[11], p2 = c[12];
    const int distorted = c[13] != 0.0;
    const double lim1 = c[14], lim2 = c[15];
    const double alpha = c[16], beta = c[17], xi = c[18], wlim = c[19];
    const double ex = c[20], ey = c[21], eax = c[22], eay = c[23];
    const int nl = (int)c[24];
    const double *la = c + 25, *lb = c + 25 + nl;
    const float qnan = NAN;
    const float T0 = T[0], T1 = T[1], T2 = T[2], T3 = T[3], T4 = T[4], T5 = T[5], T6 = T[6], T7 = T[7];
    const float T8 = T[8], T9 = T[9], T10 = T[10], T11 = T[11];
    const float o0 = origin[0], o1 = origin[1], o2 = origin[2];
#define LENS_XYZ \
        const float mi = m[i]; \
        const float px = mi * dirs[3 * i] + o0, py = mi * dirs[3 * i + 1] + o1, pz = mi * dirs[3 * i + 2] + o2; \
        const float X = ((T0 * px + T1 * py) + T2 * pz) + T3; \
        const float Y = ((T4 * px + T5 * py) + T6 * pz) + T7; \
        const float Z = ((T8 * px + T9 * py) + T10 * pz) + T11; \
        const double x = X, y = Y, z = Z;
#define LENS_OUT \
        const double u = mx * fx + cx, v = my * fy + cy; \
        vis = vis & (u >= -0.5) & (u <= umax) & (v >= -0.5) & (v <= vmax); \
        const int o = mi == mi; \
        uv[2 * i] = o ? (float)u : qnan; \
        uv[2 * i + 1] = o ? (float)v : qnan; \
        const float nrm = sqrtf((X * X + Y * Y) + Z * Z); \
        key[i] = (vis & o) ? nrm : qnan;
    if (model == MODEL_PINHOLE && !distorted) {
        for (int i = 0; i < N; i++) {
            LENS_XYZ
            int vis = z > 0;
            const double zs = vis ? z : 1.0;
            const double mx = x / zs, my = y / zs;
            vis = vis & (mx * mx + my * my <= lim1);
            LENS_OUT
        }
    } else if (model == MODEL_PINHOLE) {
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
    } else if (model == MODEL_KB) {
        for (int i = 0; i < N; i++) {
            LENS_XYZ
            const double rho = sqrt(x * x + y * y);
            const double theta = atan2_pos(rho, z);
            const double rd = poly_odd(theta, c + 7);
            int vis = (theta <= lim1 + 1e-12) & (rd <= lim2 + 1e-12) & ((rho > 0) | (z > 0));
            const double s = rd / (rho == 0 ? 1.0 : rho);
            const double mx = s * x, my = s * y;
            LENS_OUT
        }
    } else if (model == MODEL_UCM) {
        for (int i = 0; i < N; i++) {
            LENS_XYZ
            const double d = sqrt(beta * (x * x + y * y) + z * z);
            const double den = alpha * d + (1.0 - alpha) * z;
            int vis = (z > -wlim * d) & (den > 0);
            const double dd = den == 0 ? 1.0 : den;
            const double mx = x / dd, my = y / dd;
            LENS_OUT
        }
    } else if (model == MODEL_DS) {
        for (int i = 0; i < N; i++) {
            LENS_XYZ
            const double d1 = sqrt((x * x + y * y) + z * z);
            const double kz = xi * d1 + z;
            const double d2 = sqrt((x * x + y * y) + kz * kz);
            const double den = alpha * d2 + (1.0 - alpha) * kz;
            int vis = (z > -wlim * d1) & (den > 0);
            const double dd = den == 0 ? 1.0 : den;
            const double mx = x / dd, my = y / dd;
            LENS_OUT
        }
    } else if (model == MODEL_EQUIRECT) {
        for (int i = 0; i < N; i++) {
            LENS_XYZ
            const double d = sqrt((x * x + y * y) + z * z);
            int vis = d > 0;
            const double mx = p_atan2(x, z), my = p_atan2(y, sqrt(x * x + z * z));
            LENS_OUT
        }
    } else {  /* MODEL_LEARNED: r / h(r) = rho with h the min of lines: r = min_k rho b_k / (1 - rho a_k) */
        for (int i = 0; i < N; i++) {
            LENS_XYZ
            const double n = sqrt(x * x + y * y);
            int vis = z > 0;
            const double rho = n / (vis ? z : 1.0);
            double r = rho * lb[0] / (1.0 - rho * la[0]);
            for (int k = 1; k < nl; k++) { const double rk = rho * lb[k] / (1.0 - rho * la[k]); r = rk < r ? rk : r; }
            vis = vis & (r < 1.0);
            const double nn = n == 0 ? 1.0 : n;
            const double mx = r * (x / nn), my = r * (y / nn);
            const double qx = (mx - ex) / eax, qy = (my - ey) / eay;
            vis = vis & (qx * qx + qy * qy <= 1.0 + 1e-12);
            LENS_OUT
        }
    }
#undef LENS_XYZ
#undef LENS_OUT
}

/* splat._apply_mask and render_frames' sum of the lenses, for lens l of n: valid &= mask,
   img *= valid, out = img (one lens) or out += img (from 0), outv |= valid; img (C,P), acc (C,P). */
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

/* The image: acc (3,P) -> im (P,3) uint8: round half to even (rintf in the default rounding
   mode), clamp to 0..255, cast. */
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

/* The steps above on batches (the tests compare them with the torch code): depth (B,H,W) ...
   -> pts (B,N,3), col (B,N,3), ok (B,N); and pts, ok -> uv (B,N,2), key (B,N) for one lens (the
   points given as m = 1 or NaN, dirs = pts, origin = 0: 1 * p + 0 = p exactly). */
int exaug_cloud(const float *depth, const uint8_t *rgb, const float *dirs, const float *origin,
                const uint8_t *ray_ok, int B, int H, int W, int flying, float rj, float ratio, int sky,
                float sky_depth, float *pts, float *col, uint8_t *ok) {
    const size_t N = (size_t)H * W;
    float *m = (float *)malloc(sizeof(float) * N);
    uint8_t *fly = (uint8_t *)malloc(N);
    if (!m || !fly) { free(m); free(fly); return 1; }
    for (int b = 0; b < B; b++) {
        cloud_frame(depth + b * N, rgb + b * N * 3, ray_ok, H, W, flying, rj, ratio, sky, sky_depth, fly, m,
                    col + b * N * 3, ok + b * N);
        points_frame(m, dirs, origin, N, pts + b * N * 3);
    }
    free(m); free(fly);
    return 0;
}

int exaug_lens_keys(const float *pts, const uint8_t *ok, int B, int N, const double *c, const float *T,
                    float *uv, float *key) {
    const float origin[3] = {0.0f, 0.0f, 0.0f};
    float *m = (float *)malloc(sizeof(float) * (size_t)N);
    if (!m) return 1;
    for (int b = 0; b < B; b++) {
        for (int i = 0; i < N; i++) m[i] = ok[(size_t)b * N + i] ? 1.0f : NAN;
        lens_frame(m, pts + (size_t)b * N * 3, origin, N, c, T, uv + (size_t)b * N * 2, key + (size_t)b * N);
    }
    free(m);
    return 0;
}

/* The whole synthesis of frames: depth (B,H,W), rgb (B,H,W,3) of the source (dirs, origin,
   ray_ok: exaug_rays) -> images (B,h,w,3) uint8 and valid (B,h,w) of the target, whose n_lens
   lenses (desc: n_lens x DESC_DOUBLES, T: n_lens x 12, masks: n_lens x (h,w) pixels each lens
   owns) are splatted one after the other, masked, summed (one lens: taken as is), rounded half
   to even and clamped to 0..255.  0 = done, 1 = out of memory. */
int exaug_synth(const float *depth, const uint8_t *rgb, const float *dirs, const float *origin,
                const uint8_t *ray_ok, int B, int H, int W, int flying, float rj, float ratio, int sky,
                float sky_depth, int n_lens, const double *desc, const float *T, const uint8_t *masks, int h, int w,
                int paper, int fill, int maxd, int minn, int visr, float visf, uint8_t *images, uint8_t *valid) {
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
        cloud_frame(depth + (size_t)b * N, rgb + (size_t)b * N * 3, ray_ok, H, W, flying, rj, ratio, sky, sky_depth,
                    fly, m, col, ok);
        for (int l = 0; l < n_lens; l++) {
            lens_frame(m, dirs, origin, N, desc + (size_t)l * DESC_DOUBLES, T + (size_t)l * 12, uv, key);
            splat_frame(&s, uv, key, col, fill, maxd, minn, visf, img, v);
            compose_lens(img, v, masks + (size_t)l * P, l, n_lens, C, P, acc, accv);
        }
        to_uint8(acc, P, images + (size_t)b * P * C);
        memcpy(valid + (size_t)b * P, accv, P);
    }
    splat_scratch_free(&s);
    free(m); free(fly); free(col); free(ok); free(uv); free(key); free(img); free(acc); free(v); free(accv);
    return err;
}

/* For the tests: the portable sin, cos and atan2 on n values (x, y float64) -> s, c, a. */
void exaug_elementary(const double *x, const double *y, int n, double *s, double *c, double *a) {
    for (int i = 0; i < n; i++) {
        p_sincos(x[i], s + i, c + i);
        a[i] = p_atan2(y[i], x[i]);
    }
}
