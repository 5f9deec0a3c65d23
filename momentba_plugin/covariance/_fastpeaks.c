/* Fused covariance kernel: response maps -> (sub-pixel peak, moment covariance, flags), float32.
 *
 * The compiled fast path of momentba_plugin.covariance (loaded by fastpath.py through ctypes; C99
 * with GNU extensions (attributes, vector types, atomics builtins) and POSIX threads; no Python.h,
 * no OpenMP). Each map is visited while it sits in L1:
 *   1. one pass for the max (first max wins), min and NaN over the valid cells;
 *   2. the 3x3 quadratic sub-pixel fit about the argmax (peak.py's formulas; BORDER_PEAK when the
 *      3x3 is cut by the edge or the mask, or holds a non-finite value: offset 0);
 *   3. one pass for the nine windowed moments M[a][b] = sum_y g_y dy^a sum_x E g_x dx^b, with
 *      E = exp(max(C/tau - cmax/tau, floor)) (0 outside valid) computed as the cells are read
 *      (moments.py's window_basis: g normalised to 1 at the cell nearest mu, d in full-res px);
 *   4. flags and the closed-form eigenvalue clamp of spectral.py, in double.
 * The torch code in moments.py / peak.py / spectral.py is the reference; tests compare the two.
 * mb_covariance splits the maps over a small persistent pool of threads (see "Threads" below).
 * Units: mu in map cells (x = column, y = row), Sigma / eigenvalues in full-resolution px^2.
 */
#ifndef MB_KERNEL_PASS /* ======== the library; the kernel instances are at the end ======== */
#define _POSIX_C_SOURCE 200809L
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

/* x86-64 with GCC >= 11: the kernel is compiled three times (AVX-512 with 512-bit vectors, AVX2 +
 * FMA, baseline SSE2), each with vectors of its registers' width (16, 8, 4 floats), and one is
 * picked when the library loads (__builtin_cpu_supports). The instances are this file's last part,
 * which the file includes once per instance (see "Kernel instances"); each instance's entry has the
 * target attribute, and its helpers are inlined into it. GCC's target_clones gave neither FMA nor
 * 512-bit vectors in its clones; one 16-float vector type for all instances made GCC 12 compare lane
 * by lane in the AVX2 one (8 us per map instead of 1.2). Other compilers and CPUs get one portable
 * build of 4-float vectors (mb_instance() = 0). */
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
#define MB_MAX_VL 16     /* the most float lanes of an instance's vectors */
#define AXIS_LEN (MB_MAX_SIDE + MB_MAX_VL) /* room for one axis of window factors, padded */

#define LOG2E 1.44269504088896341
#define EXP2_MIN -126.0f /* smallest argument of exp2_normal */

/* Max, min and NaN over a map's valid cells, and the first cell holding the max (scan_map) */
typedef struct { float max, min; int64_t idx; int nan; } map_stats;

/* version of mb_covariance's arguments and outputs, and of the instance functions (mb_instance,
 * mb_supports, mb_select): fastpath.py refuses a library built from another */
#define MB_ABI 3
int mb_abi(void) { return MB_ABI; }
int mb_max_side(void) { return MB_MAX_SIDE; }
int mb_param_count(void) { return P_COUNT; }

/* How window_moment_sums weighs a cell: E = 2^max(C scale + shift, floor) (0 outside valid), or
 * E = 1 on every valid cell (NaN / empty maps, as moments.py does after zeroing them). */
enum { E_EXP, E_EXP_MASKED, E_ONES, E_ONES_MASKED };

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
    float f[9];
    off[0] = off[1] = 0.0;
    if (ix <= 0 || ix >= W - 1 || iy <= 0 || iy >= H - 1)
        return 1;
    for (int k = 0; k < 9; k++) {
        int64_t cell = (int64_t)(iy + k / 3 - 1) * W + ix + k % 3 - 1;
        if (v && !v[cell])
            return 1;
        f[k] = c[cell];
        if (!isfinite(f[k])) /* each value: a float sum of nine values near 3e38 would overflow */
            return 1;
    }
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

/* the kernel's arguments: see mb_covariance */
#define MB_ARGS const float *C, const uint8_t *valid, int64_t n, int32_t H, int32_t W, int32_t mode, \
    const double *params, float *mu, float *peak, int32_t *peak_flags, float *Sigma, float *eig, float *raw, \
    float *mean_offset, int32_t *flags
