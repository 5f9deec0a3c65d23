/* Fused correlation kernels of the tracker: NCC and descriptor response maps, the ratio test; float32.
 *
 * The compiled fast path of momentba_plugin.frontend (loaded by fastcorr.py through ctypes; C99 with
 * GNU vector extensions; no Python.h, no threads: one call runs on the caller's thread). Each map is
 * computed from the images themselves, with no per-keypoint window copies in Python:
 *   mc_ncc_maps: ncc_response.ncc_maps' computation: the bilinear zero-mean unit-norm template of
 *     each reference point, correlated with its (2R+2p+1)^2 search region of the current image
 *     (made relative to the region's centre pixel, for conditioning, as there), times the current
 *     image's per-pixel 1 / patch norm, clamped to [-1, 1]; the valid mask.
 *   mc_descriptor_maps: correlation.correlate_windows' computation: the dot products of each
 *     reference descriptor with the stride-s descriptor map cells covering the window, then the
 *     separable bilinear interpolation to the 2R+1 image positions per axis; the valid mask.
 *   mc_ambiguous: ambiguity.ambiguous (a second local maximum within the margin of the peak) on
 *     chosen maps, read in place.
 * The numpy / torch code in those modules is the reference and the fallback; tests compare the two.
 *
 * Instruction set: as _fastpeaks.c (x86-64, GCC >= 11): AVX-512, AVX2 + FMA and SSE2 instances of
 * this file's last part, with vectors of 16, 8, 4 floats; each call names the one to run (fastcorr.py
 * picks it as the covariance kernel's: the widest the CPU runs, or MOMENTBA_FASTPATH_ISA's); other
 * compilers and CPUs get one portable build of 4-float vectors (instance code 0).
 */
#ifndef MC_KERNEL_PASS /* ======== the library; the kernel instances are at the end ======== */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 11 && defined(__x86_64__) && !defined(MB_NO_DISPATCH)
#define MC_DISPATCH 1
#endif
#define MC_INLINE static inline __attribute__((always_inline))

#define MC_ABI 3
#define MC_MAX_RADIUS 64  /* largest search radius R (maps up to 129 x 129) */
#define MC_MAX_PATCH 15   /* largest NCC patch radius p */
#define MC_MAX_VL 16
#define MC_MIN_ENERGY 1e-10 /* ncc_response._MIN_ENERGY */
int mc_abi(void) { return MC_ABI; }
int mc_max_radius(void) { return MC_MAX_RADIUS; }
int mc_max_patch(void) { return MC_MAX_PATCH; }

MC_INLINE int64_t clamp_i64(int64_t v, int64_t lo, int64_t hi) { return v < lo ? lo : (v > hi ? hi : v); }
MC_INLINE int64_t floor_div(int64_t a, int64_t b) { return a >= 0 ? a / b : -((-a + b - 1) / b); }

/* The zero-mean unit-norm (2p+1)^2 template of image (H, W) at the sub-pixel point (x, y), as
 * NccImage.patches + ncc_maps build it: samples outside the image take the nearest edge pixel, the
 * x interpolation first; all zero when the patch leaves the image or is textureless. */
static void ncc_template(const float *img, int64_t H, int64_t W, double x, double y, int p, float *t)
{
    const int K = 2 * p + 1;
    int inside = x - p >= 0 && x + p <= W - 1 && y - p >= 0 && y + p <= H - 1;
    double fxd = floor(x), fyd = floor(y);
    float fx = (float)(x - fxd), fy = (float)(y - fyd);
    int64_t x0 = (int64_t)fxd - p, y0 = (int64_t)fyd - p;
    float rows[(2 * MC_MAX_PATCH + 2) * (2 * MC_MAX_PATCH + 1)];
    for (int r = 0; r <= K; r++) {
        const float *line = img + clamp_i64(y0 + r, 0, H - 1) * W;
        for (int c = 0; c < K; c++) {
            float a = line[clamp_i64(x0 + c, 0, W - 1)], b = line[clamp_i64(x0 + c + 1, 0, W - 1)];
            rows[r * K + c] = a * (1 - fx) + b * fx;
        }
    }
    double sum = 0.0;
    for (int r = 0; r < K; r++)
        for (int c = 0; c < K; c++) {
            float v = rows[r * K + c] * (1 - fy) + rows[(r + 1) * K + c] * fy;
            t[r * K + c] = v;
            sum += v;
        }
    float mean = (float)(sum / (K * K));
    double energy = 0.0;
    for (int k = 0; k < K * K; k++) {
        t[k] -= mean;
        energy += (double)t[k] * t[k];
    }
    float scale = (inside && energy > MC_MIN_ENERGY) ? (float)(1.0 / sqrt(energy)) : 0.0f;
    for (int k = 0; k < K * K; k++)
        t[k] *= scale;
}

