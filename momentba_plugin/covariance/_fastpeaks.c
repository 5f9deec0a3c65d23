/* Fused covariance kernel: response maps -> (sub-pixel peak, moment covariance, flags), float32.
 *
 * The compiled fast path of momentba_plugin.covariance (loaded by fastpath.py through ctypes; plain
 * C99 with GCC attributes, no Python.h, no OpenMP: fastpath.py splits the maps over its own
 * threads). Each map is visited while it sits in L1:
 *   1. max (first max wins), min and NaN over the valid cells, as exact integer reductions;
 *   2. the 3x3 quadratic sub-pixel fit about the argmax (peak.py's formulas; BORDER_PEAK when the
 *      3x3 is cut by the edge or the mask, or holds a non-finite value: offset 0);
 *   3. E = exp(max(C/tau - cmax/tau, floor)) (0 outside valid) into a scratch buffer, then the
 *      nine windowed moments M[a][b] = sum_y g_y dy^a sum_x E g_x dx^b in blocks of 48 columns
 *      (moments.py's window_basis: g normalised to 1 at the cell nearest mu, d in full-res px);
 *   4. flags and the closed-form eigenvalue clamp of spectral.py, in double.
 * The torch code in moments.py / peak.py / spectral.py is the reference; tests compare the two.
 * Units: mu in map cells (x = column, y = row), Sigma / eigenvalues in full-resolution px^2.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* x86-64 with GCC >= 11: the kernel is compiled three times (AVX-512 with 512-bit vectors, AVX2 +
 * FMA, baseline SSE2) and one is picked when the library loads (__builtin_cpu_supports). GCC's
 * target_clones gave neither FMA nor 512-bit vectors in its clones, hence the explicit instances.
 * Other compilers and CPUs get one portable build (mb_instance() = 0). */
#if defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 11 && defined(__x86_64__) && !defined(MB_NO_DISPATCH)
#define MB_DISPATCH 1
#endif
/* helpers are inlined into every instance of the kernel, so they get its instruction set */
#define MB_INLINE static inline __attribute__((always_inline))

/* CovFlag bits (flags.py) */
enum { MB_FLAT = 1, MB_NAN = 2, MB_EMPTY = 4, MB_UNDERFLOW = 8, MB_BORDER_PEAK = 16, MB_CLAMPED_MAX = 32 };
/* what mb_covariance does: locate the peaks (else mu is an input), compute the moments */
enum { MB_LOCATE = 1, MB_MOMENTS = 2 };
/* layout of the params array */
enum { P_INV_TAU, P_FLOOR, P_FLAT_SPAN, P_Z_MIN, P_INV2S2, P_CELL, P_EIG_MIN, P_EIG_MAX, P_REL_DEGEN, P_TINY, P_COUNT };

#define MB_MAX_SIDE 1024 /* longest map side the kernel takes (fastpath.py checks it) */
#define PAD 16           /* lanes of the partial sums (one AVX-512 vector) */
#define COLS 48          /* columns per block of the window sums (3 AVX-512 vectors per row) */

#define AXIS_LEN (MB_MAX_SIDE + COLS) /* room for one axis of window factors, padded */

/* n rounded up to whole blocks of COLS (the window factors are zero-padded to it) */
static inline int padded(int n) { return (n + COLS - 1) / COLS * COLS; }

/* version of mb_covariance's arguments and outputs: fastpath.py refuses a library built from another */
#define MB_ABI 1
int mb_abi(void) { return MB_ABI; }
int mb_max_side(void) { return MB_MAX_SIDE; }
int mb_param_count(void) { return P_COUNT; }

/* exp(x) in float32 for x <= 88 (Cephes expf: x = n ln2 + r, |r| <= ln2/2, degree-7 polynomial in
 * r, 2^n through the exponent bits; ~2 ulp). Below -87.33 (where 2^n leaves the normal range) 0.
 * n = round(x / ln2) by the 1.5 * 2^23 shifter: the low bits of the shifted value are n, and
 * moved into the exponent field they make 2^n. Branch-free, so the loops calling it vectorise. */
MB_INLINE float exp_nonpositive(float x)
{
    const float lo = -87.33f, shifter = 12582912.0f;
    float xc = x < lo ? lo : (x > 88.0f ? 88.0f : x);
    float t = xc * 1.44269504088896341f + shifter;
    float n = t - shifter;
    float r = xc - n * 0.693359375f + n * 2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    int32_t bits;
    memcpy(&bits, &t, sizeof bits);
    bits = (int32_t)((uint32_t)bits << 23) + 0x3F800000;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return x < lo ? 0.0f : p * scale;
}

