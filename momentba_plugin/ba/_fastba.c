/* Compiled core of the BA's normal equations and Schur reduction; float64, plain C99.
 *
 * The compiled fast path of momentba_plugin.ba.schur (loaded by fastba.py through ctypes; no
 * Python.h, no threads, no instruction-set instances: the same baseline x86-64 code runs on every
 * CPU, and without FMA contraction there it gives the same numbers on every CPU). It does, in loops
 * over observations and points, what the numpy code there does with gathers, reductions and one
 * dense product per chunk of points:
 *   mba_linearize: lm._State.linearize: residuals, Jacobians, Huber weights (IRLS or the exact
 *     Hessian's projection) and the blocks assemble_gauss_newton sums (Hcc, gc, Hpp, gp, and the
 *     cross blocks Hcp);
 *   mba_squared_errors: |e|^2 and the depth per observation (lm._State.evaluate's residuals);
 *   mba_reduce: ReducedSystem's reduction: the 3x3 point factors M (the inverse Cholesky factor,
 *     closed form, as cholesky3_inverse; or given), G^T = M Hcp^T per cross observation and
 *     S = Hcc - sum_p G_p G_p^T, accumulated per point over the pairs of its observations;
 *   mba_reduce_rhs / mba_back_substitute: the two sparse products of ReducedSystem.solve;
 *   mba_pose_lm: the LM iterations of one pose against fixed points (pose_only._lm), with its
 *     linearisation, 6x6 solve (LU with partial pivoting, as numpy.linalg.solve) and se3_exp.
 * The numpy code is the reference and the fallback; tests compare the two.
 *
 * Layouts (all C-contiguous): Hcc (F, 6, 6);
 * gc (F, 6); Hpp (P, 3, 3); gp (P, 3); Hcp (6, 3, B) and Gt (B, 3, 6) over the cross observations
 * (free camera and free point) in observation order; S (6F, 6F); z (P, 3); ids int64.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MBA_ABI 3
#define PIVOT_RTOL 1e-12 /* schur.PIVOT_RTOL */
/* an AVX2 instance of the reduction beside the baseline one, picked by the loader: wider vectors of
 * the same IEEE operations in the same order (no FMA, no reassociation), so the same numbers */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && !defined(MB_NO_DISPATCH)
#define MBA_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define MBA_CLONES
#endif

int mba_abi(void) { return MBA_ABI; }

/* The camera point Xc = R_cw X + t_cw of observation o (in transform_rows' order of the sums) and its
 * whitened residual e = U (uv - pi(Xc)) (as jacobians.whitened_residuals). */
static inline void observation_residual(int64_t o, int64_t O, const double *R, const double *Xw, const double *uv_t,
                                        const double *U_t, const double *K, double xc[3], double e[2])
{
    for (int i = 0; i < 3; i++)
        xc[i] = R[4 * i] * Xw[0] + R[4 * i + 1] * Xw[1] + R[4 * i + 2] * Xw[2] + R[4 * i + 3];
    const double iz = 1.0 / xc[2];
    const double r0 = uv_t[o] - (K[0] * xc[0] * iz + K[2]), r1 = uv_t[O + o] - (K[1] * xc[1] * iz + K[3]);
    e[0] = U_t[o] * r0 + U_t[O + o] * r1;
    e[1] = U_t[2 * O + o] * r1;
}

/* Per observation |e|^2 (s, O) and the camera-frame depth (depth, O) at (T, X), arrays as in
 * mba_linearize. Returns 0, or -1 on an index out of range. */
int mba_squared_errors(int64_t O, int64_t M, int64_t Pw, const int64_t *cam, const int64_t *pt, const double *T,
                       const double *X, const double *uv_t, const double *U_t, const double *K, double *s,
                       double *depth)
{
    for (int64_t o = 0; o < O; o++) {
        const int64_t m = cam[o], q = pt[o];
        if (m < 0 || m >= M || q < 0 || q >= Pw)
            return -1;
        double xc[3], e[2];
        observation_residual(o, O, T + 16 * m, X + 3 * q, uv_t, U_t, K, xc, e);
        s[o] = e[0] * e[0] + e[1] * e[1];
        depth[o] = xc[2];
    }
    return 0;
}