/* the arguments of an instance's NCC body: see mc_ncc_maps */
#define MC_NCC_ARGS const float *ref, int32_t Hr, int32_t Wr, const float *cur, const float *inv_norm, int32_t Hc, \
    int32_t Wc, int64_t n, const int64_t *order, const double *points, const int64_t *origin, int32_t p, int32_t R, \
    float *resp, uint8_t *valid
#define MC_NCC_PASS ref, Hr, Wr, cur, inv_norm, Hc, Wc, n, order, points, origin, p, R, resp, valid
#define MC_DESC_ARGS const float *desc, int32_t h, int32_t w, int32_t D, int64_t n, const int64_t *order, \
    const float *ref_desc, const int64_t *origin, int32_t R, int32_t stride, int32_t H, int32_t W, float *resp, \
    uint8_t *valid
#define MC_DESC_PASS desc, h, w, D, n, order, ref_desc, origin, R, stride, H, W, resp, valid

#define MC_AMB_ARGS const float *C, const uint8_t *valid, int32_t H, int32_t W, int64_t m, const int64_t *rows, \
    float margin, double exclude, uint8_t *out
#define MC_AMB_PASS C, valid, H, W, m, rows, margin, exclude, out
typedef int (*ncc_fn)(MC_NCC_ARGS);
typedef int (*desc_fn)(MC_DESC_ARGS);
typedef int (*amb_fn)(MC_AMB_ARGS);

/* ---- Kernel instances: this file's last part, once per instance ---- */
#define MC_KERNEL_PASS
#ifdef MC_DISPATCH
#define VL 16
#define MC_ISA avx512
#define MC_ENTRY_TARGET __attribute__((target("arch=x86-64-v4,prefer-vector-width=512")))
#include "_fastcorr.c"
#undef VL
#undef MC_ISA
#undef MC_ENTRY_TARGET
#define VL 8
#define MC_ISA avx2
#define MC_ENTRY_TARGET __attribute__((target("arch=x86-64-v3")))
#include "_fastcorr.c"
#undef VL
#undef MC_ISA
#undef MC_ENTRY_TARGET
#define VL 4
#define MC_ISA sse2
#define MC_ENTRY_TARGET
#include "_fastcorr.c"
#undef VL
#undef MC_ISA
#undef MC_ENTRY_TARGET

/* by instance code, as _fastpeaks.c's (fastpath.ISA_CODES): 3 AVX-512, 2 AVX2, 1 SSE2. Which of them
 * the CPU runs is the covariance library's answer (mb_supports, fastpath.supported_instances):
 * fastcorr.py passes a code it runs. */
static const ncc_fn ncc_instances[4] = {NULL, ncc_body_sse2, ncc_body_avx2, ncc_body_avx512};
static const desc_fn desc_instances[4] = {NULL, desc_body_sse2, desc_body_avx2, desc_body_avx512};
static const amb_fn amb_instances[4] = {NULL, amb_body_sse2, amb_body_avx2, amb_body_avx512};
/* bit c set for each instance code c compiled in */
int mc_compiled(void) { return (1 << 1) | (1 << 2) | (1 << 3); }
#define MC_BODY(table, code) ((code) >= 1 && (code) <= 3 ? table[code] : NULL)
#else
#define VL 4
#define MC_ISA portable
#define MC_ENTRY_TARGET
#include "_fastcorr.c"
#undef VL
#undef MC_ISA
#undef MC_ENTRY_TARGET
static const ncc_fn ncc_instances[1] = {ncc_body_portable};
static const desc_fn desc_instances[1] = {desc_body_portable};
static const amb_fn amb_instances[1] = {amb_body_portable};
/* one portable instance, code 0 */
int mc_compiled(void) { return 1; }
#define MC_BODY(table, code) ((code) == 0 ? table[0] : NULL)
#endif

