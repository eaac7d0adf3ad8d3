/* Compiled kernels of the planner's hot measurements (riskmap._kernels_c).
 *
 * The numpy code in riskmap/measurements.py is the reference: every kernel here repeats its
 * arithmetic operation for operation, in the same precision (float64 where numpy works in
 * float64, float32 where it casts to float32) and the same order, and this file is compiled with
 * -ffp-contract=off (no fused multiply-adds), so the results equal numpy's bit for bit except
 * for the last bits of log1p and of sums numpy blocks differently (<= 1e-15 relative).
 *
 * The AVX2 path (8 (sample point, agent mode) pairs per vector) is chosen at run time with
 * __builtin_cpu_supports("avx2"); it uses the same operations as the scalar path (no FMA), so
 * both paths give identical results. Inputs are read through the buffer protocol (no numpy
 * headers at build time); riskmap/_kernels.py checks dtypes, shapes and index ranges before the
 * call, and the kernels check the index ranges again (an out-of-range index raises ValueError).
 * The GIL is released while a kernel runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#include <immintrin.h>
#define RK_HAVE_AVX2 1
#else
#define RK_HAVE_AVX2 0
#endif

/* bumped whenever a kernel's arguments or results change; riskmap/_kernels.py refuses a build
 * whose version differs from the one it expects (a stale in-place build after a pull) */
#define KERNELS_VERSION 7

/* constants of riskmap/measurements.py (checked against it by riskmap/_kernels.py) */
#define PRUNE_Z 3.3
#define WEDGE_H_MAX 6.0f
#define WEDGE_SEG_Z2 25.0f
#define WEDGE_NH 241
#define WEDGE_NW 257
#define NV 8     /* octagon vertices */
#define BATCH 512 /* pairs integrated per batch (multiple of 8) */

/* ------------------------------------------------------------------------------------------ */
/* buffers                                                                                      */
/* ------------------------------------------------------------------------------------------ */
typedef struct {
    Py_buffer view;
    int held;
} rk_buf;

/* kind: 'd' float64, 'f' float32, 'q' int64, 'b' bool/uint8 */
static int rk_get(PyObject *obj, rk_buf *b, char kind, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    b->held = 0;
    if (PyObject_GetBuffer(obj, &b->view, flags) != 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous%s buffer is needed", name,
                     writable ? " writable" : "");
        return -1;
    }
    b->held = 1;
    const char *f = b->view.format ? b->view.format : "B";
    while (*f == '@' || *f == '=' || *f == '<') f++;
    Py_ssize_t want = kind == 'd' ? 8 : kind == 'f' ? 4 : kind == 'q' ? 8 : 1;
    int ok = b->view.itemsize == want;
    if (kind == 'd') ok = ok && *f == 'd';
    if (kind == 'f') ok = ok && *f == 'f';
    if (kind == 'q') ok = ok && (*f == 'q' || *f == 'l');
    if (kind == 'b') ok = ok && (*f == '?' || *f == 'B' || *f == 'b');
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "%s: wrong dtype (format '%s', itemsize %zd)", name,
                     b->view.format ? b->view.format : "?", b->view.itemsize);
        return -1;
    }
    return 0;
}

static void rk_release(rk_buf *bufs, int n) {
    for (int i = 0; i < n; i++)
        if (bufs[i].held) PyBuffer_Release(&bufs[i].view);
}

static Py_ssize_t rk_len(const rk_buf *b) { return b->view.len / b->view.itemsize; }

/* ------------------------------------------------------------------------------------------ */
/* Gaussian mass of an octagon (measurements._polygon_mass with V = 8, and _owen_t)              */
/* ------------------------------------------------------------------------------------------ */
typedef struct {
    /* whitening inputs of each pair: vertices relative to the mean (float32, as numpy casts
     * them), 1 / l11, 1 / l22 and l21 of the covariance's Cholesky factor */
    float rx[NV][BATCH], ry[NV][BATCH];
    float inv11[BATCH], inv22[BATCH], l21[BATCH];
    double weight[BATCH]; /* the mode's probability */
    int32_t triple[BATCH]; /* which triple of the batch the pair belongs to */
    double mass[BATCH];
    /* what the prune stage keeps of each pair for the octagon stage: the mode's mean and
     * covariance in the ego frame at the point, the relative heading, the agent half extents */
    double mx[BATCH], my[BATCH], cxx[BATCH], cxy[BATCH], cyy[BATCH];
    double c_rel[BATCH], s_rel[BATCH], ah0[BATCH], ah1[BATCH];
    int n;
} pair_batch;

/* T(h, t_end / h) of measurements._owen_t for one edge end: the table is float32, the bilinear
 * weights float64 (numpy promotes float32 - intp to float64) */
static inline double owen_one(const float *table, float h, float t) {
    float hi = h * (float)((WEDGE_NH - 1) / 6.0);
    long i0 = (long)hi;
    if (i0 > WEDGE_NH - 2) i0 = WEDGE_NH - 2;
    double fh = (double)hi - (double)i0;
    float w = t / (h + fabsf(t) + 1e-12f);
    float aw = fabsf(w) * (float)(WEDGE_NW - 1);
    long j0 = (long)aw;
    if (j0 > WEDGE_NW - 2) j0 = WEDGE_NW - 2;
    double fw = (double)aw - (double)j0;
    /* the cell's bilinear coefficients, as measurements._owen_t_cells computes them (float32) */
    const float *v0 = table + i0 * WEDGE_NW + j0, *v1 = v0 + WEDGE_NW;
    float c0 = v0[0], c1 = v0[1] - v0[0], c2 = v1[0] - v0[0], c3 = v1[1] - v1[0] - v0[1] + v0[0];
    double val = (double)c0 + fw * (double)c1 + fh * ((double)c2 + fw * (double)c3);
    return copysign(val, (double)w);
}

static double mass_scalar(const pair_batch *pb, int i, const float *table) {
    float z1[NV], z2[NV];
    float inv11 = pb->inv11[i], inv22 = pb->inv22[i], l21 = pb->l21[i];
    for (int v = 0; v < NV; v++) {
        z1[v] = pb->rx[v][i] * inv11;
        z2[v] = (pb->ry[v][i] - l21 * z1[v]) * inv22;
    }
    int inside = 1;
    double sum = 0.0;
    for (int e = 0; e < NV; e++) {
        int b = (e + 1) % NV;
        float cross = z1[e] * z2[b] - z2[e] * z1[b];
        inside &= cross >= 0.0f;
        float e1 = z1[b] - z1[e], e2 = z2[b] - z2[e];
        float length = sqrtf(e1 * e1 + e2 * e2);
        int real = length > 1e-6f;
        length = length > 1e-6f ? length : 1e-6f;
        float h = fabsf(cross) / length;
        float t_a = (z1[e] * e1 + z2[e] * e2) / length;
        float t_b = t_a + length;
        float da = z1[e] * z1[e] + z2[e] * z2[e], db = z1[b] * z1[b] + z2[b] * z2[b];
        float seg2 = (t_a <= 0.0f && t_b >= 0.0f) ? h * h : (da < db ? da : db);
        if (!(real && seg2 < WEDGE_SEG_Z2 && h < WEDGE_H_MAX)) continue;
        double sign = cross >= 0.0f ? 1.0 : -1.0;
        sum += sign * (owen_one(table, h, t_b) - owen_one(table, h, t_a));
    }
    double total = (inside ? 1.0 : 0.0) - sum;
    return total < 0.0 ? 0.0 : (total > 1.0 ? 1.0 : total);
}