/* One observation's terms of the normal equations: Jch^T Jch (upper triangle) and Jc^T e into its
 * free camera c's blocks, Jph^T Jph and Jp^T e into its free point p's (-1: fixed, nothing added). */
static void add_observation(int64_t c, int64_t p, const double jc[2][6], const double jp[2][3],
                            const double hc[2][6], const double hp[2][3], double e0, double e1, double *Hcc,
                            double *gc, double *Hpp, double *gp)
{
    if (c >= 0) {
        double *H = Hcc + 36 * c, *g = gc + 6 * c;
        for (int i = 0; i < 6; i++) {
            for (int j = i; j < 6; j++)
                H[6 * i + j] += hc[0][i] * hc[0][j] + hc[1][i] * hc[1][j];
            g[i] += jc[0][i] * e0 + jc[1][i] * e1;
        }
    }
    if (p >= 0) {
        double *H = Hpp + 9 * p, *g = gp + 3 * p;
        for (int i = 0; i < 3; i++) {
            for (int j = i; j < 3; j++)
                H[3 * i + j] += hp[0][i] * hp[0][j] + hp[1][i] * hp[1][j];
            g[i] += jp[0][i] * e0 + jp[1][i] * e1;
        }
    }
}

/* The lower triangles of the camera and point blocks mirror the upper ones. */
static void mirror_blocks(int64_t F, int64_t P, double *Hcc, double *Hpp)
{
    for (int64_t c = 0; c < F; c++)
        for (int i = 1; i < 6; i++)
            for (int j = 0; j < i; j++)
                Hcc[36 * c + 6 * i + j] = Hcc[36 * c + 6 * j + i];
    for (int64_t p = 0; p < P; p++)
        for (int i = 1; i < 3; i++)
            for (int j = 0; j < i; j++)
                Hpp[9 * p + 3 * i + j] = Hpp[9 * p + 3 * j + i];
}

/* The Gauss-Newton normal equations of the Huber cost at (T, X), as lm._State.linearize computes
 * them: per observation o the camera point Xc = R_cw X + t_cw (T (M, 4, 4) row-major T_cw, X (Pw, 3)
 * world points, cam / pt (O,) their indices), the whitened residual e = U (uv - pi(Xc)) (uv_t (2, O)
 * px, U_t (3, O) = u00, u01, u11, K = fx, fy, cx, cy), its Jacobians (pose twist, left, translation
 * first; world point) and, for a finite huber_k, e and J scaled by sqrt(w), w = 1 (|e| <= k) or
 * k / |e|; with `exact`, the Hessian rows of the observations with |e|^2 > k^2 projected orthogonal
 * to n = e / |e|. Then the blocks as assembled by schur.assemble_gauss_newton: fc / fp (O,) free
 * ids (-1: fixed); Hcc (F, 6, 6), gc (F, 6), Hpp (P, 3, 3), gp (P, 3), Hcp (6, 3, B) over the cross
 * observations in observation order; and, as mba_squared_errors, |e|^2 (before the Huber scaling)
 * and the depth per observation into s and depth. Returns 0, or -1 on an id out of range. */