/* NCC response maps (ncc_response.ncc_maps) of n reference points of image ref (Hr, Wr) in image
 * cur (Hc, Wc) (both float32 row-major; inv_norm: cur's NccImage inv_norm (Hc, Wc), 0 where the
 * patch leaves the image). points (n, 2) float64 (x, y) ref px; origin (n, 2) int64: the image
 * position (x, y) of each map's cell (0, 0) (rint(centre) - R). p: patch radius, R: search radius.
 * order (n,): a permutation of [0, n), the order the maps are computed in (by image row, so that
 * the image rows they read stay in cache); the outputs are by map index.
 * Out: resp (n, S, S) float32, valid (n, S, S) bytes 0 / 1, S = 2R + 1. Returns 0; -1 when R or p is
 * outside [1, MC_MAX_RADIUS] / [1, MC_MAX_PATCH]; -2 when out of memory; -3 when `instance` (the
 * code of the instance to run) is not compiled in. */
int mc_ncc_maps(int32_t instance, MC_NCC_ARGS)
{
    ncc_fn body = MC_BODY(ncc_instances, instance);
    if (!body)
        return -3;
    if (R < 1 || R > MC_MAX_RADIUS || p < 1 || p > MC_MAX_PATCH)
        return -1;
    return body(MC_NCC_PASS);
}

/* Descriptor response maps (correlation.correlate_windows) of n reference descriptors ref_desc
 * (n, D) over the descriptor map desc (h, w, D) float32 of stride `stride` (cell (j, i) is image
 * pixel (stride i, stride j); cells beyond the map repeat its edge); order as for mc_ncc_maps.
 * origin (n, 2) int64: rint of each window's centre (x, y) image px; H, W: the image's size.
 * Out: resp (n, S, S) float32,
 * S = 2R + 1, and valid (n, S, S) bytes: 1 where the cell's image position lies in the image.
 * Returns 0; -1 when R, stride or D is out of range; -2 when out of memory; -3 as mc_ncc_maps. */
int mc_descriptor_maps(int32_t instance, MC_DESC_ARGS)
{
    desc_fn body = MC_BODY(desc_instances, instance);
    if (!body)
        return -3;
    if (R < 1 || R > MC_MAX_RADIUS || stride < 1 || stride > 2 * R || D < 1 || h < 1 || w < 1)
        return -1;
    return body(MC_DESC_PASS);
}

/* The ratio test of ambiguity.ambiguous on maps C (N, H, W) float32 with valid (N, H, W) bytes, for
 * the m maps rows[0..m) (indices into N): out[k] = 1 when map rows[k] has a 3x3 local maximum
 * (neighbours outside the map or the mask do not count) farther than `exclude` cells from the
 * first maximum of its valid cells, within `margin` of it (peak - value < margin, float32), else 0.
 * A map with a NaN in a valid cell, or no valid cell, gives 0 (as there). One vector pass for the
 * peak, one for the rows holding cells within the margin (few on a map worth tracking), whose cells
 * are then tested one by one. Returns 0, or -3 as mc_ncc_maps. */
int mc_ambiguous(int32_t instance, MC_AMB_ARGS)
{
    amb_fn body = MC_BODY(amb_instances, instance);
    if (!body)
        return -3;
    return body(MC_AMB_PASS);
}

#else /* ======== MC_KERNEL_PASS: one instance of the kernels, vectors of VL floats ======== */