#if RK_HAVE_AVX2
/* owen_one for 8 edges: results in two float64 vectors (lanes 0-3, 4-7) */
__attribute__((target("avx2"))) static inline void owen8(const float *table, __m256 h, __m256 t,
                                                         __m256d *lo, __m256d *hi_out) {
    const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    __m256 hi = _mm256_mul_ps(h, _mm256_set1_ps((float)((WEDGE_NH - 1) / 6.0)));
    __m256i i0 = _mm256_cvttps_epi32(hi);
    /* lanes that are not read (masked later) may hold anything: keep every index in range */
    i0 = _mm256_max_epi32(_mm256_min_epi32(i0, _mm256_set1_epi32(WEDGE_NH - 2)),
                          _mm256_setzero_si256());
    __m256 w = _mm256_div_ps(
        t, _mm256_add_ps(_mm256_add_ps(h, _mm256_and_ps(t, absmask)), _mm256_set1_ps(1e-12f)));
    __m256 aw = _mm256_mul_ps(_mm256_and_ps(w, absmask), _mm256_set1_ps((float)(WEDGE_NW - 1)));
    __m256i j0 = _mm256_cvttps_epi32(aw);
    j0 = _mm256_max_epi32(_mm256_min_epi32(j0, _mm256_set1_epi32(WEDGE_NW - 2)),
                          _mm256_setzero_si256());
    /* each lane reads its cell's corners v00 v01 (one row) and v10 v11 (the next) from the
     * 248 KB table (it stays in L2, unlike a table of coefficients) and forms the coefficients
     * with measurements._owen_t_cells' float32 operations */
    int32_t idx[8];
    _mm256_storeu_si256(
        (__m256i *)idx,
        _mm256_add_epi32(_mm256_mullo_epi32(i0, _mm256_set1_epi32(WEDGE_NW)), j0));
    const __m256d sign64 = _mm256_set1_pd(-0.0);
    for (int half = 0; half < 2; half++) {
        const int *ix = idx + 4 * half;
        const __m128 z = _mm_setzero_ps();
        __m128 a = _mm_loadh_pi(_mm_loadl_pi(z, (const __m64 *)(table + ix[0])),
                                (const __m64 *)(table + ix[1]));
        __m128 b = _mm_loadh_pi(_mm_loadl_pi(z, (const __m64 *)(table + ix[2])),
                                (const __m64 *)(table + ix[3]));
        __m128 c = _mm_loadh_pi(_mm_loadl_pi(z, (const __m64 *)(table + ix[0] + WEDGE_NW)),
                                (const __m64 *)(table + ix[1] + WEDGE_NW));
        __m128 d = _mm_loadh_pi(_mm_loadl_pi(z, (const __m64 *)(table + ix[2] + WEDGE_NW)),
                                (const __m64 *)(table + ix[3] + WEDGE_NW));
        __m128 v00 = _mm_shuffle_ps(a, b, _MM_SHUFFLE(2, 0, 2, 0));
        __m128 v01 = _mm_shuffle_ps(a, b, _MM_SHUFFLE(3, 1, 3, 1));
        __m128 v10 = _mm_shuffle_ps(c, d, _MM_SHUFFLE(2, 0, 2, 0));
        __m128 v11 = _mm_shuffle_ps(c, d, _MM_SHUFFLE(3, 1, 3, 1));
        __m128 r0 = v00, r1 = _mm_sub_ps(v01, v00), r2 = _mm_sub_ps(v10, v00);
        __m128 r3 = _mm_add_ps(_mm_sub_ps(_mm_sub_ps(v11, v10), v01), v00);
        __m128 hh = half ? _mm256_extractf128_ps(hi, 1) : _mm256_castps256_ps128(hi);
        __m128i ii = half ? _mm256_extracti128_si256(i0, 1) : _mm256_castsi256_si128(i0);
        __m128 aa = half ? _mm256_extractf128_ps(aw, 1) : _mm256_castps256_ps128(aw);
        __m128i jj = half ? _mm256_extracti128_si256(j0, 1) : _mm256_castsi256_si128(j0);
        __m128 ww = half ? _mm256_extractf128_ps(w, 1) : _mm256_castps256_ps128(w);
        __m256d fh = _mm256_sub_pd(_mm256_cvtps_pd(hh), _mm256_cvtepi32_pd(ii));
        __m256d fw = _mm256_sub_pd(_mm256_cvtps_pd(aa), _mm256_cvtepi32_pd(jj));
        __m256d d0 = _mm256_cvtps_pd(r0), d1 = _mm256_cvtps_pd(r1);
        __m256d d2 = _mm256_cvtps_pd(r2), d3 = _mm256_cvtps_pd(r3);
        __m256d val = _mm256_add_pd(
            _mm256_add_pd(d0, _mm256_mul_pd(fw, d1)),
            _mm256_mul_pd(fh, _mm256_add_pd(d2, _mm256_mul_pd(fw, d3))));
        __m256d wsign = _mm256_and_pd(_mm256_cvtps_pd(ww), sign64);
        val = _mm256_or_pd(_mm256_andnot_pd(sign64, val), wsign);
        if (half)
            *hi_out = val;
        else
            *lo = val;
    }
}

/* mass_scalar for the 8 pairs i .. i + 7 */
__attribute__((target("avx2"))) static void mass8_avx2(pair_batch *pb, int i,
                                                       const float *table) {
    const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
    const __m256 zero = _mm256_setzero_ps();
    const __m256 eps = _mm256_set1_ps(1e-6f);
    __m256 z1[NV], z2[NV];
    __m256 inv11 = _mm256_loadu_ps(pb->inv11 + i), inv22 = _mm256_loadu_ps(pb->inv22 + i);
    __m256 l21 = _mm256_loadu_ps(pb->l21 + i);
    for (int v = 0; v < NV; v++) {
        z1[v] = _mm256_mul_ps(_mm256_loadu_ps(pb->rx[v] + i), inv11);
        z2[v] = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(pb->ry[v] + i),
                                            _mm256_mul_ps(l21, z1[v])),
                              inv22);
    }
    __m256 inside = _mm256_castsi256_ps(_mm256_set1_epi32(-1));
    __m256d sum_lo = _mm256_setzero_pd(), sum_hi = _mm256_setzero_pd();
    for (int e = 0; e < NV; e++) {
        int b = (e + 1) % NV;
        __m256 cross = _mm256_sub_ps(_mm256_mul_ps(z1[e], z2[b]), _mm256_mul_ps(z2[e], z1[b]));
        __m256 nonneg = _mm256_cmp_ps(cross, zero, _CMP_GE_OQ);
        inside = _mm256_and_ps(inside, nonneg);
        __m256 e1 = _mm256_sub_ps(z1[b], z1[e]), e2 = _mm256_sub_ps(z2[b], z2[e]);
        __m256 length =
            _mm256_sqrt_ps(_mm256_add_ps(_mm256_mul_ps(e1, e1), _mm256_mul_ps(e2, e2)));
        __m256 real = _mm256_cmp_ps(length, eps, _CMP_GT_OQ);
        length = _mm256_blendv_ps(eps, length, real);
        __m256 h = _mm256_div_ps(_mm256_and_ps(cross, absmask), length);
        __m256 t_a = _mm256_div_ps(
            _mm256_add_ps(_mm256_mul_ps(z1[e], e1), _mm256_mul_ps(z2[e], e2)), length);
        __m256 t_b = _mm256_add_ps(t_a, length);
        __m256 da = _mm256_add_ps(_mm256_mul_ps(z1[e], z1[e]), _mm256_mul_ps(z2[e], z2[e]));
        __m256 db = _mm256_add_ps(_mm256_mul_ps(z1[b], z1[b]), _mm256_mul_ps(z2[b], z2[b]));
        __m256 dmin = _mm256_blendv_ps(db, da, _mm256_cmp_ps(da, db, _CMP_LT_OQ));
        __m256 straddle = _mm256_and_ps(_mm256_cmp_ps(t_a, zero, _CMP_LE_OQ),
                                        _mm256_cmp_ps(t_b, zero, _CMP_GE_OQ));
        __m256 seg2 = _mm256_blendv_ps(dmin, _mm256_mul_ps(h, h), straddle);
        __m256 near = _mm256_and_ps(
            real, _mm256_and_ps(_mm256_cmp_ps(seg2, _mm256_set1_ps(WEDGE_SEG_Z2), _CMP_LT_OQ),
                                _mm256_cmp_ps(h, _mm256_set1_ps(WEDGE_H_MAX), _CMP_LT_OQ)));
        if (_mm256_movemask_ps(near) == 0) continue;
        __m256d tb_lo, tb_hi, ta_lo, ta_hi;
        owen8(table, h, t_b, &tb_lo, &tb_hi);
        owen8(table, h, t_a, &ta_lo, &ta_hi);
        /* sign: +1 where cross >= 0, else -1 */
        __m256 sgn = _mm256_blendv_ps(_mm256_set1_ps(-1.0f), _mm256_set1_ps(1.0f), nonneg);
        __m256d s_lo = _mm256_cvtps_pd(_mm256_castps256_ps128(sgn));
        __m256d s_hi = _mm256_cvtps_pd(_mm256_extractf128_ps(sgn, 1));
        /* where a lane is not near, its Owen's T values may be anything finite or not: mask the
         * product, not only the sign (0 * inf = nan) */
        __m128 nm_lo = _mm256_castps256_ps128(near), nm_hi = _mm256_extractf128_ps(near, 1);
        __m256d m_lo = _mm256_castsi256_pd(_mm256_cvtepi32_epi64(_mm_castps_si128(nm_lo)));
        __m256d m_hi = _mm256_castsi256_pd(_mm256_cvtepi32_epi64(_mm_castps_si128(nm_hi)));
        __m256d b_lo = _mm256_and_pd(_mm256_mul_pd(s_lo, _mm256_sub_pd(tb_lo, ta_lo)), m_lo);
        __m256d b_hi = _mm256_and_pd(_mm256_mul_pd(s_hi, _mm256_sub_pd(tb_hi, ta_hi)), m_hi);
        sum_lo = _mm256_add_pd(sum_lo, b_lo);
        sum_hi = _mm256_add_pd(sum_hi, b_hi);
    }
    __m128 in_lo = _mm256_castps256_ps128(inside), in_hi = _mm256_extractf128_ps(inside, 1);
    __m256d one = _mm256_set1_pd(1.0);
    __m256d i_lo = _mm256_and_pd(one, _mm256_castsi256_pd(
                                          _mm256_cvtepi32_epi64(_mm_castps_si128(in_lo))));
    __m256d i_hi = _mm256_and_pd(one, _mm256_castsi256_pd(
                                          _mm256_cvtepi32_epi64(_mm_castps_si128(in_hi))));
    __m256d t_lo = _mm256_sub_pd(i_lo, sum_lo), t_hi = _mm256_sub_pd(i_hi, sum_hi);
    /* clip to [0, 1] (as np.clip: a NaN stays NaN) */
    __m256d zd = _mm256_setzero_pd();
    t_lo = _mm256_blendv_pd(t_lo, zd, _mm256_cmp_pd(t_lo, zd, _CMP_LT_OQ));
    t_hi = _mm256_blendv_pd(t_hi, zd, _mm256_cmp_pd(t_hi, zd, _CMP_LT_OQ));
    t_lo = _mm256_blendv_pd(t_lo, one, _mm256_cmp_pd(t_lo, one, _CMP_GT_OQ));
    t_hi = _mm256_blendv_pd(t_hi, one, _mm256_cmp_pd(t_hi, one, _CMP_GT_OQ));
    _mm256_storeu_pd(pb->mass + i, t_lo);
    _mm256_storeu_pd(pb->mass + i + 4, t_hi);
}
#endif