int mba_linearize(int64_t O, int64_t M, int64_t Pw, int64_t F, int64_t P, int64_t B, const int64_t *cam,
                  const int64_t *pt, const int64_t *fc, const int64_t *fp, const double *T, const double *X,
                  const double *uv_t, const double *U_t, const double *K, double huber_k, int exact,
                  double *Hcc, double *gc, double *Hpp, double *gp, double *Hcp, double *s_out, double *depth)
{
    memset(Hcc, 0, sizeof(double) * 36 * F);
    memset(gc, 0, sizeof(double) * 6 * F);
    memset(Hpp, 0, sizeof(double) * 9 * P);
    memset(gp, 0, sizeof(double) * 3 * P);
    const double fx = K[0], fy = K[1], k2 = huber_k * huber_k;
    const int robust = isfinite(huber_k);
    int64_t b = 0;
    for (int64_t o = 0; o < O; o++) {
        const int64_t c = fc[o], p = fp[o], m = cam[o], q = pt[o];
        if (c >= F || p >= P || m < 0 || m >= M || q < 0 || q >= Pw)
            return -1;
        const double *R = T + 16 * m;
        double xc[3], e[2];
        observation_residual(o, O, R, X + 3 * q, uv_t, U_t, K, xc, e);
        const double x = xc[0], y = xc[1], z = xc[2], iz = 1.0 / z;
        const double u00 = U_t[o], u01 = U_t[O + o], u11 = U_t[2 * O + o];
        double e0 = e[0], e1 = e[1];
        const double p0x = fx * iz, p0z = -fx * x * iz * iz, p1y = fy * iz, p1z = -fy * y * iz * iz;
        double jc[2][6], jp[2][3];
        jc[0][0] = -u00 * p0x;
        jc[0][1] = -u01 * p1y;
        jc[0][2] = -(u00 * p0z + u01 * p1z);
        jc[1][0] = 0.0;
        jc[1][1] = -u11 * p1y;
        jc[1][2] = -u11 * p1z;
        for (int r = 0; r < 2; r++) {
            const double *a = jc[r];
            jc[r][3] = y * a[2] - z * a[1];
            jc[r][4] = z * a[0] - x * a[2];
            jc[r][5] = x * a[1] - y * a[0];
            for (int j = 0; j < 3; j++)
                jp[r][j] = a[0] * R[j] + a[1] * R[4 + j] + a[2] * R[8 + j];
        }
        double hc[2][6], hp[2][3];
        const double s = e0 * e0 + e1 * e1;
        s_out[o] = s;
        depth[o] = z;
        if (robust) {
            const double en = sqrt(s);
            const double sw = sqrt(en <= huber_k ? 1.0 : huber_k / (en > 1e-300 ? en : 1e-300));
            if (sw != 1.0) {
                e0 *= sw;
                e1 *= sw;
                for (int r = 0; r < 2; r++) {
                    for (int j = 0; j < 6; j++)
                        jc[r][j] *= sw;
                    for (int j = 0; j < 3; j++)
                        jp[r][j] *= sw;
                }
            }
        }
        memcpy(hc, jc, sizeof hc);
        memcpy(hp, jp, sizeof hp);
        if (robust && exact && s > k2) {
            const double ss = e0 * e0 + e1 * e1, nrm = sqrt(ss > 1e-300 ? ss : 1e-300);
            const double n0 = e0 / nrm, n1 = e1 / nrm;
            for (int j = 0; j < 6; j++) {
                const double nj = n0 * jc[0][j] + n1 * jc[1][j];
                hc[0][j] = jc[0][j] - n0 * nj;
                hc[1][j] = jc[1][j] - n1 * nj;
            }
            for (int j = 0; j < 3; j++) {
                const double nj = n0 * jp[0][j] + n1 * jp[1][j];
                hp[0][j] = jp[0][j] - n0 * nj;
                hp[1][j] = jp[1][j] - n1 * nj;
            }
        }
        add_observation(c, p, jc, jp, hc, hp, e0, e1, Hcc, gc, Hpp, gp);
        if (c >= 0 && p >= 0) {
            if (b >= B)
                return -1;
            for (int i = 0; i < 6; i++)
                for (int j = 0; j < 3; j++)
                    Hcp[(3 * i + j) * B + b] = hc[0][i] * hp[0][j] + hc[1][i] * hp[1][j];
            b++;
        }
    }
    mirror_blocks(F, P, Hcc, Hpp);
    return b == B ? 0 : -1;
}