#define MC_CAT2(a, b) a##_##b
#define MC_CAT(a, b) MC_CAT2(a, b)
#define vfloat MC_CAT(vfloat, MC_ISA)
#define load_floats MC_CAT(load_floats, MC_ISA)
#define store_floats MC_CAT(store_floats, MC_ISA)
#define mask_lanes MC_CAT(mask_lanes, MC_ISA)
#define conv_block MC_CAT(conv_block, MC_ISA)
#define conv_rows MC_CAT(conv_rows, MC_ISA)
#define column_block MC_CAT(column_block, MC_ISA)
#define conv_columns MC_CAT(conv_columns, MC_ISA)
#define dot MC_CAT(dot, MC_ISA)
#define hsum8 MC_CAT(hsum8, MC_ISA)
#define dots8 MC_CAT(dots8, MC_ISA)
#define ncc_body MC_CAT(ncc_body, MC_ISA)
#define desc_body MC_CAT(desc_body, MC_ISA)
#define amb_body MC_CAT(amb_body, MC_ISA)
#define vint MC_CAT(vint, MC_ISA)
#define vbyte MC_CAT(vbyte, MC_ISA)
#define valid_peak MC_CAT(valid_peak, MC_ISA)
#define row_has_candidate MC_CAT(row_has_candidate, MC_ISA)

typedef float vfloat __attribute__((vector_size(4 * VL)));

MC_INLINE vfloat load_floats(const float *p)
{
    vfloat x;
    memcpy(&x, p, sizeof x);
    return x;
}
MC_INLINE void store_floats(float *p, vfloat x) { memcpy(p, &x, sizeof x); }

/* Output rows y and y + 1, columns [x0, x0 + NV VL) of the correlation of the K x K template t with
 * buf (row stride ld): out[r][x] = sum_kl t[k][l] buf[r + k][x + l]. NV <= 6 vectors per row: 2 NV
 * accumulators stay in registers (16 on SSE2 / AVX2). */
MC_INLINE void conv_block(const float *buf, int ld, const float *t, int K, float *out, int ldo, int y, int x0,
                          const int NV)
{
    vfloat a0[6], a1[6];
    for (int v = 0; v < NV; v++)
        a0[v] = a1[v] = (vfloat){ 0 };
    for (int k = 0; k < K; k++) {
        const float *r0 = buf + (int64_t)(y + k) * ld + x0, *r1 = r0 + ld;
        for (int l = 0; l < K; l++) {
            vfloat wt = (vfloat){ 0 } + t[k * K + l];
            for (int v = 0; v < NV; v++) {
                a0[v] += wt * load_floats(r0 + v * VL + l);
                a1[v] += wt * load_floats(r1 + v * VL + l);
            }
        }
    }
    for (int v = 0; v < NV; v++) {
        store_floats(out + (int64_t)y * ldo + x0 + v * VL, a0[v]);
        store_floats(out + (int64_t)(y + 1) * ldo + x0 + v * VL, a1[v]);
    }
}

/* every output row of one map, in pairs (row S of out is scratch), in groups of up to 6 vectors */
MC_INLINE void conv_rows(const float *buf, int ld, const float *t, int K, float *out, int ldo, int S, int nv)
{
    for (int y = 0; y < S; y += 2)
        for (int g = 0; g < nv; g += 6) {
            int x0 = g * VL;
            switch (nv - g < 6 ? nv - g : 6) {
            case 1: conv_block(buf, ld, t, K, out, ldo, y, x0, 1); break;
            case 2: conv_block(buf, ld, t, K, out, ldo, y, x0, 2); break;
            case 3: conv_block(buf, ld, t, K, out, ldo, y, x0, 3); break;
            case 4: conv_block(buf, ld, t, K, out, ldo, y, x0, 4); break;
            case 5: conv_block(buf, ld, t, K, out, ldo, y, x0, 5); break;
            default: conv_block(buf, ld, t, K, out, ldo, y, x0, 6); break;
            }
        }
}

/* Output column x, rows [y0, y0 + NV VL), of the same correlation, vectorised along y: col holds the
 * K region columns x .. x + K - 1 transposed (col[l][j] = buf[j][x + l], row stride ldc) */