static int rk_use_avx2(void) {
#if RK_HAVE_AVX2
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2");
#else
    return 0;
#endif
}

static void batch_masses(pair_batch *pb, const float *table, int simd) {
    int n = pb->n, i = 0;
#if RK_HAVE_AVX2
    if (simd) {
        /* pad the last group with copies of the last pair (finite inputs, results ignored) */
        int padded = (n + 7) & ~7;
        for (int k = n; k < padded; k++) {
            for (int v = 0; v < NV; v++) {
                pb->rx[v][k] = pb->rx[v][n - 1];
                pb->ry[v][k] = pb->ry[v][n - 1];
            }
            pb->inv11[k] = pb->inv11[n - 1];
            pb->inv22[k] = pb->inv22[n - 1];
            pb->l21[k] = pb->l21[n - 1];
        }
        for (; i < padded; i += 8) mass8_avx2(pb, i, table);
        return;
    }
#endif
    (void)simd;
    for (; i < n; i++) pb->mass[i] = mass_scalar(pb, i, table);
}

/* ------------------------------------------------------------------------------------------ */
/* P_col: gate, prune, integrate, combine (measurements.collision_probability's block loop)     */
/* ------------------------------------------------------------------------------------------ */
typedef struct {
    const int64_t *rows;
    Py_ssize_t n_rows;
    const float *px, *py; /* (S * T,) sample positions, float32 */
    const int64_t *n_i, *t_i;
    const float *cx, *cy, *gate2; /* (K,) */
    Py_ssize_t K;
    /* (N, T, 10, MP) per (agent, step): mean x, y, covariance xx, yy, xy, heading cos, sin,
     * half extents, probability of each mode (MP: the modes padded to a multiple of 4) */
    const double *modes;
    const double *points; /* (3, S * T): x, y, heading of every sample point */
    Py_ssize_t st;
    const uint8_t *mode_ok; /* (N, MP) */
    const float *table;
    double *log_free; /* (S * T,) */
    double ego_a, ego_b;
    Py_ssize_t T, MP;
    int simd;
} pcol_args;

static const double EX[NV] = {1, 1, -1, -1, -1, -1, 1, 1};
static const double EY[NV] = {1, 1, 1, 1, -1, -1, -1, -1};
static const double SX[NV] = {1, 1, 1, -1, -1, -1, -1, 1};
static const double SY[NV] = {-1, 1, 1, 1, 1, -1, -1, -1};

typedef struct {
    int64_t g[BATCH];
    int n;
} triple_list;

/* the octagon (measurements._octagon) and the Cholesky factor (measurements._polygon_mass)
 * of kept pair i */
static inline void octagon_scalar(pair_batch *pb, int i, double ego_a, double ego_b) {
    double c_rel = pb->c_rel[i], s_rel = pb->s_rel[i], ah0 = pb->ah0[i], ah1 = pb->ah1[i];
    int q1 = c_rel > 0 && s_rel >= 0, q2 = c_rel <= 0 && s_rel > 0, q3 = c_rel < 0 && s_rel <= 0;
    double cr = q1 ? c_rel : q2 ? s_rel : q3 ? -c_rel : -s_rel;
    double sr = q1 ? s_rel : q2 ? -c_rel : q3 ? -s_rel : c_rel;
    int odd = q2 || !(q1 || q3);
    double p = odd ? ah1 : ah0, q = odd ? ah0 : ah1;
    double pc = p * cr, ps = p * sr, qc = q * cr, qs = q * sr;
    for (int v = 0; v < NV; v++) {
        double vx = ego_a * EX[v] + pc * SX[v] - qs * SY[v];
        double vy = ego_b * EY[v] + ps * SX[v] + qc * SY[v];
        pb->rx[v][i] = (float)(vx - pb->mx[i]);
        pb->ry[v][i] = (float)(vy - pb->my[i]);
    }
    double l11 = sqrt(pb->cxx[i]);
    double l21 = pb->cxy[i] / l11;
    double r = pb->cyy[i] - l21 * l21;
    double l22 = sqrt(r > 1e-12 || r != r ? r : 1e-12);
    pb->inv11[i] = (float)(1.0 / l11);
    pb->inv22[i] = (float)(1.0 / l22);
    pb->l21[i] = (float)l21;
}