#define MB_PASS C, valid, n, H, W, mode, params, mu, peak, peak_flags, Sigma, eig, raw, mean_offset, flags

/* ---- Kernel instances: this file's last part, once per instance ---- */
#define MB_KERNEL_PASS
#ifdef MB_DISPATCH
#define VL 16
#define MB_ISA avx512
#define MB_ENTRY_TARGET __attribute__((target("arch=x86-64-v4,prefer-vector-width=512")))
#include "_fastpeaks.c"
#undef VL
#undef MB_ISA
#undef MB_ENTRY_TARGET
#define VL 8
#define MB_ISA avx2
#define MB_ENTRY_TARGET __attribute__((target("arch=x86-64-v3")))
#include "_fastpeaks.c"
#undef VL
#undef MB_ISA
#undef MB_ENTRY_TARGET
#define VL 4
#define MB_ISA sse2
#define MB_ENTRY_TARGET
#include "_fastpeaks.c"
#undef VL
#undef MB_ISA
#undef MB_ENTRY_TARGET

typedef int (*covariance_fn)(MB_ARGS);
/* instance codes (mb_instance, mb_supports, mb_select): 3 AVX-512, 2 AVX2, 1 SSE2 */
static int cpu_runs(int code)
{
    __builtin_cpu_init();
    int avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") && __builtin_cpu_supports("bmi2");
    switch (code) {
    case 3:
        return avx2 && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
               __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl");
    case 2: return avx2;
    case 1: return 1; /* baseline x86-64 */
    default: return 0;
    }
}

static const covariance_fn instances[4] = {NULL, covariance_body_sse2, covariance_body_avx2, covariance_body_avx512};
static covariance_fn instance;
/* the widest instance this CPU runs, chosen when the library loads */
__attribute__((constructor)) static void choose_instance(void)
{
    for (int code = 3; code >= 1; code--)
        if (cpu_runs(code)) {
            instance = instances[code];
            return;
        }
}

/* which instance runs now (for the benchmark's header and fastpath.py) */
int mb_instance(void)
{
    for (int code = 3; code >= 1; code--)
        if (instance == instances[code]) return code;
    return 0;
}
/* 1 when this CPU runs instance `code`, else 0 */
int mb_supports(int code) { return cpu_runs(code); }
/* run instance `code` from the next mb_covariance call on (MOMENTBA_FASTPATH_ISA): 0, or -1 when
 * this CPU does not run it (nothing changes then). Not to be called during an mb_covariance call. */
int mb_select(int code)
{
    if (!cpu_runs(code)) return -1;
    instance = instances[code];
    return 0;
}
#else
#define VL 4
#define MB_ISA portable
#define MB_ENTRY_TARGET
#include "_fastpeaks.c"
#undef VL
#undef MB_ISA
#undef MB_ENTRY_TARGET
#define instance covariance_body_portable
/* one portable instance, code 0 */
int mb_instance(void) { return 0; }
int mb_supports(int code) { return code == 0; }
int mb_select(int code) { return code == 0 ? 0 : -1; }
#endif

/* ---- Threads ----
 * mb_covariance runs the maps in chunks of MB_CHUNK, taken in turn (an atomic counter) by the
 * calling thread and by up to threads - 1 helpers from a pool that lives as long as the process.
 * A helper that has finished a job spins for MB_SPIN_NS before it sleeps on a condition variable,
 * so back-to-back calls hand off without a wake-up. The caller does not wait for helpers to start:
 * it takes every chunk still left, so a helper that starts late (asleep, or its core busy with
 * another process or torch's OpenMP workers) only does less. One job at a time: a call that finds
 * the pool busy (a call from another thread) runs alone. A forked child starts with no helpers. */
#define MB_CHUNK 32        /* maps per chunk (about 25 us of work for 41x41 maps) */
#define MB_MAX_HELPERS 63
#define MB_SPIN_NS 100000  /* a helper's wait for the next job before it sleeps */
#define MB_WAIT_SPIN_NS 20000 /* the caller's wait for the helpers' last chunks before it sleeps */

typedef struct {
    const float *C;
    const uint8_t *valid;
    int64_t n;
    int32_t H, W, mode;
    const double *params;
    float *mu, *peak;
    int32_t *peak_flags;
    float *Sigma, *eig, *raw, *mean_offset;
    int32_t *flags;
} job_args;