/* float bits -> int32 with the same order (NaN with the sign bit clear above +inf, with it set below
 * -inf; -0 as +0), so that max / min / argmax are integer reductions, which vectorise exactly. The
 * map is an involution on everything but -0. */
typedef int32_t i32_alias __attribute__((may_alias));
MB_INLINE int32_t order_key(int32_t b) { return b == INT32_MIN ? 0 : b ^ ((b >> 31) & 0x7FFFFFFF); }
MB_INLINE float key_value(int32_t k)
{
    int32_t b = k ^ ((k >> 31) & 0x7FFFFFFF);
    float f;
    memcpy(&f, &b, sizeof f);
    return f;
}

/* Max (first max wins), min and NaN over the valid cells of one map of n cells: one pass for the
 * max and min keys, one for the first cell holding the max. A NaN in a valid cell -> nan and the
 * first such cell (numpy's argmax); idx = 0 when every valid cell is -inf or none is valid (as
 * peak.argmax_2d gives). */
typedef struct { float max, min; int64_t idx; int nan; } map_stats;

MB_INLINE map_stats scan_map(const float *c, const uint8_t *v, int32_t n)
{
    const i32_alias *cb = (const i32_alias *)c;
    int32_t kmax = INT32_MIN, kmin = INT32_MAX;
    if (v) {
        for (int32_t i = 0; i < n; i++) {
            int32_t k = order_key(cb[i]), m = -(int32_t)(v[i] != 0); /* m: all ones on valid cells */
            int32_t hi = (k & m) | (INT32_MIN & ~m), lo = (k & m) | (INT32_MAX & ~m);
            kmax = hi > kmax ? hi : kmax;
            kmin = lo < kmin ? lo : kmin;
        }
    } else {
        for (int32_t i = 0; i < n; i++) {
            int32_t k = order_key(cb[i]);
            kmax = k > kmax ? k : kmax;
            kmin = k < kmin ? k : kmin;
        }
    }
    const int32_t key_pinf = order_key(0x7F800000), key_ninf = order_key((int32_t)0xFF800000);
    map_stats s = { -INFINITY, key_value(kmin), 0, kmax > key_pinf || kmin < key_ninf };
    if (s.nan) { /* rare: the first valid NaN wins */
        for (int32_t i = 0; i < n; i++)
            if ((!v || v[i]) && c[i] != c[i]) {
                s.idx = i;
                s.max = c[i];
                break;
            }
        return s;
    }
    if (kmax <= key_ninf) /* all valid cells -inf, or none valid */
        return s;
    s.max = key_value(kmax);
    int32_t first = n; /* invalid cells never hold kmax: their key is below every valid one */
    if (v) {
        for (int32_t i = 0; i < n; i++) {
            int32_t at = (v[i] && order_key(cb[i]) == kmax) ? i : n;
            first = at < first ? at : first;
        }
    } else {
        for (int32_t i = 0; i < n; i++) {
            int32_t at = order_key(cb[i]) == kmax ? i : n;
            first = at < first ? at : first;
        }
    }
    s.idx = first;
    return s;
}

/* every one of the n mask bytes (0 / 1) set */
MB_INLINE int all_valid(const uint8_t *v, int64_t n)
{
    uint8_t all = 1;
    for (int64_t i = 0; i < n; i++)
        all &= v[i];
    return all;
}

/* Quadratic-fit offset (x, y) in cells about the flat argmax idx (peak.py's subpixel_offset).
 * Returns 1 (BORDER_PEAK, offset 0) when the 3x3 is cut by the edge or the mask or is not finite. */