#if RK_HAVE_AVX2
/* octagon_scalar for the kept pairs i .. i + 3 */
__attribute__((target("avx2"))) static void octagon4_avx2(pair_batch *pb, int i, double ego_a,
                                                          double ego_b) {
    const __m256d zero = _mm256_setzero_pd(), negz = _mm256_set1_pd(-0.0);
    __m256d c = _mm256_loadu_pd(pb->c_rel + i), s = _mm256_loadu_pd(pb->s_rel + i);
    __m256d ah0 = _mm256_loadu_pd(pb->ah0 + i), ah1 = _mm256_loadu_pd(pb->ah1 + i);
    __m256d q1 = _mm256_and_pd(_mm256_cmp_pd(c, zero, _CMP_GT_OQ), _mm256_cmp_pd(s, zero, _CMP_GE_OQ));
    __m256d q2 = _mm256_and_pd(_mm256_cmp_pd(c, zero, _CMP_LE_OQ), _mm256_cmp_pd(s, zero, _CMP_GT_OQ));
    __m256d q3 = _mm256_and_pd(_mm256_cmp_pd(c, zero, _CMP_LT_OQ), _mm256_cmp_pd(s, zero, _CMP_LE_OQ));
    __m256d nc = _mm256_xor_pd(c, negz), ns = _mm256_xor_pd(s, negz); /* -c, -s exactly */
    /* the quadrants are disjoint: blend from the default case up */
    __m256d cr = _mm256_blendv_pd(_mm256_blendv_pd(_mm256_blendv_pd(ns, nc, q3), s, q2), c, q1);
    __m256d sr = _mm256_blendv_pd(_mm256_blendv_pd(_mm256_blendv_pd(c, ns, q3), nc, q2), s, q1);
    __m256d odd = _mm256_or_pd(q2, _mm256_andnot_pd(_mm256_or_pd(q1, q3),
                                                    _mm256_castsi256_pd(_mm256_set1_epi64x(-1))));
    __m256d p = _mm256_blendv_pd(ah0, ah1, odd), q = _mm256_blendv_pd(ah1, ah0, odd);
    __m256d pc = _mm256_mul_pd(p, cr), ps = _mm256_mul_pd(p, sr);
    __m256d qc = _mm256_mul_pd(q, cr), qs = _mm256_mul_pd(q, sr);
    __m256d mx = _mm256_loadu_pd(pb->mx + i), my = _mm256_loadu_pd(pb->my + i);
    for (int v = 0; v < NV; v++) {
        __m256d vx = _mm256_sub_pd(
            _mm256_add_pd(_mm256_set1_pd(ego_a * EX[v]), _mm256_mul_pd(pc, _mm256_set1_pd(SX[v]))),
            _mm256_mul_pd(qs, _mm256_set1_pd(SY[v])));
        __m256d vy = _mm256_add_pd(
            _mm256_add_pd(_mm256_set1_pd(ego_b * EY[v]), _mm256_mul_pd(ps, _mm256_set1_pd(SX[v]))),
            _mm256_mul_pd(qc, _mm256_set1_pd(SY[v])));
        _mm_storeu_ps(pb->rx[v] + i, _mm256_cvtpd_ps(_mm256_sub_pd(vx, mx)));
        _mm_storeu_ps(pb->ry[v] + i, _mm256_cvtpd_ps(_mm256_sub_pd(vy, my)));
    }
    __m256d l11 = _mm256_sqrt_pd(_mm256_loadu_pd(pb->cxx + i));
    __m256d l21 = _mm256_div_pd(_mm256_loadu_pd(pb->cxy + i), l11);
    __m256d r = _mm256_sub_pd(_mm256_loadu_pd(pb->cyy + i), _mm256_mul_pd(l21, l21));
    const __m256d eps = _mm256_set1_pd(1e-12);
    __m256d keep_r = _mm256_or_pd(_mm256_cmp_pd(r, eps, _CMP_GT_OQ), _mm256_cmp_pd(r, r, _CMP_UNORD_Q));
    __m256d l22 = _mm256_sqrt_pd(_mm256_blendv_pd(eps, r, keep_r));
    const __m256d one = _mm256_set1_pd(1.0);
    _mm_storeu_ps(pb->inv11 + i, _mm256_cvtpd_ps(_mm256_div_pd(one, l11)));
    _mm_storeu_ps(pb->inv22 + i, _mm256_cvtpd_ps(_mm256_div_pd(one, l22)));
    _mm_storeu_ps(pb->l21 + i, _mm256_cvtpd_ps(l21));
}
#endif

static void flush(pair_batch *pb, triple_list *tl, const pcol_args *a) {
    int i = 0;
#if RK_HAVE_AVX2
    if (a->simd)
        for (; i + 4 <= pb->n; i += 4) octagon4_avx2(pb, i, a->ego_a, a->ego_b);
#endif
    for (; i < pb->n; i++) octagon_scalar(pb, i, a->ego_a, a->ego_b);
    if (pb->n) batch_masses(pb, a->table, a->simd);
    double acc[BATCH];
    for (int j = 0; j < tl->n; j++) acc[j] = 0.0;
    for (int k = 0; k < pb->n; k++) acc[pb->triple[k]] += pb->mass[k] * pb->weight[k];
    for (int j = 0; j < tl->n; j++) {
        double p = acc[j];
        if (p != 0.0) { /* NaN included, as np.flatnonzero */
            const double cap = 1.0 - 1e-12;
            a->log_free[tl->g[j]] += log1p(-(p > cap ? cap : p));
        }
    }
    pb->n = 0;
    tl->n = 0;
}

/* append a kept pair's parameters (the prune stage's output) */
static inline void keep_pair(pair_batch *pb, int trip, double mx, double my, double cxx,
                             double cxy, double cyy, double c_rel, double s_rel, double ah0,
                             double ah1, double w) {
    int i = pb->n;
    pb->mx[i] = mx;
    pb->my[i] = my;
    pb->cxx[i] = cxx;
    pb->cxy[i] = cxy;
    pb->cyy[i] = cyy;
    pb->c_rel[i] = c_rel;
    pb->s_rel[i] = s_rel;
    pb->ah0[i] = ah0;
    pb->ah1[i] = ah1;
    pb->weight[i] = w;
    pb->triple[i] = trip;
    pb->n = i + 1;
}

/* the prune stage of one (sample point, agent mode) pair: frame change and the bounding-box
 * test (measurements._add_log_free, operation for operation); md: the (10, MP) rows of the
 * (agent, step), m the mode */
static inline void prune_scalar(pair_batch *pb, int trip, const double *md, Py_ssize_t MP,
                                Py_ssize_t m, double px, double py, double cos_psi,
                                double sin_psi, double ego_a, double ego_b) {
    double dx = md[m] - px, dy = md[MP + m] - py;
    double mx = cos_psi * dx + sin_psi * dy;
    double my = -sin_psi * dx + cos_psi * dy;
    double vxx = md[2 * MP + m], vyy = md[3 * MP + m], vxy = md[4 * MP + m];
    double cc = cos_psi * cos_psi, ss = sin_psi * sin_psi, cs = cos_psi * sin_psi;
    double cxx = cc * vxx + 2 * cs * vxy + ss * vyy;
    double cyy = ss * vxx - 2 * cs * vxy + cc * vyy;
    double cxy = (cc - ss) * vxy + cs * (vyy - vxx);
    double m5 = md[5 * MP + m], m6 = md[6 * MP + m];
    double c_rel = m5 * cos_psi + m6 * sin_psi;
    double s_rel = m6 * cos_psi - m5 * sin_psi;
    double ac = fabs(c_rel), as = fabs(s_rel);
    double ah0 = md[7 * MP + m], ah1 = md[8 * MP + m];
    double ext_x = ego_a + ah0 * ac + ah1 * as;
    double ext_y = ego_b + ah0 * as + ah1 * ac;
    if (fabs(mx) - ext_x < PRUNE_Z * sqrt(cxx) && fabs(my) - ext_y < PRUNE_Z * sqrt(cyy))
        keep_pair(pb, trip, mx, my, cxx, cxy, cyy, c_rel, s_rel, ah0, ah1, md[9 * MP + m]);
}