MC_INLINE void column_block(const float *col, int ldc, const float *t, int K, float *out, int ldo, int S, int x,
                            int y0, const int NV)
{
    vfloat acc[6];
    for (int v = 0; v < NV; v++)
        acc[v] = (vfloat){ 0 };
    for (int k = 0; k < K; k++)
        for (int l = 0; l < K; l++) {
            const vfloat wt = (vfloat){ 0 } + t[k * K + l];
            const float *c = col + (int64_t)l * ldc + y0 + k;
            for (int v = 0; v < NV; v++)
                acc[v] += wt * load_floats(c + v * VL);
        }
    for (int v = 0; v < NV; v++)
        for (int lane = 0; lane < VL; lane++) {
            const int y = y0 + v * VL + lane;
            if (y < S)
                out[(int64_t)y * ldo + x] = acc[v][lane];
        }
}

/* Output columns [x0, S) of every row (the few left over by whole row vectors), each as columns of
 * vectors along y rather than as a row vector with mostly unused lanes. col: (K, ldc) scratch,
 * ldc >= ceil(S / VL) VL + K; buf holds rows [0, rows). */
MC_INLINE void conv_columns(const float *buf, int ld, int rows, const float *t, int K, float *out, int ldo, int S,
                            int x0, float *col, int ldc)
{
    const int ny = (S + VL - 1) / VL;
    for (int x = x0; x < S; x++) {
        for (int l = 0; l < K; l++)
            for (int j = 0; j < ldc; j++)
                col[l * ldc + j] = j < rows ? buf[(int64_t)j * ld + x + l] : 0.0f;
        for (int g = 0; g < ny; g += 6) {
            const int y0 = g * VL;
            switch (ny - g < 6 ? ny - g : 6) {
            case 1: column_block(col, ldc, t, K, out, ldo, S, x, y0, 1); break;
            case 2: column_block(col, ldc, t, K, out, ldo, S, x, y0, 2); break;
            case 3: column_block(col, ldc, t, K, out, ldo, S, x, y0, 3); break;
            case 4: column_block(col, ldc, t, K, out, ldo, S, x, y0, 4); break;
            case 5: column_block(col, ldc, t, K, out, ldo, S, x, y0, 5); break;
            default: column_block(col, ldc, t, K, out, ldo, S, x, y0, 6); break;
            }
        }
    }
}