/* The inverse lower Cholesky factor of the SPD 3x3 block H into M (row-major), with the operations
 * of schur.cholesky3_inverse in its order (the same numbers); 0 and M = 0 when not positive definite. */
static int cholesky3_inverse(const double *H, double *M)
{
    const double a00 = H[0], a10 = H[3], a11 = H[4], a20 = H[6], a21 = H[7], a22 = H[8];
    int ok = a00 > 0;
    const double l00 = sqrt(ok ? a00 : 1.0);
    const double l10 = a10 / l00, l20 = a20 / l00;
    const double d1 = a11 - l10 * l10;
    ok = ok && d1 > PIVOT_RTOL * fabs(a11);
    const double l11 = sqrt(ok ? d1 : 1.0);
    const double l21 = (a21 - l20 * l10) / l11;
    const double d2 = a22 - l20 * l20 - l21 * l21;
    ok = ok && d2 > PIVOT_RTOL * fabs(a22);
    const double l22 = sqrt(ok ? d2 : 1.0);
    memset(M, 0, 9 * sizeof(double));
    if (!ok)
        return 0;
    const double m00 = 1.0 / l00, m11 = 1.0 / l11, m22 = 1.0 / l22;
    const double m10 = -l10 * m00 * m11;
    M[0] = m00;
    M[4] = m11;
    M[8] = m22;
    M[3] = m10;
    M[7] = -l21 * m11 * m22;
    M[6] = -(l20 * m00 + l21 * m10) * m22;
    return 1;
}

/* The Schur reduction of the (damped) system. bc / bp (B,): camera / point of each cross
 * observation; order (B,): the cross observations grouped by point, group g = order[starts[g] ..
 * starts[g + 1] - 1] (n_groups groups). Factors: factors_in (P, 3, 3) when given (M^T M in place of
 * Hpp^-1), else the inverse Cholesky factors of Hpp, written to M with ok (P,) (1: positive
 * definite). Writes Gt (B, 3, 6) and S (6F, 6F) = Hcc (block diagonal) - sum G G^T, symmetric.
 * Returns 0, or -1 on an id or a group out of range. */