#if RK_HAVE_AVX2
/* prune_scalar for the modes m .. m + 3 (ok: their mode_ok flags) */
__attribute__((target("avx2"))) static inline void prune4_avx2(
    pair_batch *pb, int trip, const double *md, Py_ssize_t MP, Py_ssize_t m, const uint8_t *ok,
    double px, double py, double cos_psi, double sin_psi, double ego_a, double ego_b) {
    const __m256d absmask = _mm256_castsi256_pd(_mm256_set1_epi64x(0x7fffffffffffffffLL));
    __m256d cp = _mm256_set1_pd(cos_psi), sp = _mm256_set1_pd(sin_psi);
    __m256d nsp = _mm256_set1_pd(-sin_psi);
    __m256d cc = _mm256_set1_pd(cos_psi * cos_psi), ss = _mm256_set1_pd(sin_psi * sin_psi);
    double cs_ = cos_psi * sin_psi;
    __m256d cs = _mm256_set1_pd(cs_), cs2 = _mm256_set1_pd(2 * cs_);
    __m256d dx = _mm256_sub_pd(_mm256_loadu_pd(md + m), _mm256_set1_pd(px));
    __m256d dy = _mm256_sub_pd(_mm256_loadu_pd(md + MP + m), _mm256_set1_pd(py));
    __m256d mx = _mm256_add_pd(_mm256_mul_pd(cp, dx), _mm256_mul_pd(sp, dy));
    __m256d my = _mm256_add_pd(_mm256_mul_pd(nsp, dx), _mm256_mul_pd(cp, dy));
    __m256d vxx = _mm256_loadu_pd(md + 2 * MP + m), vyy = _mm256_loadu_pd(md + 3 * MP + m);
    __m256d vxy = _mm256_loadu_pd(md + 4 * MP + m);
    __m256d cxx = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(cc, vxx), _mm256_mul_pd(cs2, vxy)),
                                _mm256_mul_pd(ss, vyy));
    __m256d cyy = _mm256_add_pd(_mm256_sub_pd(_mm256_mul_pd(ss, vxx), _mm256_mul_pd(cs2, vxy)),
                                _mm256_mul_pd(cc, vyy));
    __m256d cxy = _mm256_add_pd(_mm256_mul_pd(_mm256_sub_pd(cc, ss), vxy),
                                _mm256_mul_pd(cs, _mm256_sub_pd(vyy, vxx)));
    __m256d m5 = _mm256_loadu_pd(md + 5 * MP + m), m6 = _mm256_loadu_pd(md + 6 * MP + m);
    __m256d c_rel = _mm256_add_pd(_mm256_mul_pd(m5, cp), _mm256_mul_pd(m6, sp));
    __m256d s_rel = _mm256_sub_pd(_mm256_mul_pd(m6, cp), _mm256_mul_pd(m5, sp));
    __m256d ac = _mm256_and_pd(c_rel, absmask), as = _mm256_and_pd(s_rel, absmask);
    __m256d ah0 = _mm256_loadu_pd(md + 7 * MP + m), ah1 = _mm256_loadu_pd(md + 8 * MP + m);
    __m256d ext_x = _mm256_add_pd(_mm256_add_pd(_mm256_set1_pd(ego_a), _mm256_mul_pd(ah0, ac)),
                                  _mm256_mul_pd(ah1, as));
    __m256d ext_y = _mm256_add_pd(_mm256_add_pd(_mm256_set1_pd(ego_b), _mm256_mul_pd(ah0, as)),
                                  _mm256_mul_pd(ah1, ac));
    const __m256d z = _mm256_set1_pd(PRUNE_Z);
    __m256d in_x = _mm256_cmp_pd(_mm256_sub_pd(_mm256_and_pd(mx, absmask), ext_x),
                                 _mm256_mul_pd(z, _mm256_sqrt_pd(cxx)), _CMP_LT_OQ);
    __m256d in_y = _mm256_cmp_pd(_mm256_sub_pd(_mm256_and_pd(my, absmask), ext_y),
                                 _mm256_mul_pd(z, _mm256_sqrt_pd(cyy)), _CMP_LT_OQ);
    int keep = _mm256_movemask_pd(_mm256_and_pd(in_x, in_y));
    keep &= (ok[m] ? 1 : 0) | (ok[m + 1] ? 2 : 0) | (ok[m + 2] ? 4 : 0) | (ok[m + 3] ? 8 : 0);
    if (!keep) return;
    double v[9][4];
    _mm256_storeu_pd(v[0], mx);
    _mm256_storeu_pd(v[1], my);
    _mm256_storeu_pd(v[2], cxx);
    _mm256_storeu_pd(v[3], cxy);
    _mm256_storeu_pd(v[4], cyy);
    _mm256_storeu_pd(v[5], c_rel);
    _mm256_storeu_pd(v[6], s_rel);
    _mm256_storeu_pd(v[7], ah0);
    _mm256_storeu_pd(v[8], ah1);
    for (int l = 0; l < 4; l++)
        if (keep & (1 << l))
            keep_pair(pb, trip, v[0][l], v[1][l], v[2][l], v[3][l], v[4][l], v[5][l], v[6][l],
                      v[7][l], v[8][l], md[9 * MP + m + l]);
}
#endif

static void pcol_run(const pcol_args *a, pair_batch *pb, triple_list *tl, double *trig,
                     uint8_t *have) {
    const Py_ssize_t T = a->T, MP = a->MP, st = a->st;
    pb->n = 0;
    tl->n = 0;
    for (Py_ssize_t r = 0; r < a->n_rows; r++) {
        int64_t s = a->rows[r];
        memset(have, 0, (size_t)T); /* cos / sin of the row's headings, once each, on demand */
        for (Py_ssize_t k = 0; k < a->K; k++) {
            int64_t t = a->t_i[k], n = a->n_i[k];
            Py_ssize_t g = (Py_ssize_t)(s * T + t);
            float gx = a->px[g] - a->cx[k], gy = a->py[g] - a->cy[k];
            if (!(gx * gx + gy * gy < a->gate2[k])) continue;
            int trip = tl->n;
            int before = pb->n;
            if (!have[t]) {
                trig[2 * t] = cos(a->points[2 * st + g]);
                trig[2 * t + 1] = sin(a->points[2 * st + g]);
                have[t] = 1;
            }
            double px = a->points[g], py = a->points[st + g];
            const double *md = a->modes + (n * T + t) * 10 * MP;
            const uint8_t *ok = a->mode_ok + n * MP;
#if RK_HAVE_AVX2
            if (a->simd) {
                for (Py_ssize_t m = 0; m < MP; m += 4)
                    prune4_avx2(pb, trip, md, MP, m, ok, px, py, trig[2 * t], trig[2 * t + 1],
                                a->ego_a, a->ego_b);
            } else
#endif
            {
                for (Py_ssize_t m = 0; m < MP; m++)
                    if (ok[m])
                        prune_scalar(pb, trip, md, MP, m, px, py, trig[2 * t], trig[2 * t + 1],
                                     a->ego_a, a->ego_b);
            }
            if (pb->n > before) {
                tl->g[trip] = g;
                tl->n = trip + 1;
            }
            if (pb->n > BATCH - MP || tl->n == BATCH) flush(pb, tl, a);
        }
    }
    flush(pb, tl, a);
}