static struct {
    pthread_mutex_t lock, busy; /* lock: the fields below; busy: held by the caller of a shared job */
    pthread_cond_t wake, done;  /* wake: a new job for the helpers; done: the last helper left the job */
    int helpers, sleeping;      /* helpers started, and asleep on wake */
    uint64_t generation;        /* bumped for each job (read while spinning: atomic) */
    int open, wanted, joined;   /* the job takes helpers; how many it wants; how many joined */
    int running;                /* helpers inside the job (atomic; changed under lock) */
    int caller_waits;           /* the caller sleeps on done */
    int64_t next;               /* first map of the next chunk (atomic) */
    int status;                 /* the chunks' return codes, ORed (atomic) */
    job_args job;
} pool = { .lock = PTHREAD_MUTEX_INITIALIZER, .busy = PTHREAD_MUTEX_INITIALIZER, .wake = PTHREAD_COND_INITIALIZER,
            .done = PTHREAD_COND_INITIALIZER };

MB_INLINE void cpu_relax(void)
{
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#endif
}

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return 1e9 * (double)t.tv_sec + (double)t.tv_nsec;
}

/* maps [a, b) of the job: every array offset to map a; the instance's return code */
static int run_range(const job_args *j, int64_t a, int64_t b)
{
    const int64_t cells = (int64_t)j->H * j->W;
#define MB_AT(p, per_map) ((p) ? (p) + a * (per_map) : NULL)
    return instance(j->C + a * cells, MB_AT(j->valid, cells), b - a, j->H, j->W, j->mode, j->params, MB_AT(j->mu, 2),
             MB_AT(j->peak, 1), MB_AT(j->peak_flags, 1), MB_AT(j->Sigma, 4), MB_AT(j->eig, 2), MB_AT(j->raw, 4),
             MB_AT(j->mean_offset, 2), MB_AT(j->flags, 1));
#undef MB_AT
}

static void run_chunks(const job_args *j)
{
    for (;;) {
        int64_t a = __atomic_fetch_add(&pool.next, MB_CHUNK, __ATOMIC_RELAXED);
        if (a >= j->n)
            return;
        int code = run_range(j, a, a + MB_CHUNK < j->n ? a + MB_CHUNK : j->n);
        if (code)
            __atomic_or_fetch(&pool.status, code, __ATOMIC_RELAXED);
    }
}

static void *helper_main(void *arg)
{
    uint64_t seen = (uint64_t)(uintptr_t)arg; /* the generation it was started in */
    for (;;) {
        double until = now_ns() + MB_SPIN_NS;
        for (unsigned polls = 1; __atomic_load_n(&pool.generation, __ATOMIC_ACQUIRE) == seen; polls++) {
            if (polls % 64 == 0 && now_ns() > until)
                break;
            cpu_relax();
        }
        pthread_mutex_lock(&pool.lock);
        while (__atomic_load_n(&pool.generation, __ATOMIC_RELAXED) == seen) {
            pool.sleeping++;
            pthread_cond_wait(&pool.wake, &pool.lock);
            pool.sleeping--;
        }
        seen = __atomic_load_n(&pool.generation, __ATOMIC_RELAXED);
        int join = pool.open && pool.joined < pool.wanted;
        job_args job = pool.job;
        if (join) {
            pool.joined++;
            __atomic_add_fetch(&pool.running, 1, __ATOMIC_RELAXED);
        }
        pthread_mutex_unlock(&pool.lock);
        if (join) {
            run_chunks(&job);
            pthread_mutex_lock(&pool.lock);
            if (__atomic_sub_fetch(&pool.running, 1, __ATOMIC_RELEASE) == 0 && pool.caller_waits)
                pthread_cond_signal(&pool.done);
            pthread_mutex_unlock(&pool.lock);
        }
    }
    return NULL;
}

/* a new helper (pool.lock held); 0 when the system refuses a thread */
static int start_helper(void)
{
    pthread_t t;
    pthread_attr_t attr;
    if (pthread_attr_init(&attr) != 0)
        return 0;
    pthread_attr_setdetachstate(&attr, PTHREAD_CREATE_DETACHED);
    uintptr_t generation = (uintptr_t)__atomic_load_n(&pool.generation, __ATOMIC_RELAXED);
    int ok = pthread_create(&t, &attr, helper_main, (void *)generation) == 0;
    pthread_attr_destroy(&attr);
    return ok;
}