MBA_CLONES int mba_reduce(int64_t F, int64_t P, int64_t B, const int64_t *bc, const int64_t *bp, const int64_t *order,
               const int64_t *starts, int64_t n_groups, const double *Hcc, const double *Hpp,
               const double *Hcp, const double *factors_in, double *M, uint8_t *ok, double *Gt, double *S)
{
    const int64_t n = 6 * F;
    for (int64_t p = 0; p < P; p++) {
        if (factors_in) {
            memcpy(M + 9 * p, factors_in + 9 * p, 9 * sizeof(double));
            ok[p] = 1;
        } else {
            ok[p] = (uint8_t)cholesky3_inverse(Hpp + 9 * p, M + 9 * p);
        }
    }
    for (int64_t b = 0; b < B; b++) { /* G^T = M Hcp^T, (3, 6) per cross observation */
        const int64_t p = bp[b];
        if (p < 0 || p >= P || bc[b] < 0 || bc[b] >= F)
            return -1;
        const double *m = M + 9 * p;
        for (int i = 0; i < 3; i++)
            for (int k = 0; k < 6; k++)
                Gt[18 * b + 6 * i + k] = m[3 * i] * Hcp[(3 * k) * B + b] + m[3 * i + 1] * Hcp[(3 * k + 1) * B + b] +
                                          m[3 * i + 2] * Hcp[(3 * k + 2) * B + b];
    }
    for (int64_t g = 0; g < n_groups; g++) { /* the grouping must index the B cross observations */
        if (starts[g] < 0 || starts[g] > starts[g + 1] || starts[g + 1] > B)
            return -1;
        for (int64_t u = starts[g]; u < starts[g + 1]; u++)
            if (order[u] < 0 || order[u] >= B)
                return -1;
    }
    memset(S, 0, sizeof(double) * n * n);
    for (int64_t g = 0; g < n_groups; g++) { /* -G_p G_p^T into the upper block triangle */
        for (int64_t u = starts[g]; u < starts[g + 1]; u++) {
            const int64_t a = order[u], ca = bc[a];
            double ga[3][6];
            for (int i = 0; i < 3; i++)
                for (int k = 0; k < 6; k++)
                    ga[i][k] = Gt[18 * a + 6 * i + k];
            for (int64_t v = u; v < starts[g + 1]; v++) {
                const int64_t d = order[v], cd = bc[d];
                double gd[3][6], X[6][6];
                for (int i = 0; i < 3; i++)
                    for (int k = 0; k < 6; k++)
                        gd[i][k] = Gt[18 * d + 6 * i + k];
                for (int k = 0; k < 6; k++)
                    for (int l = 0; l < 6; l++)
                        X[k][l] = ga[0][k] * gd[0][l] + ga[1][k] * gd[1][l] + ga[2][k] * gd[2][l];
                if (ca < cd || (ca == cd && u == v)) { /* block (ca, cd) -= X */
                    double *Sb = S + 6 * ca * n + 6 * cd;
                    for (int k = 0; k < 6; k++)
                        for (int l = 0; l < 6; l++)
                            Sb[k * n + l] -= X[k][l];
                } else if (ca > cd) { /* block (cd, ca) -= X^T */
                    double *Sb = S + 6 * cd * n + 6 * ca;
                    for (int k = 0; k < 6; k++)
                        for (int l = 0; l < 6; l++)
                            Sb[k * n + l] -= X[l][k];
                } else { /* two observations of the point by one camera: both products */
                    double *Sb = S + 6 * ca * n + 6 * ca;
                    for (int k = 0; k < 6; k++)
                        for (int l = 0; l < 6; l++)
                            Sb[k * n + l] -= X[k][l] + X[l][k];
                }
            }
        }
    }
    for (int64_t c = 0; c < F; c++)
        for (int k = 0; k < 6; k++)
            for (int l = 0; l < 6; l++)
                S[(6 * c + k) * n + 6 * c + l] += Hcc[36 * c + 6 * k + l];
    for (int64_t r = 1; r < n; r++) /* the lower triangle mirrors the upper one */
        for (int64_t c = 0; c < r; c++)
            S[r * n + c] = S[c * n + r];
    return 0;
}

/* rhs (6F,) -= sum over cross observations of G z[p]: rhs[6c + k] -= sum_i Gt[b, i, k] z[p, i]. */
int mba_reduce_rhs(int64_t F, int64_t P, int64_t B, const int64_t *bc, const int64_t *bp, const double *Gt,
                   const double *z, double *rhs)
{
    for (int64_t b = 0; b < B; b++) {
        const int64_t c = bc[b], p = bp[b];
        if (c < 0 || c >= F || p < 0 || p >= P)
            return -1;
        for (int k = 0; k < 6; k++)
            rhs[6 * c + k] -= Gt[18 * b + k] * z[3 * p] + Gt[18 * b + 6 + k] * z[3 * p + 1] +
                              Gt[18 * b + 12 + k] * z[3 * p + 2];
    }
    return 0;
}

/* z (P, 3) -= sum over cross observations of G^T dc[c]: z[p, i] -= sum_k Gt[b, i, k] dc[6c + k]. */
int mba_back_substitute(int64_t F, int64_t P, int64_t B, const int64_t *bc, const int64_t *bp, const double *Gt,
                        const double *dc, double *z)
{
    for (int64_t b = 0; b < B; b++) {
        const int64_t c = bc[b], p = bp[b];
        if (c < 0 || c >= F || p < 0 || p >= P)
            return -1;
        for (int i = 0; i < 3; i++) {
            double s = 0.0;
            for (int k = 0; k < 6; k++)
                s += Gt[18 * b + 6 * i + k] * dc[6 * c + k];
            z[3 * p + i] -= s;
        }
    }
    return 0;
}