static PyObject *collision_log_free(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[13];
    double ego_a, ego_b;
    Py_ssize_t T, MP;
    int simd;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOOOddnnp", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &o[6], &o[7], &o[8], &o[9], &o[10], &o[11], &o[12], &ego_a, &ego_b, &T,
                          &MP, &simd))
        return NULL;
    static const char kinds[13] = {'q', 'f', 'f', 'q', 'q', 'f', 'f', 'f', 'd', 'd', 'b', 'f', 'd'};
    static const char *names[13] = {"rows", "px",     "py",      "n_i",   "t_i",
                                    "cx",   "cy",     "gate2",   "modes", "points",
                                    "mode_ok", "table", "log_free"};
    rk_buf b[13];
    memset(b, 0, sizeof(b));
    for (int i = 0; i < 13; i++)
        if (rk_get(o[i], &b[i], kinds[i], i == 12, names[i]) != 0) {
            rk_release(b, 13);
            return NULL;
        }
    pcol_args a;
    a.rows = b[0].view.buf;
    a.n_rows = rk_len(&b[0]);
    a.px = b[1].view.buf;
    a.py = b[2].view.buf;
    a.n_i = b[3].view.buf;
    a.t_i = b[4].view.buf;
    a.cx = b[5].view.buf;
    a.cy = b[6].view.buf;
    a.gate2 = b[7].view.buf;
    a.K = rk_len(&b[3]);
    a.modes = b[8].view.buf;
    a.points = b[9].view.buf;
    a.st = rk_len(&b[9]) / 3;
    a.mode_ok = b[10].view.buf;
    a.table = b[11].view.buf;
    a.log_free = b[12].view.buf;
    a.ego_a = ego_a;
    a.ego_b = ego_b;
    a.T = T;
    a.MP = MP;
    a.simd = simd && rk_use_avx2();
    const char *bad = NULL;
    Py_ssize_t n_agents = MP > 0 ? rk_len(&b[10]) / MP : 0;
    if (T <= 0 || MP <= 0 || MP % 4 || MP > BATCH / 2)
        bad = "T must be positive and MP a positive multiple of 4 (<= 256)";
    else if (rk_len(&b[1]) != a.st || rk_len(&b[2]) != a.st || rk_len(&b[12]) != a.st ||
             rk_len(&b[9]) != 3 * a.st)
        bad = "px, py and log_free must have S * T entries (points (3, S * T))";
    else if (rk_len(&b[4]) != a.K || rk_len(&b[5]) != a.K || rk_len(&b[6]) != a.K ||
             rk_len(&b[7]) != a.K)
        bad = "n_i, t_i, cx, cy and gate2 must have the same length";
    else if (rk_len(&b[8]) != n_agents * T * 10 * MP || rk_len(&b[10]) != n_agents * MP)
        bad = "modes must be (N, T, 10, MP) and mode_ok (N, MP)";
    else if (rk_len(&b[11]) != WEDGE_NH * WEDGE_NW)
        bad = "table must be the (NH, NW) table of Owen's T (measurements.wedge_table)";
    for (Py_ssize_t r = 0; !bad && r < a.n_rows; r++)
        if (a.rows[r] < 0 || (a.rows[r] + 1) * T > a.st) bad = "a row index is out of range";
    for (Py_ssize_t k = 0; !bad && k < a.K; k++)
        if (a.n_i[k] < 0 || a.n_i[k] >= n_agents || a.t_i[k] < 0 || a.t_i[k] >= T)
            bad = "an (agent, step) index is out of range";
    if (bad) {
        rk_release(b, 13);
        PyErr_SetString(PyExc_ValueError, bad);
        return NULL;
    }
    pair_batch *pb = PyMem_RawMalloc(sizeof(pair_batch));
    triple_list *tl = PyMem_RawMalloc(sizeof(triple_list));
    double *trig = PyMem_RawMalloc(sizeof(double) * 2 * (size_t)T);
    uint8_t *have = PyMem_RawMalloc((size_t)T);
    if (!pb || !tl || !trig || !have) {
        PyMem_RawFree(pb);
        PyMem_RawFree(tl);
        PyMem_RawFree(trig);
        PyMem_RawFree(have);
        rk_release(b, 13);
        return PyErr_NoMemory();
    }
    Py_BEGIN_ALLOW_THREADS pcol_run(&a, pb, tl, trig, have);
    Py_END_ALLOW_THREADS PyMem_RawFree(pb);
    PyMem_RawFree(tl);
    PyMem_RawFree(trig);
    PyMem_RawFree(have);
    rk_release(b, 13);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------------------ */
/* d_ref: Newton projection onto another route line (ReferenceLine.refine / interpolate)        */
/* ------------------------------------------------------------------------------------------ */
typedef struct {
    const double *xy, *heading, *curvature; /* (P, 2), (P,), (P,) */
    Py_ssize_t n;
    double spacing, length;
} ref_line;

/* ReferenceLine.interpolate at one arc length: x, y, heading, curvature */
static inline void ref_interp(const ref_line *L, double s, double *x, double *y, double *h,
                              double *k) {
    double u = s / L->spacing;
    double fu = floor(u);
    Py_ssize_t top = L->n - 2;
    /* np.clip(np.floor(u).astype(int64), 0, n - 2); NaN casts to INT64_MIN, i.e. 0 */
    Py_ssize_t i0 = fu >= 0.0 ? (fu > (double)top ? top : (Py_ssize_t)fu) : 0;
    double f = u - (double)i0;
    f = f < 0.0 ? 0.0 : (f > 1.0 ? 1.0 : f);
    double x0 = L->xy[2 * i0], y0 = L->xy[2 * i0 + 1];
    *x = x0 + f * (L->xy[2 * i0 + 2] - x0);
    *y = y0 + f * (L->xy[2 * i0 + 3] - y0);
    *h = L->heading[i0] + f * (L->heading[i0 + 1] - L->heading[i0]);
    *k = L->curvature[i0] + f * (L->curvature[i0 + 1] - L->curvature[i0]);
    int before = s < 0.0, after = s > L->length;
    if (before || after) { /* straight extension beyond the ends */
        *h = before ? L->heading[0] : L->heading[L->n - 1];
        *k = 0.0;
        double ext = before ? s : s - L->length;
        double bx = before ? L->xy[0] : L->xy[2 * (L->n - 1)];
        double by = before ? L->xy[1] : L->xy[2 * (L->n - 1) + 1];
        *x = bx + ext * cos(*h);
        *y = by + ext * sin(*h);
    }
}

static inline double clip_nan(double v, double lo, double hi) {
    return v < lo ? lo : (v > hi ? hi : v); /* NaN stays NaN, as np.clip */
}

static inline double min_nan(double a, double b) { /* np.minimum: NaN wins */
    if (a != a) return a;
    if (b != b) return b;
    return a < b ? a : b;
}

/* ReferenceLine.refine(p, s_guess, iterations): the lateral offset d */
static inline double ref_offset(const ref_line *L, double px, double py, double s, int iters) {
    double x, y, h, k;
    for (int it = 0; it < iters; it++) {
        ref_interp(L, s, &x, &y, &h, &k);
        double dx = px - x, dy = py - y;
        double c = cos(h), sn = sin(h);
        double along = dx * c + dy * sn;
        double lat = -dx * sn + dy * c;
        s = s + along / clip_nan(1.0 - k * lat, 0.2, 5.0);
    }
    ref_interp(L, s, &x, &y, &h, &k);
    return -(px - x) * sin(h) + (py - y) * cos(h);
}

/* reference_distance's loop for one line q: best[s, t] = min(best, |d_q|) for the samples not
 * on line q (route_index != q), Newton-projected from s0_q + the distance travelled */
static PyObject *reference_distance_line(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[7];
    double spacing, s0_q;
    long long q;
    int iters;
    if (!PyArg_ParseTuple(args, "OOOOOOOddLi", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6],
                          &spacing, &s0_q, &q, &iters))
        return NULL;
    static const char kinds[7] = {'d', 'd', 'd', 'q', 'd', 'd', 'd'};
    static const char *names[7] = {"line_xy", "heading", "curvature", "route_index",
                                   "xy",      "s",       "best"};
    rk_buf b[7];
    memset(b, 0, sizeof(b));
    for (int i = 0; i < 7; i++)
        if (rk_get(o[i], &b[i], kinds[i], i == 6, names[i]) != 0) {
            rk_release(b, 7);
            return NULL;
        }
    ref_line L = {b[0].view.buf, b[1].view.buf, b[2].view.buf, rk_len(&b[1]), spacing, 0.0};
    L.length = (double)(L.n - 1) * spacing;
    const int64_t *route = b[3].view.buf;
    const double *xy = b[4].view.buf, *sa = b[5].view.buf;
    double *best = b[6].view.buf;
    Py_ssize_t S = rk_len(&b[3]);
    Py_ssize_t m = S > 0 ? rk_len(&b[5]) / S : 0; /* points per sample incl. t = 0 */
    const char *bad = NULL;
    if (L.n < 2 || rk_len(&b[0]) != 2 * L.n || rk_len(&b[2]) != L.n)
        bad = "the line needs >= 2 points: xy (P, 2), heading and curvature (P,)";
    else if (m < 2 || rk_len(&b[5]) != S * m || rk_len(&b[4]) != 2 * S * m ||
             rk_len(&b[6]) != S * (m - 1))
        bad = "xy (S, m, 2), s (S, m) and best (S, m - 1) do not match";
    if (bad) {
        rk_release(b, 7);
        PyErr_SetString(PyExc_ValueError, bad);
        return NULL;
    }
    Py_BEGIN_ALLOW_THREADS for (Py_ssize_t i = 0; i < S; i++) {
        if (route[i] == q) continue;
        const double *si = sa + i * m, *pi = xy + 2 * i * m;
        for (Py_ssize_t t = 1; t < m; t++) {
            double d = ref_offset(&L, pi[2 * t], pi[2 * t + 1], s0_q + (si[t] - si[0]), iters);
            double *out = best + i * (m - 1) + (t - 1);
            *out = min_nan(*out, fabs(d));
        }
    }
    Py_END_ALLOW_THREADS rk_release(b, 7);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------------------ */