MB_INLINE int subpixel_offset(const float *c, const uint8_t *v, int H, int W, int64_t idx, double off[2])
{
    int ix = (int)(idx % W), iy = (int)(idx / W);
    float f[9], sum = 0.0f;
    off[0] = off[1] = 0.0;
    if (ix <= 0 || ix >= W - 1 || iy <= 0 || iy >= H - 1)
        return 1;
    for (int k = 0; k < 9; k++) {
        int64_t cell = (int64_t)(iy + k / 3 - 1) * W + ix + k % 3 - 1;
        if (v && !v[cell])
            return 1;
        f[k] = c[cell];
        sum += f[k];
    }
    if (!isfinite(sum))
        return 1;
    double s = 0.0;
    for (int k = 0; k < 9; k++)
        s += f[k];
    double b = ((double)f[2] + f[5] + f[8] - f[0] - f[3] - f[6]) / 6.0;   /* sum(u f) / 6 */
    double cc = ((double)f[6] + f[7] + f[8] - f[0] - f[1] - f[2]) / 6.0;  /* sum(v f) / 6 */
    double e = ((double)f[0] + f[8] - f[2] - f[6]) / 4.0;                 /* sum(u v f) / 4 */
    double d = ((double)f[0] + f[2] + f[3] + f[5] + f[6] + f[8]) / 2.0 - s / 3.0; /* sum(u^2 f)/2 - sum(f)/3 */
    double g = ((double)f[0] + f[1] + f[2] + f[6] + f[7] + f[8]) / 2.0 - s / 3.0; /* sum(v^2 f)/2 - sum(f)/3 */
    double det = 4.0 * d * g - e * e;
    if (d < 0.0 && det > 0.0) { /* Newton step -H^-1 (b, c), H = [[2d, e], [e, 2g]] */
        off[0] = (e * cc - 2.0 * g * b) / det;
        off[1] = (e * b - 2.0 * d * cc) / det;
    } else { /* per-axis steps where the curvature is negative */
        off[0] = d < 0.0 ? -b / (2.0 * d) : 0.0;
        off[1] = g < 0.0 ? -cc / (2.0 * g) : 0.0;
    }
    for (int a = 0; a < 2; a++)
        off[a] = off[a] < -0.5 ? -0.5 : (off[a] > 0.5 ? 0.5 : off[a]);
    return 0;
}

/* Window factors along one axis (moments.py's window_basis): g = exp((d_near^2 - d^2) inv2s2),
 * d = (i - m) cell, rows (g, g d, g d^2) into out[0..2][0..n), 0 from n to the next multiple of PAD. */
MB_INLINE void window_axis(double m, int n, double cell, double inv2s2, float out[3][AXIS_LEN])
{
    double near = nearbyint(m); /* round half to even, as torch.round */
    near = near < 0.0 ? 0.0 : (near > n - 1 ? n - 1 : near);
    double dn = (near - m) * cell;
    float base = (float)(dn * dn * inv2s2), mf = (float)m, cf = (float)cell, k = (float)inv2s2;
    for (int i = 0; i < padded(n); i++) {
        float d = ((float)i - mf) * cf;
        float g = i < n ? exp_nonpositive(base - d * d * k) : 0.0f;
        out[0][i] = g;
        out[1][i] = g * d;
        out[2][i] = g * d * d;
    }
}

/* M[a][b] = sum_y gy[a][y] sum_x E[y][x] gx[b][x], E = exp(max(C inv_tau + shift, floor)) on valid
 * cells, 0 elsewhere; broken maps (NaN / empty) use E = 1 on valid cells, as moments.py does after
 * zeroing them. e_buf: scratch of H*W + PAD floats; gx zero from W up to padded(W). */