/* fork: no job is half-way (prepare takes both locks); the child has none of the helpers */
static void before_fork(void)
{
    pthread_mutex_lock(&pool.busy);
    pthread_mutex_lock(&pool.lock);
}
static void after_fork_parent(void)
{
    pthread_mutex_unlock(&pool.lock);
    pthread_mutex_unlock(&pool.busy);
}
static void after_fork_child(void)
{
    pthread_mutex_unlock(&pool.lock);
    pthread_mutex_unlock(&pool.busy);
    pthread_cond_init(&pool.wake, NULL); /* no thread waits on them here */
    pthread_cond_init(&pool.done, NULL);
    pool.helpers = pool.sleeping = pool.running = pool.open = pool.caller_waits = 0;
}
__attribute__((constructor)) static void setup_pool(void)
{
    pthread_atfork(before_fork, after_fork_parent, after_fork_child);
}

/* The helpers started so far (for the tests). */
int mb_pool_helpers(void)
{
    pthread_mutex_lock(&pool.lock);
    int helpers = pool.helpers;
    pthread_mutex_unlock(&pool.lock);
    return helpers;
}

/* Maps [0, n) of C (n, H, W) float32 row-major, valid (n, H, W) bytes or NULL. mode: MB_LOCATE
 * and/or MB_MOMENTS. mu (n, 2): written with MB_LOCATE, read otherwise. With MB_LOCATE: peak (n),
 * peak_flags (n, BORDER_PEAK). With MB_MOMENTS: Sigma, raw (n, 4), eig, mean_offset (n, 2),
 * flags (n; FLAT NAN EMPTY UNDERFLOW CLAMPED_MAX). params: see the P_ enum. Outputs a mode does not
 * write may be NULL. threads: the most threads to use, the caller's included (see "Threads").
 * Returns 0; -1 when H or W is outside [1, MB_MAX_SIDE], -2 when out of memory. Thread-safe. */
int mb_covariance(MB_ARGS, int32_t threads)
{
    if (H > MB_MAX_SIDE || W > MB_MAX_SIDE || H < 1 || W < 1)
        return -1;
    job_args job = { C, valid, n, H, W, mode, params, mu, peak, peak_flags, Sigma, eig, raw, mean_offset, flags };
    int64_t helpers = threads - 1, spare_chunks = (n - 1) / MB_CHUNK; /* no helper without a chunk for it */
    helpers = helpers < spare_chunks ? helpers : spare_chunks;
    helpers = helpers < MB_MAX_HELPERS ? helpers : MB_MAX_HELPERS;
    if (helpers <= 0 || pthread_mutex_trylock(&pool.busy) != 0)
        return run_range(&job, 0, n);
    pthread_mutex_lock(&pool.lock);
    while (pool.helpers < helpers && start_helper())
        pool.helpers++;
    pool.job = job;
    __atomic_store_n(&pool.next, 0, __ATOMIC_RELAXED);
    __atomic_store_n(&pool.status, 0, __ATOMIC_RELAXED);
    pool.wanted = (int)helpers;
    pool.joined = 0;
    pool.open = 1;
    __atomic_add_fetch(&pool.generation, 1, __ATOMIC_RELEASE);
    if (pool.sleeping)
        pthread_cond_broadcast(&pool.wake);
    pthread_mutex_unlock(&pool.lock);
    run_chunks(&job);
    pthread_mutex_lock(&pool.lock);
    pool.open = 0; /* helpers that wake from here on stay out */
    pthread_mutex_unlock(&pool.lock);
    /* the helpers' last chunks: spin a little, then sleep, so that this core goes idle and the
     * scheduler can move a helper that lost its core (more runnable threads than cores) onto it */
    double until = now_ns() + MB_WAIT_SPIN_NS;
    for (unsigned polls = 1; __atomic_load_n(&pool.running, __ATOMIC_ACQUIRE); polls++) {
        if (polls % 64 == 0 && now_ns() > until) {
            pthread_mutex_lock(&pool.lock);
            pool.caller_waits = 1;
            while (__atomic_load_n(&pool.running, __ATOMIC_ACQUIRE))
                pthread_cond_wait(&pool.done, &pool.lock);
            pool.caller_waits = 0;
            pthread_mutex_unlock(&pool.lock);
            break;
        }
        cpu_relax();
    }
    int status = __atomic_load_n(&pool.status, __ATOMIC_RELAXED);
    pthread_mutex_unlock(&pool.busy);
    return status;
}