static MC_ENTRY_TARGET int ncc_body(MC_NCC_ARGS)
{
    const int S = 2 * R + 1, K = 2 * p + 1, L = S + 2 * p, nv = (S + VL - 1) / VL;
    const int ld = nv * VL + K, ldo = nv * VL; /* reads reach column nv VL - 1 + K - 1 */
    /* S = whole row vectors + a remainder; a remainder of 1 or 2 columns (S = 8k + 1 with AVX2 at the
     * default radii) is done along y (conv_columns), saving the row vector of mostly unused lanes */
    const int tail = S % VL != 0 && S % VL <= 2 && S >= VL ? S % VL : 0, nv_rows = tail ? S / VL : nv;
    const int ldc = nv * VL + K;
    float *buf = calloc((size_t)(L + 1) * ld + (size_t)(S + 1) * ldo + (size_t)K * ldc, sizeof(float));
    if (!buf)
        return -2;
    float *out = buf + (size_t)(L + 1) * ld, *col = out + (size_t)(S + 1) * ldo;
    float t[(2 * MC_MAX_PATCH + 1) * (2 * MC_MAX_PATCH + 1)];
    uint8_t ok_x[2 * MC_MAX_RADIUS + 1];
    for (int64_t k = 0; k < n; k++) {
        const int64_t i = order[k];
        const double x = points[2 * i], y = points[2 * i + 1];
        const int64_t ox = origin[2 * i], oy = origin[2 * i + 1];
        float *map = resp + i * S * S;
        uint8_t *ok = valid + i * S * S;
        int ref_inside = x - p >= 0 && x + p <= Wr - 1 && y - p >= 0 && y + p <= Hr - 1;
        ncc_template(ref, Hr, Wr, x, y, p, t);
        /* the search region, edge-clamped, minus its centre pixel (origin + R) */
        const float mid = cur[clamp_i64(oy + R, 0, Hc - 1) * Wc + clamp_i64(ox + R, 0, Wc - 1)];
        for (int r = 0; r < L; r++) {
            const float *line = cur + clamp_i64(oy - p + r, 0, Hc - 1) * Wc;
            float *dst = buf + (int64_t)r * ld;
            int64_t c0 = ox - p;
            if (c0 >= 0 && c0 + L <= Wc)
                for (int c = 0; c < L; c++)
                    dst[c] = line[c0 + c] - mid;
            else
                for (int c = 0; c < L; c++)
                    dst[c] = line[clamp_i64(c0 + c, 0, Wc - 1)] - mid;
        }
        conv_rows(buf, ld, t, K, out, ldo, S, nv_rows);
        if (tail)
            conv_columns(buf, ld, L + 1, t, K, out, ldo, S, S - tail, col, ldc);
        /* columns of the map inside the image [c_lo, c_hi), and whose patch fits in it */
        const int64_t c_lo = clamp_i64(-ox, 0, S), c_hi = clamp_i64(Wc - ox, 0, S);
        for (int c = 0; c < S; c++)
            ok_x[c] = (uint8_t)(ox + c - p >= 0 && ox + c + p <= Wc - 1);
        for (int r = 0; r < S; r++) {
            const int64_t py = oy + r;
            const int row_ok = ref_inside && py - p >= 0 && py + p <= Hc - 1;
            float *dst = map + r * S;
            const float *acc = out + r * ldo;
            if (py < 0 || py > Hc - 1 || c_lo >= c_hi)
                memset(dst, 0, sizeof(float) * S);
            else {
                const float *norm = inv_norm + py * Wc + ox;
                for (int64_t c = 0; c < c_lo; c++) dst[c] = 0.0f;
                for (int64_t c = c_lo; c < c_hi; c++) {
                    const float v = acc[c] * norm[c];
                    dst[c] = v < -1.0f ? -1.0f : (v > 1.0f ? 1.0f : v);
                }
                for (int64_t c = c_hi; c < S; c++) dst[c] = 0.0f;
            }
            if (row_ok)
                memcpy(ok + r * S, ok_x, S);
            else
                memset(ok + r * S, 0, S);
        }
    }
    free(buf);
    return 0;
}

/* a . b over D floats (vectors of VL, then the rest) */
MC_INLINE float dot(const float *a, const float *b, int D)
{
    vfloat acc = (vfloat){ 0 };
    int d = 0;
    for (; d + VL <= D; d += VL)
        acc += load_floats(a + d) * load_floats(b + d);
    float s = 0.0f;
    for (int k = 0; k < VL; k++)
        s += acc[k];
    for (; d < D; d++)
        s += a[d] * b[d];
    return s;
}

#if VL == 8
/* lane sums of 8 vectors: out[k] = sum of v[k]'s lanes (pairwise adds, as vhaddps + one cross-half add) */
MC_INLINE vfloat hsum8(const vfloat v[8])
{
    typedef int32_t vidx __attribute__((vector_size(32)));
    const vidx even = { 0, 2, 8, 10, 4, 6, 12, 14 }, odd = { 1, 3, 9, 11, 5, 7, 13, 15 };
    vfloat t[4], u[2];
    for (int k = 0; k < 4; k++)
        t[k] = __builtin_shuffle(v[2 * k], v[2 * k + 1], even) + __builtin_shuffle(v[2 * k], v[2 * k + 1], odd);
    for (int k = 0; k < 2; k++)
        u[k] = __builtin_shuffle(t[2 * k], t[2 * k + 1], even) + __builtin_shuffle(t[2 * k], t[2 * k + 1], odd);
    const vidx lo = { 0, 1, 2, 3, 8, 9, 10, 11 }, hi = { 4, 5, 6, 7, 12, 13, 14, 15 };
    return __builtin_shuffle(u[0], u[1], lo) + __builtin_shuffle(u[0], u[1], hi);
}

/* out[0..8) = dots of r (D floats, D a multiple of 8) with the cells (x0 + k) of one map row
 * (clamped to [0, w)) */