MB_INLINE void window_moment_sums(const float *restrict c, const uint8_t *restrict v, int H, int W, float inv_tau,
                                  float shift, float floor_, int broken, float gx[3][AXIS_LEN],
                                  float gy[3][AXIS_LEN], float *restrict e_buf, double M[3][3])
{
    const int32_t n = H * W;
    if (broken) {
        for (int32_t i = 0; i < n; i++)
            e_buf[i] = (!v || v[i]) ? 1.0f : 0.0f;
    } else if (v) {
        for (int32_t i = 0; i < n; i++) {
            float l = c[i] * inv_tau + shift;
            float e = exp_nonpositive(l < floor_ ? floor_ : l);
            e_buf[i] = v[i] ? e : 0.0f;
        }
    } else {
        for (int32_t i = 0; i < n; i++) {
            float l = c[i] * inv_tau + shift;
            e_buf[i] = exp_nonpositive(l < floor_ ? floor_ : l);
        }
    }
    for (int i = 0; i < COLS; i++) /* the last row's padded tail reads these */
        e_buf[n + i] = 0.0f;
    /* Blocks of COLS columns: col_a[x] = sum_y gy[a][y] E[y][x0 + x] (a fixed-size block, kept in
     * vector registers), then the nine sums over x of col_a gx_b. A block's tail (x0 + x >= W)
     * reads the next row's cells, which meet gx = 0. */
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++)
            M[a][b] = 0.0;
    for (int x0 = 0; x0 < W; x0 += COLS) {
        float col0[COLS] = { 0 }, col1[COLS] = { 0 }, col2[COLS] = { 0 };
        for (int y = 0; y < H; y++) {
            const float *restrict er = e_buf + (int64_t)y * W + x0;
            float g0 = gy[0][y], g1 = gy[1][y], g2 = gy[2][y];
            for (int x = 0; x < COLS; x++) {
                col0[x] += g0 * er[x];
                col1[x] += g1 * er[x];
                col2[x] += g2 * er[x];
            }
        }
        const float *col[3] = { col0, col1, col2 };
        for (int a = 0; a < 3; a++)
            for (int b = 0; b < 3; b++) {
                float acc[PAD] = { 0 }; /* PAD partial sums: a vector accumulator */
                for (int x = 0; x < COLS; x += PAD)
                    for (int j = 0; j < PAD; j++)
                        acc[j] += col[a][x + j] * gx[b][x0 + x + j];
                double sum = 0.0;
                for (int j = 0; j < PAD; j++)
                    sum += acc[j];
                M[a][b] += sum;
            }
    }
}

/* spectral.py's clamp_eigenvalues of S = [[a, b], [b, c]]: out (xx, xy, yx, yy), eig (major, minor). */
MB_INLINE void clamp_eigenvalues(double a, double b, double c, const double *p, float out[4], float eig[2])
{
    double lo = p[P_EIG_MIN], hi = p[P_EIG_MAX];
    double m = 0.5 * (a + c), h = 0.5 * (a - c), q = h * h + b * b;
    double t = p[P_REL_DEGEN] * (fabs(m) + p[P_TINY]);
    double f1, f2, slope, mean_f;
    if (q > t * t) {
        double r = sqrt(q);
        f1 = fmin(fmax(m + r, lo), hi);
        f2 = fmin(fmax(m - r, lo), hi);
        slope = (f1 - f2) / (2.0 * r);
        mean_f = 0.5 * (f1 + f2);
    } else {
        mean_f = fmin(fmax(m, lo), hi);
        slope = (m > lo && m < hi) ? 1.0 : 0.0;
        f1 = f2 = mean_f;
    }
    out[0] = (float)(mean_f + slope * h);
    out[1] = out[2] = (float)(slope * b);
    out[3] = (float)(mean_f - slope * h);
    eig[0] = (float)f1;
    eig[1] = (float)f2;
}

/* The kernel on maps [0, n): see mb_covariance. */
#define MB_ARGS const float *C, const uint8_t *valid, int64_t n, int32_t H, int32_t W, int32_t mode, \
    const double *params, float *mu, float *peak, int32_t *peak_flags, float *Sigma, float *eig, float *raw, \
    float *mean_offset, int32_t *flags
#define MB_PASS C, valid, n, H, W, mode, params, mu, peak, peak_flags, Sigma, eig, raw, mean_offset, flags