#else /* ======== MB_KERNEL_PASS: one instance of the kernel, vectors of VL floats ======== */

/* every name of this part gets the instance's suffix (MB_ISA), so that the part can be compiled
 * once per instance in one file (the same definitions each time: a macro may be redefined so) */
#define MB_CAT2(a, b) a##_##b
#define MB_CAT(a, b) MB_CAT2(a, b)
#define vfloat MB_CAT(vfloat, MB_ISA)
#define vint MB_CAT(vint, MB_ISA)
#define load_floats MB_CAT(load_floats, MB_ISA)
#define load_mask MB_CAT(load_mask, MB_ISA)
#define mask_at MB_CAT(mask_at, MB_ISA)
#define select_f MB_CAT(select_f, MB_ISA)
#define select_i MB_CAT(select_i, MB_ISA)
#define splat_f MB_CAT(splat_f, MB_ISA)
#define splat_i MB_CAT(splat_i, MB_ISA)
#define exp2_normal MB_CAT(exp2_normal, MB_ISA)
#define scan_lanes MB_CAT(scan_lanes, MB_ISA)
#define scan_vector MB_CAT(scan_vector, MB_ISA)
#define scan_map MB_CAT(scan_map, MB_ISA)
#define padded MB_CAT(padded, MB_ISA)
#define window_axis MB_CAT(window_axis, MB_ISA)
#define add_block_row MB_CAT(add_block_row, MB_ISA)
#define window_moment_sums MB_CAT(window_moment_sums, MB_ISA)
#define covariance_body MB_CAT(covariance_body, MB_ISA)

/* n rounded up to whole vectors (the window factors are zero-padded to it) */
MB_INLINE int padded(int n) { return (n + VL - 1) / VL * VL; }

/* Vectors of VL lanes (GCC / clang vector extensions), one register of the instance. The hot loops
 * are written with them rather than left to the auto-vectoriser, which vectorised the selects of the
 * scan in some inlined copies and not in others. Comparisons give -1 / 0 lanes (vint); two of them
 * combined with & or | make GCC 12 work lane by lane, so every select takes one comparison. */
typedef float vfloat __attribute__((vector_size(4 * VL)));
typedef int32_t vint __attribute__((vector_size(4 * VL)));

MB_INLINE vfloat load_floats(const float *p)
{
    vfloat x;
    memcpy(&x, p, sizeof x);
    return x;
}

/* VL mask words (-1 on valid cells, 0 elsewhere: see widen_mask) */
MB_INLINE vint load_mask(const int32_t *p)
{
    vint m;
    memcpy(&m, p, sizeof m);
    return m;
}

/* ok + i, or NULL for no mask */
MB_INLINE const int32_t *mask_at(const int32_t *ok, int64_t i) { return ok ? ok + i : NULL; }

MB_INLINE vfloat select_f(vint m, vfloat a, vfloat b) { return (vfloat)((m & (vint)a) | (~m & (vint)b)); }
MB_INLINE vint select_i(vint m, vint a, vint b) { return (m & a) | (~m & b); }
MB_INLINE vfloat splat_f(float x) { return (vfloat){ 0 } + x; }
MB_INLINE vint splat_i(int32_t x) { return (vint){ 0 } + x; }
/* 0, 1, ..., VL - 1 (a literal: GCC builds a vector filled in a loop one lane at a time) */
#undef LANE_INDEX /* (the previous instance's) */
#if VL == 16
#define LANE_INDEX ((vint){ 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15 })
#elif VL == 8
#define LANE_INDEX ((vint){ 0, 1, 2, 3, 4, 5, 6, 7 })
#else
#define LANE_INDEX ((vint){ 0, 1, 2, 3 })
#endif

/* 2^y in float32 for y in [-126, 128) (a normal result; callers clamp y into that range): y = n + f,
 * n = round(y), |f| <= 1/2, a degree-5 polynomial for 2^f (fitted for relative error on
 * [-1/2, 1/2]: 2.1e-7 with float32 FMA evaluation) times 2^n made in the exponent bits. n comes
 * from the 1.5 * 2^23 + 127 shifter: y + shifter holds n + 127 in its low mantissa bits, which
 * shifted by 23 are the biased exponent of 2^n. */