/* d_sdf: circles of the ego footprint against padded obstacle polygons                         */
/* ------------------------------------------------------------------------------------------ */
/* geometry.polygon.signed_distance for one point and one padded polygon (V vertices) */
static double signed_distance_one(double px, double py, const double *poly, Py_ssize_t V) {
    double dmin = INFINITY;
    int crossings = 0, nan_seen = 0;
    for (Py_ssize_t v = 0; v < V; v++) {
        Py_ssize_t w = v + 1 == V ? 0 : v + 1;
        double ax = poly[2 * v], ay = poly[2 * v + 1], bx = poly[2 * w], by = poly[2 * w + 1];
        double abx = bx - ax, aby = by - ay;
        double apx = px - ax, apy = py - ay;
        double len2 = abx * abx + aby * aby;
        len2 = len2 > 1e-12 || len2 != len2 ? len2 : 1e-12;
        double f = clip_nan((apx * abx + apy * aby) / len2, 0.0, 1.0);
        double dx = apx - f * abx, dy = apy - f * aby;
        double d2 = dx * dx + dy * dy;
        if (d2 != d2) nan_seen = 1;
        else if (d2 < dmin) dmin = d2;
        int straddle = (ay > py) != (by > py);
        double x_cross = ax + (py - ay) * abx / (aby == 0 ? 1.0 : aby);
        crossings += straddle && x_cross > px;
    }
    double dist = sqrt(nan_seen ? NAN : dmin);
    return crossings % 2 == 1 ? -dist : dist;
}

/* obstacle_distance's loop: out[s, t] = min(out, distance of the footprint's circles to every
 * obstacle within reach) for the sample rows given (geometry.footprint / polygon, exactly) */