/* Solve the 6x6 system A d = b by LU with partial pivoting (what numpy.linalg.solve's LAPACK dgesv
 * does); A and b are overwritten. Returns 0, or -1 when a pivot is exactly zero (numpy's
 * LinAlgError). */
static int solve6(double A[36], double b[6], double d[6])
{
    int perm[6] = {0, 1, 2, 3, 4, 5};
    for (int k = 0; k < 6; k++) {
        int piv = k;
        for (int i = k + 1; i < 6; i++)
            if (fabs(A[6 * perm[i] + k]) > fabs(A[6 * perm[piv] + k]))
                piv = i;
        const int tmp = perm[k];
        perm[k] = perm[piv];
        perm[piv] = tmp;
        const double *rk = A + 6 * perm[k];
        if (rk[k] == 0.0)
            return -1;
        for (int i = k + 1; i < 6; i++) {
            double *ri = A + 6 * perm[i];
            const double f = ri[k] / rk[k];
            ri[k] = f;
            for (int j = k + 1; j < 6; j++)
                ri[j] -= f * rk[j];
        }
    }
    double y[6];
    for (int i = 0; i < 6; i++) {
        double v = b[perm[i]];
        for (int j = 0; j < i; j++)
            v -= A[6 * perm[i] + j] * y[j];
        y[i] = v;
    }
    for (int i = 5; i >= 0; i--) {
        double v = y[i];
        for (int j = i + 1; j < 6; j++)
            v -= A[6 * perm[i] + j] * d[j];
        d[i] = v / A[6 * perm[i] + i];
    }
    return 0;
}

/* Horner's rule over the 5 Taylor coefficients c (powers of t2), as geometry.lie.series. */
static double series5(const double *c, double t2)
{
    double out = c[4];
    for (int k = 3; k >= 0; k--)
        out = out * t2 + c[k];
    return out;
}

/* out = se3_exp(xi) @ T (xi = (rho, phi), translation first; T, out row-major 4x4) with the
 * formulas of geometry.lie.se3_exp: the Rodrigues coefficients A, B, C from `series` (3 x 5: lie's
 * SERIES_A, SERIES_B, SERIES_C) below the angle `small`, R = I + A W + B W^2, t = (I + B W + C W^2) rho. */
static void se3_exp_times(const double xi[6], const double *series, double small, const double T[16], double out[16])
{
    const double *rho = xi, *phi = xi + 3;
    const double theta = sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]);
    double A, B, C;
    if (theta < small) {
        const double t2 = theta * theta;
        A = series5(series, t2);
        B = series5(series + 5, t2);
        C = series5(series + 10, t2);
    } else {
        const double h = sin(0.5 * theta) / (0.5 * theta);
        A = sin(theta) / theta;
        B = 0.5 * (h * h);
        C = (theta - sin(theta)) / (theta * theta * theta);
    }
    const double W[3][3] = {{0.0, -phi[2], phi[1]}, {phi[2], 0.0, -phi[0]}, {-phi[1], phi[0], 0.0}};
    double W2[3][3], E[16] = {0.0};
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            W2[i][j] = W[i][0] * W[0][j] + W[i][1] * W[1][j] + W[i][2] * W[2][j];
    for (int i = 0; i < 3; i++) {
        double t = 0.0;
        for (int j = 0; j < 3; j++) {
            const double id = i == j ? 1.0 : 0.0;
            E[4 * i + j] = id + A * W[i][j] + B * W2[i][j];
            t += (id + B * W[i][j] + C * W2[i][j]) * rho[j];
        }
        E[4 * i + 3] = t;
    }
    E[15] = 1.0;
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++)
            out[4 * i + j] = E[4 * i] * T[j] + E[4 * i + 1] * T[4 + j] + E[4 * i + 2] * T[8 + j] + E[4 * i + 3] * T[12 + j];
}

/* One pose's normal equations H (6x6), g (6) at T (the observations as mba_linearize's with one free
 * camera and fixed points), the Huber cost sum rho(|e|) (jacobians.huber_rho) and the least depth. */