MB_INLINE int covariance_body(MB_ARGS)
{
    if (H > MB_MAX_SIDE || W > MB_MAX_SIDE || H < 1 || W < 1)
        return -1;
    const int64_t cells = (int64_t)H * W;
    const float inv_tau = (float)params[P_INV_TAU], floor_ = (float)params[P_FLOOR];
    const float flat_span = (float)params[P_FLAT_SPAN];
    float gx[3][AXIS_LEN], gy[3][AXIS_LEN];
    float *e_buf = (mode & MB_MOMENTS) ? malloc(sizeof(float) * (cells + COLS)) : NULL; /* E of one map */
    if ((mode & MB_MOMENTS) && !e_buf)
        return -2;
    for (int64_t k = 0; k < n; k++) {
        const float *c = C + k * cells;
        const uint8_t *v = valid ? valid + k * cells : NULL;
        if (v && all_valid(v, cells))
            v = NULL; /* most maps are not cut by the image border: the cheaper unmasked loops */
        map_stats s = scan_map(c, v, (int32_t)cells);
        if (mode & MB_LOCATE) {
            double off[2];
            int border = subpixel_offset(c, v, H, W, s.idx, off);
            mu[2 * k] = (float)(s.idx % W) + (float)off[0];
            mu[2 * k + 1] = (float)(s.idx / W) + (float)off[1];
            peak[k] = s.max;
            peak_flags[k] = border ? MB_BORDER_PEAK : 0;
        }
        if (!(mode & MB_MOMENTS))
            continue;
        int nan_row = s.nan || s.max == INFINITY, empty_row = !s.nan && s.max == -INFINITY;
        int bad = nan_row || empty_row;
        float cmax = bad ? 0.0f : s.max;
        double M[3][3];
        window_axis(mu[2 * k], W, params[P_CELL], params[P_INV2S2], gx);
        window_axis(mu[2 * k + 1], H, params[P_CELL], params[P_INV2S2], gy);
        window_moment_sums(c, v, H, W, inv_tau, cmax * -inv_tau, floor_, bad, gx, gy, e_buf, M);
        double Z = M[0][0];
        int underflow = !(Z > params[P_Z_MIN]) && !bad;
        int flat = !bad && !underflow && (s.max - s.min) < flat_span;
        int broken = bad || underflow;
        double Zs = broken ? 1.0 : Z;
        double xx = M[0][2] / Zs, xy = M[1][1] / Zs, yy = M[2][0] / Zs;
        float *S = Sigma + 4 * k, *ev = eig + 2 * k, *R = raw + 4 * k;
        R[0] = (float)xx;
        R[1] = R[2] = (float)xy;
        R[3] = (float)yy;
        mean_offset[2 * k] = (float)(M[0][1] / Zs);
        mean_offset[2 * k + 1] = (float)(M[1][0] / Zs);
        if (broken || flat) { /* uninformative: eig_max * I */
            float hi = (float)params[P_EIG_MAX];
            S[0] = S[3] = hi;
            S[1] = S[2] = 0.0f;
            ev[0] = ev[1] = hi;
        } else {
            clamp_eigenvalues(R[0], R[1], R[3], params, S, ev);
        }
        flags[k] = (flat ? MB_FLAT : 0) | (nan_row ? MB_NAN : 0) | (empty_row ? MB_EMPTY : 0) |
                   (underflow ? MB_UNDERFLOW : 0) | (ev[0] >= (float)params[P_EIG_MAX] ? MB_CLAMPED_MAX : 0);
    }
    free(e_buf);
    return 0;
}

#ifdef MB_DISPATCH
__attribute__((target("arch=x86-64-v4,prefer-vector-width=512"))) static int covariance_avx512(MB_ARGS)
{
    return covariance_body(MB_PASS);
}
__attribute__((target("arch=x86-64-v3"))) static int covariance_avx2(MB_ARGS) { return covariance_body(MB_PASS); }
static int covariance_sse2(MB_ARGS) { return covariance_body(MB_PASS); }

typedef int (*covariance_fn)(MB_ARGS);
static covariance_fn pick_instance(void)
{
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512dq") &&
        __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
        __builtin_cpu_supports("bmi2"))
        return covariance_avx512;
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") && __builtin_cpu_supports("bmi2"))
        return covariance_avx2;
    return covariance_sse2;
}

static covariance_fn instance;
__attribute__((constructor)) static void choose_instance(void) { instance = pick_instance(); }

/* which instance runs here: 3 AVX-512, 2 AVX2, 1 SSE2 (for the benchmark's header) */
int mb_instance(void)
{
    return instance == covariance_avx512 ? 3 : (instance == covariance_avx2 ? 2 : 1);
}
#else
int mb_instance(void) { return 0; }
#endif

/* Maps [0, n) of C (n, H, W) float32 row-major, valid (n, H, W) bytes or NULL. mode: MB_LOCATE
 * and/or MB_MOMENTS. mu (n, 2): written with MB_LOCATE, read otherwise. With MB_LOCATE: peak (n),
 * peak_flags (n, BORDER_PEAK). With MB_MOMENTS: Sigma, raw (n, 4), eig, mean_offset (n, 2),
 * flags (n; FLAT NAN EMPTY UNDERFLOW CLAMPED_MAX). params: see the P_ enum. Outputs a mode does not
 * write may be NULL. Returns 0; -1 when H or W is outside [1, MB_MAX_SIDE], -2 when out of memory.
 * Thread-safe (the caller runs disjoint ranges of maps on several threads). */
int mb_covariance(MB_ARGS)
{
#ifdef MB_DISPATCH
    return instance(MB_PASS);
#else
    return covariance_body(MB_PASS);
#endif
}