MC_INLINE void dots8(const float *line, int64_t w, int64_t x0, const float *r, int D, float *out)
{
    vfloat acc[8];
    for (int k = 0; k < 8; k++) {
        const float *c = line + clamp_i64(x0 + k, 0, w - 1) * D;
        acc[k] = (vfloat){ 0 };
        for (int d = 0; d < D; d += 8)
            acc[k] += load_floats(c + d) * load_floats(r + d);
    }
    store_floats(out, hsum8(acc));
}
#endif

static MC_ENTRY_TARGET int desc_body(MC_DESC_ARGS)
{
    const int S = 2 * R + 1, cells = (2 * R + stride - 1) / stride + 2;
    float *coarse = malloc(sizeof(float) * ((size_t)cells * cells + (size_t)S * cells));
    if (!coarse)
        return -2;
    float *rows = coarse + (size_t)cells * cells; /* (cells, S): interpolated along x */
    float fx[2 * MC_MAX_RADIUS + 1];
    int j0[2 * MC_MAX_RADIUS + 1];
    uint8_t ok_x[2 * MC_MAX_RADIUS + 1];
    for (int64_t k = 0; k < n; k++) {
        const int64_t i = order[k];
        const float *r = ref_desc + i * D;
        const int64_t ox = origin[2 * i], oy = origin[2 * i + 1];
        const int64_t sx = floor_div(ox - R, stride), sy = floor_div(oy - R, stride); /* first map cell */
        const int64_t phx = ox - R - stride * sx, phy = oy - R - stride * sy;          /* in [0, stride) */
        for (int a = 0; a < cells; a++) {
            const float *line = desc + clamp_i64(sy + a, 0, h - 1) * w * D;
            int b = 0;
#if VL == 8
            if (D == 16) /* 8 cells at a time, their lane sums in one transposing reduction */
                for (; b + 8 <= cells; b += 8)
                    dots8(line, w, sx + b, r, 16, coarse + a * cells + b); /* (the shipped network's D) */
            else if (D % VL == 0)
                for (; b + 8 <= cells; b += 8)
                    dots8(line, w, sx + b, r, D, coarse + a * cells + b);
#endif
            for (; b < cells; b++)
                coarse[a * cells + b] = dot(line + clamp_i64(sx + b, 0, w - 1) * D, r, D);
        }
        for (int x = 0; x < S; x++) { /* x weights: cell j0[x] gets 1 - fx[x], j0[x] + 1 gets fx[x] */
            const int64_t q = phx + x;
            j0[x] = (int)(q / stride);
            fx[x] = (float)((double)(q - j0[x] * stride) / stride);
        }
        for (int a = 0; a < cells; a++) /* along x first (rows (cells, S)), then along y, rows contiguous */
            for (int x = 0; x < S; x++)
                rows[a * S + x] = (1.0f - fx[x]) * coarse[a * cells + j0[x]] + fx[x] * coarse[a * cells + j0[x] + 1];
        float *map = resp + i * S * S;
        uint8_t *ok = valid + i * S * S;
        for (int x = 0; x < S; x++)
            ok_x[x] = (uint8_t)(ox - R + x >= 0 && ox - R + x <= W - 1);
        for (int y = 0; y < S; y++) {
            const int64_t q = phy + y, i0 = q / stride;
            const float f = (float)((double)(q - i0 * stride) / stride), g = 1.0f - f;
            const float *r0 = rows + i0 * S, *r1 = r0 + S;
            float *dst = map + y * S;
            for (int x = 0; x < S; x++)
                dst[x] = g * r0[x] + f * r1[x];
            if (oy - R + y >= 0 && oy - R + y <= H - 1)
                memcpy(ok + y * S, ok_x, S);
            else
                memset(ok + y * S, 0, S);
        }
    }
    free(coarse);
    return 0;
}

/* ---- the ratio test (mc_ambiguous) ---- */
typedef int32_t vint __attribute__((vector_size(4 * VL)));
typedef uint8_t vbyte __attribute__((vector_size(VL)));