MB_INLINE vfloat exp2_normal(vfloat y)
{
    const float shifter = 12583039.0f; /* 1.5 * 2^23 + 127 */
    vfloat t = y + shifter;
    vfloat f = y - (t - shifter);
    vfloat p = f * 1.3276471e-3f + 9.6755419e-3f;
    p = p * f + 5.5507131e-2f;
    p = p * f + 2.4022120e-1f;
    p = p * f + 6.9314694e-1f;
    p = p * f + 1.0f;
    return p * (vfloat)((vint)t << 23);
}

/* Max (first max wins), min and NaN over the valid cells of one map of n cells (numpy's argmax: a
 * valid NaN wins, the first one). idx = 0 and max = -inf when every valid cell is -inf or none is
 * valid (as peak.argmax_2d gives). One pass over SCAN_WAYS independent sets of lanes; each lane
 * keeps its max, the first cell holding it (strict > : a later equal value never replaces it), its
 * min, and the sum of its cells. A NaN never wins a comparison, but it makes the sum NaN (so does
 * +inf meeting -inf, or an overflow to both: then an exact search decides). A masked-out cell
 * enters as -inf to the max, +inf to the min and 0 to the sum. */
#define SCAN_WAYS 4 /* lane sets: enough to hide the latency of compare-and-select */

typedef struct { vfloat hi, lo, sum; vint at; } scan_lanes;

/* the lanes updated with the VL cells c[0..VL) (masked: mask words ok), cell indices `at` */
MB_INLINE void scan_vector(scan_lanes *s, const float *c, const int32_t *ok_words, int masked, vint at)
{
    vfloat x = load_floats(c), x_hi = x, x_lo = x, x_sum = x;
    if (masked) {
        vint ok = load_mask(ok_words);
        x_hi = select_f(ok, x, splat_f(-INFINITY));
        x_lo = select_f(ok, x, splat_f(INFINITY));
        x_sum = select_f(ok, x, splat_f(0.0f));
    }
    vint up = x_hi > s->hi;
    s->hi = select_f(up, x_hi, s->hi);
    s->at = select_i(up, at, s->at);
    s->lo = select_f(x_lo < s->lo, x_lo, s->lo);
    s->sum += x_sum;
}

/* ok: the map's mask words (masked), else NULL */
MB_INLINE map_stats scan_map(const float *c, const int32_t *ok, int masked, int32_t n)
{
    scan_lanes w[SCAN_WAYS];
    for (int k = 0; k < SCAN_WAYS; k++)
        w[k] = (scan_lanes){ splat_f(-INFINITY), splat_f(INFINITY), splat_f(0.0f), splat_i(0) };
    int32_t i = 0;
    vint at = LANE_INDEX; /* cell indices of the lanes at i */
    for (; i + SCAN_WAYS * VL <= n; i += SCAN_WAYS * VL, at += SCAN_WAYS * VL)
        for (int k = 0; k < SCAN_WAYS; k++)
            scan_vector(&w[k], c + i + k * VL, mask_at(ok, i + k * VL), masked, at + k * VL);
    for (; i + VL <= n; i += VL, at += VL)
        scan_vector(&w[0], c + i, mask_at(ok, i), masked, at);
    if (i < n && n >= VL) /* the last n % VL cells: the map's last VL cells again (max, min, NaN and
                              first index do not mind a cell seen twice) */
        scan_vector(&w[1], c + n - VL, mask_at(ok, n - VL), masked, at - (VL - (n - i)));
    for (int j = 0; i < n && n < VL; i++, j++) { /* a map of fewer than VL cells, one by one */
        float x = c[i];
        int valid = !masked || ok[i];
        if (valid && x > w[0].hi[j]) {
            w[0].hi[j] = x;
            w[0].at[j] = i;
        }
        w[0].lo[j] = valid && x < w[0].lo[j] ? x : w[0].lo[j];
        w[0].sum[j] += valid ? x : 0.0f;
    }
    for (int k = 1; k < SCAN_WAYS; k++) { /* merged lane by lane: the larger max, or the first of a tie */
        scan_lanes *a = &w[0], *b = &w[k];
        vint b_first = b->at < a->at; /* (no masks combined with & or |: GCC 12 then goes lane by lane) */
        vfloat hi1 = select_f(b_first, b->hi, a->hi), hi2 = select_f(b_first, a->hi, b->hi);
        vint at1 = select_i(b_first, b->at, a->at), at2 = select_i(b_first, a->at, b->at);
        vint second = hi2 > hi1;
        a->hi = select_f(second, hi2, hi1);
        a->at = select_i(second, at2, at1);
        a->lo = select_f(b->lo < a->lo, b->lo, a->lo);
        a->sum += b->sum;
    }
    map_stats s = { -INFINITY, INFINITY, 0, 0 };
    int sum_nan = 0;
    for (int j = 0; j < VL; j++) {
        s.max = w[0].hi[j] > s.max ? w[0].hi[j] : s.max;
        s.min = w[0].lo[j] < s.min ? w[0].lo[j] : s.min;
        sum_nan |= w[0].sum[j] != w[0].sum[j];
    }
    if (sum_nan) { /* rare: the first valid NaN, if there is one, wins */
        for (i = 0; i < n && !((!masked || ok[i]) && c[i] != c[i]); i++)
            ;
        if (i < n) {
            s.nan = 1;
            s.idx = i;
            s.max = c[i];
            return s;
        }
    }
    if (s.max == -INFINITY) /* all valid cells -inf, or none valid */
        return s;
    int32_t first = n;
    for (int j = 0; j < VL; j++)
        first = w[0].hi[j] == s.max && w[0].at[j] < first ? w[0].at[j] : first;
    s.idx = first;
    s.max = c[first]; /* the first max's own value (-0 or +0 where they tie) */
    return s;
}