static PyObject *obstacle_distance_rows(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[11];
    Py_ssize_t T;
    double radius, d_max;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOndd", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &o[6], &o[7], &o[8], &o[9], &o[10], &T, &radius, &d_max))
        return NULL;
    static const char kinds[11] = {'q', 'f', 'f', 'd', 'd', 'f', 'd', 'd', 'd', 'd', 'd'};
    static const char *names[11] = {"rows",   "px",    "py",      "xy",     "yaw", "reach",
                                    "circle_reach", "centre", "polys", "offsets", "out"};
    rk_buf b[11];
    memset(b, 0, sizeof(b));
    for (int i = 0; i < 11; i++)
        if (rk_get(o[i], &b[i], kinds[i], i == 10, names[i]) != 0) {
            rk_release(b, 11);
            return NULL;
        }
    const int64_t *rows = b[0].view.buf;
    const float *px = b[1].view.buf, *py = b[2].view.buf, *reach = b[5].view.buf;
    const double *xy = b[3].view.buf, *yaw = b[4].view.buf, *creach = b[6].view.buf;
    const double *cen = b[7].view.buf, *polys = b[8].view.buf, *offs = b[9].view.buf;
    double *out = b[10].view.buf;
    Py_ssize_t R = rk_len(&b[0]), ST = rk_len(&b[4]), O = rk_len(&b[6]), n_c = rk_len(&b[9]);
    Py_ssize_t V = O > 0 ? rk_len(&b[8]) / (2 * O) : 0;
    const char *bad = NULL;
    if (T <= 0 || rk_len(&b[1]) != ST || rk_len(&b[2]) != ST || rk_len(&b[3]) != 2 * ST ||
        rk_len(&b[10]) != ST || ST % T != 0)
        bad = "px, py, yaw, out (S * T,) and xy (S * T, 2) do not match";
    else if (rk_len(&b[5]) != O || rk_len(&b[7]) != 2 * O || V < 1 ||
             rk_len(&b[8]) != 2 * O * V)
        bad = "reach, circle_reach (O,), centre (O, 2) and polys (O, V, 2) do not match";
    else if (n_c < 1)
        bad = "the footprint needs at least one circle";
    for (Py_ssize_t r = 0; !bad && r < R; r++)
        if (rows[r] < 0 || (rows[r] + 1) * T > ST) bad = "a row index is out of range";
    if (bad) {
        rk_release(b, 11);
        PyErr_SetString(PyExc_ValueError, bad);
        return NULL;
    }
    Py_BEGIN_ALLOW_THREADS for (Py_ssize_t r = 0; r < R; r++) {
        for (Py_ssize_t g = rows[r] * T; g < (rows[r] + 1) * T; g++) {
            double c = 0.0, sn = 0.0;
            int trig = 0;
            for (Py_ssize_t j = 0; j < O; j++) {
                float dx = px[g] - (float)cen[2 * j], dy = py[g] - (float)cen[2 * j + 1];
                if (!(dx * dx + dy * dy < reach[j])) continue;
                if (!trig) {
                    c = cos(yaw[g]);
                    sn = sin(yaw[g]);
                    trig = 1;
                }
                double sd = 0.0;
                for (Py_ssize_t n = 0; n < n_c; n++) {
                    double cx = xy[2 * g] + offs[n] * c, cy = xy[2 * g + 1] + offs[n] * sn;
                    double ex = cx - cen[2 * j], ey = cy - cen[2 * j + 1];
                    double v = ex * ex + ey * ey < creach[j]
                                   ? signed_distance_one(cx, cy, polys + 2 * j * V, V)
                                   : d_max + radius;
                    sd = n == 0 ? v : min_nan(sd, v);
                }
                out[g] = min_nan(out[g], sd - radius);
            }
        }
    }
    Py_END_ALLOW_THREADS rk_release(b, 11);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------------------ */
/* lattice: Frenet -> Cartesian states and the kinematic limits (lattice._cartesian and the rest  */
/* of sample_lattice after the profiles)                                                        */
/* ------------------------------------------------------------------------------------------ */
/* numpy's float remainder (npy_divmod): the result takes the divisor's sign */
static inline double np_remainder(double a, double b) {
    double mod = fmod(a, b);
    if (!b) return mod;
    if (mod) {
        if ((b < 0) != (mod < 0)) mod += b;
    } else {
        mod = copysign(0.0, b);
    }
    return mod;
}

static inline double max_nan(double a, double b) { /* np.maximum / np.max: NaN wins */
    if (a != a) return a;
    if (b != b) return b;
    return a > b ? a : b;
}

static PyObject *lattice_states(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[10];
    Py_ssize_t R, n_d, n_long, m;
    double yaw0, max_curv, max_accel, min_accel, max_lat, max_dev, dt;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOnnnnddddddd", &o[0], &o[1], &o[2], &o[3], &o[4],
                          &o[5], &o[6], &o[7], &o[8], &o[9], &R, &n_d, &n_long, &m, &yaw0,
                          &max_curv, &max_accel, &min_accel, &max_lat, &max_dev, &dt))
        return NULL;
    static const char *names[10] = {"ref_state", "lon_prof", "lat_prof", "xy",   "yaw",
                                    "v",         "a",        "curvature", "jerk", "excess"};
    rk_buf b[10];
    memset(b, 0, sizeof(b));
    for (int i = 0; i < 10; i++)
        if (rk_get(o[i], &b[i], 'd', i >= 3, names[i]) != 0) {
            rk_release(b, 10);
            return NULL;
        }
    Py_ssize_t cnt = R * n_d * n_long, L = R * n_long * m;
    const char *bad = NULL;
    if (R < 1 || n_d < 1 || n_long < 1 || m < 2 || m > 4096) bad = "bad lattice sizes";
    else if (rk_len(&b[0]) != 4 * L || rk_len(&b[1]) != 3 * L || rk_len(&b[2]) != 3 * n_d * L)
        bad = "ref_state (4, R, n_long, m), lon_prof (3, R, n_long, m) and lat_prof (3, R, n_d, "
              "n_long, m) do not match the sizes";
    else if (rk_len(&b[3]) != 2 * cnt * m || rk_len(&b[4]) != cnt * m || rk_len(&b[5]) != cnt * m ||
             rk_len(&b[6]) != cnt * m || rk_len(&b[7]) != cnt * m || rk_len(&b[8]) != cnt * m ||
             rk_len(&b[9]) != cnt)
        bad = "the outputs must be (count, m, 2), (count, m) and (count,)";
    if (bad) {
        rk_release(b, 10);
        PyErr_SetString(PyExc_ValueError, bad);
        return NULL;
    }
    const double *ref = b[0].view.buf, *lon = b[1].view.buf, *lat = b[2].view.buf;
    double *xy = b[3].view.buf, *yaw = b[4].view.buf, *vv = b[5].view.buf, *aa = b[6].view.buf;
    double *cv = b[7].view.buf, *jerk = b[8].view.buf, *excess = b[9].view.buf;
    const double *x_r = ref, *y_r = ref + L, *th = ref + 2 * L, *kr = ref + 3 * L;
    const double *s_d = lon + L, *s_dd = lon + 2 * L;
    const Py_ssize_t DL = n_d * L;
    const double *d = lat, *d_d = lat + DL, *d_dd = lat + 2 * DL;
    Py_BEGIN_ALLOW_THREADS
    double raw[4096], cos_th[4096], sin_th[4096];
    for (Py_ssize_t r = 0; r < R; r++)
        for (Py_ssize_t j = 0; j < n_long; j++) {
            Py_ssize_t q = (r * n_long + j) * m; /* the line's / longitudinal profile's rows */
            for (Py_ssize_t t = 0; t < m; t++) { /* shared by the n_d lateral profiles */
                cos_th[t] = cos(th[q + t]);
                sin_th[t] = sin(th[q + t]);
            }
            for (Py_ssize_t i = 0; i < n_d; i++) {
                Py_ssize_t smp = (r * n_d + i) * n_long + j; /* the sample */
                Py_ssize_t p = smp * m;                     /* its lateral rows */
                double *o_xy = xy + 2 * p, *o_yaw = yaw + p, *o_v = vv + p;
                double *o_a = aa + p, *o_k = cv + p, *o_j = jerk + p;
                Py_ssize_t last = 0;
                double worst = 0.0;
                int dir_ok = 1;
                for (Py_ssize_t t = 0; t < m; t++) {
                    double c = cos_th[t], sn = sin_th[t];
                    double dv = d[p + t], k = kr[q + t], sd = s_d[q + t];
                    o_xy[2 * t] = x_r[q + t] - dv * sn;
                    o_xy[2 * t + 1] = y_r[q + t] + dv * c;
                    double one = 1.0 - k * dv;
                    double vt = sd * one, vn = d_d[p + t];
                    double at = s_dd[q + t] * one - 2 * k * sd * vn;
                    double an = d_dd[p + t] + k * (sd * sd) * one;
                    double v = hypot(vt, vn);
                    int mv = v > 1e-3;
                    raw[t] = mv ? th[q + t] + atan2(vn, vt) : yaw0;
                    if (mv && t > last) last = t;
                    o_yaw[t] = raw[last];
                    double safe_v = mv ? v : 1.0;
                    o_v[t] = v;
                    o_a[t] = mv ? (vt * at + vn * an) / safe_v : at;
                    o_k[t] = mv ? (vt * an - vn * at) / pow(safe_v, 3.0) : 0.0;
                    if (t == 0) continue;
                    /* the largest relative excess over the limits (curvature where v > 1) */
                    double curv_abs = fabs(o_k[t]);
                    double e = v > 1.0 ? curv_abs / max_curv : 0.0;
                    e = max_nan(e, o_a[t] / max_accel);
                    e = max_nan(e, o_a[t] / min_accel);
                    e = max_nan(e, v * v * curv_abs / max_lat);
                    worst = t == 1 ? e : max_nan(worst, e);
                    /* no reversing, no heading off the line's by more than max_dev */
                    dir_ok = dir_ok && sd >= -0.2;
                    if (dir_ok && !(v < 0.01)) {
                        double dev = np_remainder(o_yaw[t] - th[q + t] + M_PI, 2.0 * M_PI) - M_PI;
                        dir_ok = fabs(dev) <= max_dev;
                    }
                }
                for (Py_ssize_t t = 1; t < m; t++) o_j[t] = (o_a[t] - o_a[t - 1]) / dt;
                o_j[0] = o_j[1];
                excess[smp] = dir_ok ? worst - 1.0 : INFINITY;
            }
        }
    Py_END_ALLOW_THREADS rk_release(b, 10);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------------------ */
/* module                                                                                      */
/* ------------------------------------------------------------------------------------------ */
static PyObject *cpu_features(PyObject *self, PyObject *noargs) {
    (void)self;
    (void)noargs;
#if RK_HAVE_AVX2
    __builtin_cpu_init();
    return Py_BuildValue("{s:O,s:O,s:O}", "compiled_avx2", Py_True, "avx2",
                         __builtin_cpu_supports("avx2") ? Py_True : Py_False, "fma",
                         __builtin_cpu_supports("fma") ? Py_True : Py_False);
#else
    return Py_BuildValue("{s:O,s:O,s:O}", "compiled_avx2", Py_False, "avx2", Py_False, "fma",
                         Py_False);
#endif
}

static PyMethodDef methods[] = {
    {"collision_log_free", collision_log_free, METH_VARARGS,
     "collision_log_free(rows, px, py, n_i, t_i, cx, cy, gate2, modes, points, mode_ok, "
     "table, log_free, ego_a, ego_b, T, MP, simd): add log(1 - P_agent) of every gated (sample, "
     "step, agent) triple of the given sample rows to log_free, in place."},
    {"reference_distance_line", reference_distance_line, METH_VARARGS,
     "reference_distance_line(line_xy, heading, curvature, route_index, xy, s, best, spacing, "
     "s0_q, q, iterations): best = min(best, |d|) on line q for the samples on other lines."},
    {"obstacle_distance_rows", obstacle_distance_rows, METH_VARARGS,
     "obstacle_distance_rows(rows, px, py, xy, yaw, reach, circle_reach, centre, polys, offsets, "
     "out, T, radius, d_max): out = min(out, footprint-to-obstacle distances) in place."},
    {"lattice_states", lattice_states, METH_VARARGS,
     "lattice_states(ref_state, lon_prof, lat_prof, xy, yaw, v, a, curvature, jerk, excess, R, "
     "n_d, n_long, m, yaw0, max_curv, max_accel, min_accel, max_lat, max_heading_dev, dt): "
     "the lattice's Cartesian states and limit excess, written into the outputs."},
    {"cpu_features", cpu_features, METH_NOARGS,
     "cpu_features() -> {'compiled_avx2', 'avx2', 'fma'}: what this build and this CPU offer."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_kernels_c",
    .m_doc = "Compiled kernels of riskmap.measurements (see riskmap/_kernels.py).",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__kernels_c(void) {
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddIntConstant(m, "VERSION", KERNELS_VERSION) != 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