/* VL mask bytes (0 / 1) as -1 / 0 lanes */
MC_INLINE vint mask_lanes(const uint8_t *v)
{
    vbyte b;
    memcpy(&b, v, sizeof b);
    return __builtin_convertvector(b, vint) != 0;
}

/* The max of the n cells c where v is set (-inf when none); *nan: 1 when one of them is NaN. */
MC_INLINE float valid_peak(const float *c, const uint8_t *v, int64_t n, int *nan)
{
    const vfloat lowest = (vfloat){ 0 } - INFINITY;
    vfloat hi = lowest;
    vint bad = (vint){ 0 };
    int64_t i = 0;
    for (; i + VL <= n; i += VL) {
        const vint keep = mask_lanes(v + i);
        const vfloat x = load_floats(c + i);
        bad |= keep & (x != x);
        const vint up = keep & (x > hi);
        hi = (vfloat)((up & (vint)x) | (~up & (vint)hi));
    }
    float peak = -INFINITY;
    int any_nan = 0;
    for (int k = 0; k < VL; k++) {
        peak = hi[k] > peak ? hi[k] : peak;
        any_nan |= bad[k] != 0;
    }
    for (; i < n; i++)
        if (v[i]) {
            any_nan |= c[i] != c[i];
            peak = c[i] > peak ? c[i] : peak;
        }
    *nan = any_nan;
    return peak;
}

/* 1 when one of the W cells of a row with v set has peak - c < margin */
MC_INLINE int row_has_candidate(const float *c, const uint8_t *v, int W, float peak, float margin)
{
    vint any = (vint){ 0 };
    int x = 0;
    for (; x + VL <= W; x += VL)
        any |= mask_lanes(v + x) & ((vfloat){ 0 } + peak - load_floats(c + x) < margin);
    int hit = 0;
    for (int k = 0; k < VL; k++)
        hit |= any[k] != 0;
    for (; x < W; x++)
        hit |= v[x] && peak - c[x] < margin;
    return hit;
}

static MC_ENTRY_TARGET int amb_body(MC_AMB_ARGS)
{
    const int64_t cells = (int64_t)H * W;
    const double ex2 = exclude * exclude;
    for (int64_t k = 0; k < m; k++) {
        const float *c = C + rows[k] * cells;
        const uint8_t *v = valid + rows[k] * cells;
        out[k] = 0;
        int nan;
        const float peak = valid_peak(c, v, cells, &nan);
        if (nan || !isfinite(peak))
            continue; /* (no valid cell: peak -inf) */
        int64_t best = 0;
        while (!(v[best] && c[best] == peak)) /* the first valid cell holding it */
            best++;
        const int by = (int)(best / W), bx = (int)(best % W);
        for (int y = 0; y < H && !out[k]; y++) {
            const float *cr = c + (int64_t)y * W;
            const uint8_t *vr = v + (int64_t)y * W;
            if (!row_has_candidate(cr, vr, W, peak, margin))
                continue;
            for (int xx = 0; xx < W && !out[k]; xx++) {
                const float x = cr[xx];
                if (!vr[xx] || !(peak - x < margin))
                    continue;
                if ((double)(y - by) * (y - by) + (double)(xx - bx) * (xx - bx) <= ex2)
                    continue;
                int is_max = 1;
                for (int dy = -1; dy <= 1 && is_max; dy++)
                    for (int dx = -1; dx <= 1; dx++) {
                        const int ny = y + dy, nx = xx + dx;
                        if ((dy || dx) && ny >= 0 && ny < H && nx >= 0 && nx < W && v[(int64_t)ny * W + nx] &&
                            c[(int64_t)ny * W + nx] > x) {
                            is_max = 0;
                            break;
                        }
                    }
                out[k] = (uint8_t)is_max;
            }
        }
    }
    return 0;
}

#undef vfloat
#undef load_floats
#undef store_floats
#undef mask_lanes
#undef conv_block
#undef conv_rows
#undef column_block
#undef conv_columns
#undef dot
#undef hsum8
#undef dots8
#undef ncc_body
#undef desc_body
#undef amb_body
#undef vint
#undef vbyte
#undef valid_peak
#undef row_has_candidate
#endif /* MC_KERNEL_PASS */