/* Window factors along one axis (moments.py's window_basis): g = exp((d_near^2 - d^2) inv2s2),
 * d = (i - m) cell, rows (g, g d, g d^2) into out[0..2][0..n), 0 from n to padded(n). g is 0 where
 * its exponent (base 2) is below EXP2_MIN, as float32's exp is below the normal range. */
MB_INLINE void window_axis(double m, int n, double cell, double inv2s2, float out[3][AXIS_LEN])
{
    double near = nearbyint(m); /* round half to even, as torch.round */
    near = near < 0.0 ? 0.0 : (near > n - 1 ? n - 1 : near);
    double dn = (near - m) * cell;
    float base = (float)(dn * dn * inv2s2 * LOG2E), k = (float)(inv2s2 * LOG2E);
    vfloat mf = splat_f((float)m), cf = splat_f((float)cell);
    for (int i0 = 0; i0 < padded(n); i0 += VL) {
        vfloat d = (__builtin_convertvector(LANE_INDEX + i0, vfloat) - mf) * cf, y = base - d * d * k;
        vint low = y < EXP2_MIN;
        vfloat g = select_f(low, splat_f(0.0f), exp2_normal(select_f(low, splat_f(EXP2_MIN), y)));
        vfloat gd = g * d, gdd = gd * d;
        memcpy(out[0] + i0, &g, sizeof g);
        memcpy(out[1] + i0, &gd, sizeof gd);
        memcpy(out[2] + i0, &gdd, sizeof gdd);
    }
    for (int i = n; i < padded(n); i++)
        out[0][i] = out[1][i] = out[2][i] = 0.0f;
}

/* col_a += g_a E for the VL cells cr[0..VL) of one block row (ok: their mask words) */
MB_INLINE void add_block_row(const float *cr, const int32_t *ok, int kind, float scale, float shift, float floor_,
                             float g0, float g1, float g2, vfloat col[3])
{
    vfloat e;
    if (kind == E_ONES || kind == E_ONES_MASKED) {
        e = splat_f(1.0f);
    } else {
        vfloat l = load_floats(cr) * scale + shift;
        e = exp2_normal(select_f(l < floor_, splat_f(floor_), l));
    }
    if (kind == E_EXP_MASKED || kind == E_ONES_MASKED)
        e = select_f(load_mask(ok), e, splat_f(0.0f));
    col[0] += g0 * e;
    col[1] += g1 * e;
    col[2] += g2 * e;
}

/* M[a][b] = sum_y gy[a][y] sum_x E[y][x] gx[b][x] for one map c (H, W) (E: see the enum above;
 * scale, shift and floor in log2 units: floor >= EXP2_MIN, and scale C + shift <= 0 on valid cells).
 * Blocks of VL columns: col_a[x] = sum_y gy[a][y] E[y][x0 + x], the exp computed as the block's
 * rows are read, then acc_ab += col_a gx_b. A block's lanes past W read the next row's cells (or,
 * past the map's end, a copy padded with pad_value, E = 1), which meet gx = 0.
 * gx: zero from W up to padded(W). kind is a constant at every call: each kind compiles apart. */