static int pose_system(int64_t O, const int64_t *cam, const int64_t *pt, const int64_t *fc, const int64_t *fp,
                       const double *T, const double *Xw, const double *uv_t, const double *U_t, const double *K,
                       double huber_k, double *s, double *depth, double H[36], double g[6], double *cost,
                       double *min_depth)
{
    double none[9];
    if (mba_linearize(O, 1, O, 1, 0, 0, cam, pt, fc, fp, T, Xw, uv_t, U_t, K, huber_k, 0, H, g, none, none, none, s,
                      depth))
        return -1;
    double c = 0.0, m = INFINITY;
    const int robust = isfinite(huber_k);
    for (int64_t o = 0; o < O; o++) {
        const double e = sqrt(s[o]);
        c += (!robust || e <= huber_k) ? 0.5 * s[o] : huber_k * e - 0.5 * huber_k * huber_k;
        if (depth[o] < m)
            m = depth[o];
    }
    *cost = c;
    *min_depth = m;
    return 0;
}

/* At most `iters` LM iterations of pose_only._lm on the pose T (4x4 row-major T_cw, updated in place)
 * against the O fixed world points Xw (O, 3) seen at uv_t (2, O) with whitening rows U_t (3, O)
 * (cam, pt, fc, fp as mba_linearize's: camera 0 free, points fixed), Huber threshold huber_k (inf:
 * plain least squares): damping lam D (D = the clipped diagonal of H), a step accepted when the cost
 * falls and every depth stays above min_depth, lam / 3 after an accepted step and x 10 after a
 * rejected or singular one (10 tries per iteration), stop on a relative decrease below 1e-10 or a
 * step below 1e-12. `series` and `small`: se3_exp_times's. s and depth: scratch of O doubles each.
 * Returns the iterations done, or -1 on an id out of range. */
int mba_pose_lm(int64_t O, const int64_t *cam, const int64_t *pt, const int64_t *fc, const int64_t *fp,
                const double *Xw, const double *uv_t, const double *U_t, const double *K, double huber_k, int64_t iters,
                double min_depth, const double *series, double small, double *T, double *s, double *depth)
{
    double H[36], g[6], cost, mind;
    if (pose_system(O, cam, pt, fc, fp, T, Xw, uv_t, U_t, K, huber_k, s, depth, H, g, &cost, &mind))
        return -1;
    double lam = 1e-5;
    for (int64_t it = 1; it <= iters; it++) {
        double D[6];
        for (int i = 0; i < 6; i++)
            D[i] = fmin(fmax(H[7 * i], 1e-6), 1e32);
        int accepted = 0;
        for (int attempt = 0; attempt < 10; attempt++) {
            double A[36], b[6], d[6];
            memcpy(A, H, sizeof A);
            for (int i = 0; i < 6; i++) {
                A[7 * i] = H[7 * i] + lam * D[i];
                b[i] = -g[i];
            }
            if (solve6(A, b, d)) {
                lam *= 10.0;
                continue;
            }
            double Tn[16], Hn[36], gn[6], cost_n, mind_n;
            se3_exp_times(d, series, small, T, Tn);
            if (pose_system(O, cam, pt, fc, fp, Tn, Xw, uv_t, U_t, K, huber_k, s, depth, Hn, gn, &cost_n, &mind_n))
                return -1;
            if (mind_n > min_depth && cost_n < cost) {
                memcpy(T, Tn, sizeof Tn);
                memcpy(H, Hn, sizeof Hn);
                memcpy(g, gn, sizeof gn);
                lam = fmax(lam / 3.0, 1e-12);
                const double rel = (cost - cost_n) / fmax(cost, 1e-300);
                cost = cost_n;
                const double dn = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + d[3] * d[3] + d[4] * d[4] + d[5] * d[5]);
                if (rel < 1e-10 || dn < 1e-12)
                    return it;
                accepted = 1;
                break;
            }
            lam *= 10.0;
        }
        if (!accepted)
            return it;
    }
    return iters;
}