MB_INLINE void window_moment_sums(const float *c, const int32_t *ok, int H, int W, int kind, float scale, float shift,
                                  float floor_, float pad_value, float gx[3][AXIS_LEN], float gy[3][AXIS_LEN],
                                  double M[3][3])
{
    const int64_t n = (int64_t)H * W, tail_base = n - VL;
    float tail_c[2 * VL];
    int32_t tail_ok[2 * VL];
    for (int i = 0; i < 2 * VL; i++) { /* cells [n - VL, n), then padding */
        int64_t cell = tail_base + i;
        int inside = cell >= 0 && cell < n;
        tail_c[i] = inside ? c[cell] : pad_value;
        tail_ok[i] = inside && ok ? ok[cell] : 0; /* read with the masked kinds only */
    }
    vfloat acc[3][3] = { { { 0 } } };
    for (int x0 = 0; x0 < W; x0 += VL) {
        vfloat col[3] = { { 0 } };
        /* rows y < y_in read VL cells inside the map; the others read the padded tail copy */
        int64_t y_in = n - VL - x0 < 0 ? 0 : (n - VL - x0) / W + 1;
        y_in = y_in > H ? H : y_in;
        for (int y = 0; y < y_in; y++) {
            int64_t at = (int64_t)y * W + x0;
            add_block_row(c + at, mask_at(ok, at), kind, scale, shift, floor_, gy[0][y], gy[1][y], gy[2][y], col);
        }
        for (int y = (int)y_in; y < H; y++) {
            int64_t at = (int64_t)y * W + x0 - tail_base;
            add_block_row(tail_c + at, tail_ok + at, kind, scale, shift, floor_, gy[0][y], gy[1][y], gy[2][y], col);
        }
        for (int b = 0; b < 3; b++) {
            vfloat g = load_floats(gx[b] + x0);
            for (int a = 0; a < 3; a++)
                acc[a][b] += col[a] * g;
        }
    }
    for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) {
            double sum = 0.0;
            for (int j = 0; j < VL; j++)
                sum += acc[a][b][j];
            M[a][b] = sum;
        }
}

/* The kernel on maps [0, n): see mb_covariance (the entry of this instance). Returns 0, or -2 when
 * the mask words of a masked map find no memory. */
MB_ENTRY_TARGET static int covariance_body(MB_ARGS)
{
    const int64_t cells = (int64_t)H * W;
    const float scale = (float)(params[P_INV_TAU] * LOG2E), flat_span = (float)params[P_FLAT_SPAN];
    const float floor2 = fmaxf((float)(params[P_FLOOR] * LOG2E), EXP2_MIN);
    float gx[3][AXIS_LEN], gy[3][AXIS_LEN];
    int32_t *ok = NULL; /* the mask of the current masked map as words, -1 / 0 (the vectors load them) */
    for (int64_t k = 0; k < n; k++) {
        const float *c = C + k * cells;
        const uint8_t *v = valid ? valid + k * cells : NULL;
        if (v && all_valid(v, cells))
            v = NULL; /* most maps are not cut by the image border: the cheaper unmasked loops */
        if (v) {
            if (!ok && !(ok = malloc(sizeof(int32_t) * cells)))
                return -2;
            for (int64_t i = 0; i < cells; i++)
                ok[i] = -(int32_t)(v[i] != 0);
        }
        /* two inlined copies of the scan: the unmasked one compiles without the mask */
        map_stats s = v ? scan_map(c, ok, 1, (int32_t)cells) : scan_map(c, NULL, 0, (int32_t)cells);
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
        double M[3][3];
        window_axis(mu[2 * k], W, params[P_CELL], params[P_INV2S2], gx);
        window_axis(mu[2 * k + 1], H, params[P_CELL], params[P_INV2S2], gy);
        float shift = -s.max * scale;
        if (bad && v)
            window_moment_sums(c, ok, H, W, E_ONES_MASKED, 0.0f, 0.0f, 0.0f, 0.0f, gx, gy, M);
        else if (bad)
            window_moment_sums(c, NULL, H, W, E_ONES, 0.0f, 0.0f, 0.0f, 0.0f, gx, gy, M);
        else if (v)
            window_moment_sums(c, ok, H, W, E_EXP_MASKED, scale, shift, floor2, s.max, gx, gy, M);
        else
            window_moment_sums(c, NULL, H, W, E_EXP, scale, shift, floor2, s.max, gx, gy, M);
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
    free(ok);
    return 0;
}

#endif /* MB_KERNEL_PASS */
