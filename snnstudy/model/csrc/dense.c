/* Dense-path kernels of snnstudy.model (see native.py): the neuron time recurrences on
   time-major (N, T, M) memory, the fused neuron and the raw-input sum pool, the zero-skipping
   spike synapses (conv, linear) and the conv fused with its neuron. Samples (and chunks of
   neurons, or frames) run in parallel with OpenMP. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <omp.h>

#include "kernels.h"

/* 64-byte aligned scratch (a cache line, a zmm): the rows the vector loops read and write at
   multiples of 16 floats from it then never straddle two lines */
static inline void* snn_alloc(size_t bytes) { return aligned_alloc(64, (bytes + 63) / 64 * 64); }

/* Copies of rows into a large buffer that is read again only much later (the voltage a conv's
   neuron saves for backward) bypass the caches (non-temporal stores): no read of each fresh line
   before it is written, no eviction of what the next frames use. stream_fence() before other
   threads read them. Portable builds copy plainly. */
int snn_isa(void) { return SNN_ISA; }

#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#ifdef SNN_AVX512
static void stream_rows_avx512(float* restrict d, const float* restrict s,
                                                                   int64_t n) {
    int64_t i = 0;
    for (; i + 16 <= n; i += 16) _mm512_stream_ps(d + i, _mm512_loadu_ps(s + i));
    for (; i < n; ++i) d[i] = s[i];
}
#endif
static void stream_copy_f32(float* restrict d, const float* restrict s, int64_t n) {
#ifdef SNN_AVX512
    if (((uintptr_t)d & 63) == 0) { stream_rows_avx512(d, s, n); return; }
#endif
    if (((uintptr_t)d & 15) != 0) { memcpy(d, s, n * sizeof(float)); return; }
    int64_t i = 0;
    for (; i + 4 <= n; i += 4) _mm_stream_ps(d + i, _mm_loadu_ps(s + i));
    for (; i < n; ++i) d[i] = s[i];
}
static inline void stream_fence(void) { _mm_sfence(); }

/* ob[t][j] = acc[j][t] * scale for the full 16 x 16 tiles (the input pool's transposed write):
   16 rows of 16 steps widened to float, transposed in registers in 4 rounds of pairwise block
   swaps (round b exchanges bit b of the row and column indices), stored as 16 rows of 16
   outputs. Returns the steps and outputs covered (multiples of 16). */
#ifdef SNN_AVX512
static void pool_tiles_avx512(const uint16_t* restrict acc, int64_t J,
        int64_t steps, float* restrict ob, int64_t M, float scale, int64_t* t_done, int64_t* j_done) {
    __m512i lo[4], hi[4];
    for (int r = 0; r < 4; ++r) {
        const int bit = 1 << r;
        int32_t l[16], h[16];
        for (int p = 0; p < 16; ++p) {
            l[p] = (p & bit) ? 16 + p - bit : p;
            h[p] = (p & bit) ? 16 + p : p + bit;
        }
        lo[r] = _mm512_loadu_si512(l);
        hi[r] = _mm512_loadu_si512(h);
    }
    const __m512 sc = _mm512_set1_ps(scale);
    const int64_t T16 = steps / 16 * 16, J16 = J / 16 * 16;
    for (int64_t t0 = 0; t0 < T16; t0 += 16)
        for (int64_t j0 = 0; j0 < J16; j0 += 16) {
            __m512 r[16];
            for (int i = 0; i < 16; ++i)
                r[i] = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_cvtepu16_epi32(
                    _mm256_loadu_si256((const __m256i*)(acc + (j0 + i) * steps + t0)))), sc);
            for (int lev = 0; lev < 4; ++lev) {
                const int bit = 1 << lev;
                for (int i = 0; i < 16; ++i) {
                    if (i & bit) continue;
                    const __m512 a = r[i], b = r[i + bit];
                    r[i] = _mm512_permutex2var_ps(a, lo[lev], b);
                    r[i + bit] = _mm512_permutex2var_ps(a, hi[lev], b);
                }
            }
            for (int i = 0; i < 16; ++i) _mm512_storeu_ps(ob + (t0 + i) * M + j0, r[i]);
        }
    *t_done = T16;
    *j_done = J16;
}
#endif
/* the tiles where the CPU has AVX-512 (*t_done, *j_done: what they covered; untouched: nothing) */
static void pool_tiles_f32(const uint16_t* acc, int64_t J, int64_t steps, float* ob, int64_t M, float scale,
                           int64_t* t_done, int64_t* j_done) {
#ifdef SNN_AVX512
    pool_tiles_avx512(acc, J, steps, ob, M, scale, t_done, j_done);
#else
    (void)acc; (void)J; (void)steps; (void)ob; (void)M; (void)scale; (void)t_done; (void)j_done;
#endif
}
#else
static void stream_copy_f32(float* restrict d, const float* restrict s, int64_t n) {
    memcpy(d, s, n * sizeof(float));
}
static inline void stream_fence(void) {}
static void pool_tiles_f32(const uint16_t* acc, int64_t J, int64_t steps, float* ob, int64_t M, float scale,
                           int64_t* t_done, int64_t* j_done) {
    (void)acc; (void)J; (void)steps; (void)ob; (void)M; (void)scale; (void)t_done; (void)j_done;
}
#endif
/* double outputs have no vector tiles: the scalar loop writes them all */
static void pool_tiles_f64(const uint16_t* acc, int64_t J, int64_t steps, double* ob, int64_t M, double scale,
                           int64_t* t_done, int64_t* j_done) {
    (void)acc; (void)J; (void)steps; (void)ob; (void)M; (void)scale; (void)t_done; (void)j_done;
}
static void stream_copy_f64(double* restrict d, const double* restrict s, int64_t n) {
    memcpy(d, s, n * sizeof(double));
}

/* ---- dense-path recurrences, time-major (N, T, M) ------------------------------------- */
#define DEFINE_FLOAT_KERNELS(T_, SUF)                                                          \
void float_voltage_fwd_##SUF(const T_* u, T_* v, T_* s, int64_t n, int64_t steps, int64_t m, \
                             double a, double theta, int delay, int64_t nthreads) {            \
    _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        T_* state = (T_*)calloc(m, sizeof(T_));                                                \
        const T_ aa = (T_)a, th = (T_)theta;                                                    \
        const T_* ub = u + b * steps * m; T_* vb = v + b * steps * m; T_* sb = s + b * steps * m; \
        if (delay) memset(sb, 0, m * sizeof(T_));                                               \
        for (int64_t t = 0; t < steps; ++t) {                                                  \
            const T_* ut = ub + t * m; T_* vt = vb + t * m;                                     \
            T_* st = delay ? (t + 1 < steps ? sb + (t + 1) * m : NULL) : sb + t * m;            \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                T_ x = aa * state[i] + ut[i];                                                  \
                vt[i] = x;                                                                     \
                int fire = x >= th;                                                            \
                state[i] = fire ? (T_)0 : x;                                                   \
                if (st) st[i] = (T_)fire;                                                      \
            }                                                                                  \
        }                                                                                      \
        free(state);                                                                           \
    }                                                                                          \
}                                                                                              \
/* g_u[t] = a g_u[t+1] + sur(v[t]) g_s[t(+1)], sur = c exp(-|v - theta| / tau) */              \
void float_voltage_bwd_##SUF(const T_* v, const T_* gs, T_* gu, int64_t n, int64_t steps,      \
                             int64_t m, double a, double theta, double tau, double c, int delay, \
                             int64_t nthreads) {                                               \
    _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        T_* acc = (T_*)calloc(m, sizeof(T_));                                                  \
        const T_ aa = (T_)a, th = (T_)theta, itau = (T_)(1.0 / tau), cc = (T_)c;                \
        const T_* vb = v + b * steps * m; const T_* gb = gs + b * steps * m; T_* ob = gu + b * steps * m; \
        for (int64_t t = steps - 1; t >= 0; --t) {                                             \
            const T_* vt = vb + t * m; T_* ot = ob + t * m;                                     \
            const T_* gt = delay ? (t + 1 < steps ? gb + (t + 1) * m : NULL) : gb + t * m;      \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                T_ g = gt ? cc * (T_)exp(-(double)(fabs((double)(vt[i] - th)) * itau)) * gt[i] : (T_)0; \
                acc[i] = aa * acc[i] + g;                                                      \
                ot[i] = acc[i];                                                                \
            }                                                                                  \
        }                                                                                      \
        free(acc);                                                                             \
    }                                                                                          \
}                                                                                              \
/* y[t] = a y[t -/+ 1] + x[t]; forward (reverse = 0) or reverse scan; out may alias x */       \
void scan_##SUF(const T_* x, T_* y, int64_t n, int64_t steps, int64_t m, double a, int reverse, \
                 int64_t nthreads) {                                                           \
    _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        const T_ aa = (T_)a;                                                                   \
        const T_* xb = x + b * steps * m; T_* yb = y + b * steps * m;                          \
        for (int64_t k = 0; k < steps; ++k) {                                                  \
            int64_t t = reverse ? steps - 1 - k : k;                                           \
            const T_* xt = xb + t * m; T_* yt = yb + t * m;                                     \
            if (k == 0) { for (int64_t i = 0; i < m; ++i) yt[i] = xt[i]; continue; }           \
            const T_* yp = yb + (reverse ? t + 1 : t - 1) * m;                                  \
            for (int64_t i = 0; i < m; ++i) yt[i] = aa * yp[i] + xt[i];                        \
        }                                                                                      \
    }                                                                                          \
}                                                                                              \
/* exact current: U[t] = rstz(U[t-1] keep) + trunc(4096 z[t]); out = U / 4096 */               \
void exact_current_fwd_##SUF(const T_* z, T_* out, int64_t n, int64_t steps, int64_t m, int64_t keep, \
                             int64_t nthreads) {                                               \
    _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        int64_t* st = (int64_t*)calloc(m, sizeof(int64_t));                                    \
        const T_* zb = z + b * steps * m; T_* ob = out + b * steps * m;                        \
        for (int64_t t = 0; t < steps; ++t)                                                    \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                int64_t zi = (int64_t)(zb[t * m + i] * (T_)4096);                              \
                int64_t u = (st[i] * keep) / 4096 + zi;                                        \
                st[i] = u;                                                                     \
                ob[t * m + i] = (T_)u / (T_)4096;                                              \
            }                                                                                  \
        free(st);                                                                              \
    }                                                                                          \
}                                                                                              \
/* exact voltage with hard reset: V = rstz(Vs keep) + trunc(4096 u); spike iff V > theta */    \
void exact_voltage_fwd_##SUF(const T_* u, T_* v, T_* s, int64_t n, int64_t steps, int64_t m,   \
                             int64_t keep, int64_t theta, int delay, int64_t nthreads) {       \
    _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        int64_t* st = (int64_t*)calloc(m, sizeof(int64_t));                                    \
        const T_* ub = u + b * steps * m; T_* vb = v + b * steps * m; T_* sb = s + b * steps * m; \
        if (delay) memset(sb, 0, m * sizeof(T_));                                               \
        for (int64_t t = 0; t < steps; ++t) {                                                  \
            T_* sp = delay ? (t + 1 < steps ? sb + (t + 1) * m : NULL) : sb + t * m;            \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                int64_t x = (st[i] * keep) / 4096 + (int64_t)(ub[t * m + i] * (T_)4096);       \
                vb[t * m + i] = (T_)x / (T_)4096;                                              \
                int fire = x > theta;                                                          \
                st[i] = fire ? 0 : x;                                                          \
                if (sp) sp[i] = (T_)fire;                                                      \
            }                                                                                  \
        }                                                                                      \
        free(st);                                                                              \
    }                                                                                          \
}

DEFINE_FLOAT_KERNELS(float, f32)
DEFINE_FLOAT_KERNELS(double, f64)

/* ---- fused neuron (norm offset, voltage, threshold, reset, dropout scale, 1-step delay) ----
   Time-major (N, T, M); neuron i belongs to channel i / S. Work is split into jobs of
   (sample, chunk of FUSED_CHUNK neurons), so one sample still uses every thread. */
#define FUSED_CHUNK 512

/* exp(x) for x <= 0 in float, vectorizable (Cephes expf polynomial, ~1 ulp); 0 below -87.
   The clamp works on the bit pattern (for x <= 0 a larger magnitude is a larger unsigned
   pattern): integer selects vectorize where float compares do not. */
static inline float exp_neg_f32(float x) {
    union { float f; uint32_t u; } in, out;
    in.f = x;
    const uint32_t lim = 0xC2AE0000u;  /* -87.0f */
    const uint32_t big = in.u > lim ? 0xFFFFFFFFu : 0u;  /* also -inf and NaN */
    in.u = (in.u & ~big) | (lim & big);
    x = in.f;
    const float fn = (float)(int32_t)(x * 1.44269504088896341f - 0.5f);  /* round(), x <= 0 */
    float r = x - fn * 0.693359375f;
    r = r - fn * -2.12194440e-4f;
    const float z = r * r;
    float y = 1.9875691500e-4f;
    y = y * r + 1.3981999507e-3f;
    y = y * r + 8.3334519073e-3f;
    y = y * r + 4.1665795894e-2f;
    y = y * r + 1.6666665459e-1f;
    y = y * r + 5.0000001201e-1f;
    y = y * z + r + 1.0f;
    union { int32_t i; float f; } scale;
    scale.i = ((int32_t)fn + 127) << 23;
    out.f = y * scale.f;
    out.u &= ~big;
    return out.f;
}
static inline double exp_neg_f64(double x) { return exp(x); }
static inline float abs_f32(float x) { return fabsf(x); }
static inline double abs_f64(double x) { return fabs(x); }
static inline float trunc_f32(float x) { return truncf(x); }
static inline double trunc_f64(double x) { return trunc(x); }

/* One step of a chunk of neurons; separate (cloned) functions so the vector ISA of the CPU is
   used: OpenMP's outlined loop bodies do not inherit target_clones. */
#define DEFINE_FUSED_STEPS(T_, SUF)                                                            \
static void fwd_float_step_##SUF(const T_* ut, const T_* restrict of,              \
        const T_* restrict mk, T_* vt, T_* restrict st, T_* restrict fst, int64_t len,         \
        T_ aa, T_ th) {                                                                        \
    /* vt may be ut (in place): element i is read before it is written, no loop-carried deps */ \
    if (st) {                                                                                  \
        _Pragma("GCC ivdep")                                                                   \
        for (int64_t i = 0; i < len; ++i) {                                                    \
            const T_ x = aa * fst[i] + (ut[i] - of[i]);                                        \
            vt[i] = x; const int fire = x >= th;                                               \
            fst[i] = fire ? (T_)0 : x; st[i] = fire ? mk[i] : (T_)0;                           \
        }                                                                                      \
    } else {                                                                                   \
        _Pragma("GCC ivdep")                                                                   \
        for (int64_t i = 0; i < len; ++i) {                                                    \
            const T_ x = aa * fst[i] + (ut[i] - of[i]);                                        \
            vt[i] = x; fst[i] = x >= th ? (T_)0 : x;                                           \
        }                                                                                      \
    }                                                                                          \
}                                                                                              \
/* Exact mode in double arithmetic on integer values (states < 2^53, so every step is exact:      \
   trunc(ist keep / 4096) is the integer shift, truncf(4096 u) the float -> int conversion), which \
   vectorizes where int64 multiplies and int64 <-> float conversions (AVX-512DQ) may not exist.  \
   qcur: u is the raw synaptic input z and the current is lava's trunc(4096 z) / 4096 (a current \
   decay of 1: the exact current pass, fused here). */                                        \
static void fwd_exact_step_##SUF(const T_* ut, const T_* restrict of,              \
        const T_* restrict mk, T_* vt, T_* restrict st, double* restrict ist,                  \
        int64_t len, int64_t keep, int64_t ith, int qcur) {                                    \
    const double dk = (double)keep / 4096.0, dth = (double)ith;                                \
    _Pragma("GCC ivdep")                                                                       \
    for (int64_t i = 0; i < len; ++i) {                                                        \
        const T_ u = qcur ? trunc_##SUF(ut[i] * (T_)4096) / (T_)4096 : ut[i];                 \
        const double x = trunc(ist[i] * dk) + (double)trunc_##SUF((u - of[i]) * (T_)4096);    \
        vt[i] = (T_)x / (T_)4096;                                                              \
        const int fire = x > dth;                                                              \
        ist[i] = fire ? 0.0 : x;                                                               \
        if (st) st[i] = fire ? mk[i] : (T_)0;                                                  \
    }                                                                                          \
}                                                                                              \
/* ot may be vt (the gradient overwrites the saved voltage in place): element i is read and    \
   then written, never another element, hence ivdep */                                        \
static void bwd_step_##SUF(const T_* vt, const T_* restrict gt,                     \
        const T_* restrict mk, T_* restrict acc, T_* ot, T_* restrict cs, int64_t len,          \
        T_ aa, T_ th, T_ ntau) {                                                               \
    if (!gt) {                                                                                 \
        _Pragma("GCC ivdep")                                                                   \
        for (int64_t i = 0; i < len; ++i) { acc[i] = aa * acc[i]; ot[i] = acc[i]; cs[i] += acc[i]; } \
        return;                                                                                \
    }                                                                                          \
    _Pragma("GCC ivdep")                                                                       \
    for (int64_t i = 0; i < len; ++i) {                                                        \
        const T_ d = vt[i] - th;                                                               \
        const T_ sur = exp_neg_##SUF(abs_##SUF(d) * ntau);                                     \
        acc[i] = aa * acc[i] + sur * mk[i] * gt[i];                                            \
        ot[i] = acc[i]; cs[i] += acc[i];                                                       \
    }                                                                                          \
}

/* Chunks of neurons per job. With a fused k x k sum pool (stride k; rows and columns past the
   last whole window have no output, as in avg_pool2d) a chunk is made of whole groups of k rows
   (channel-first with H not divisible by k: of whole channel planes), so every pooled output
   belongs to exactly one chunk and a chunk's outputs are one contiguous run. */
static int64_t fused_chunk(int64_t pk, int64_t H, int64_t W, int64_t C, int cl) {
    if (!pk) return FUSED_CHUNK;
    const int64_t base = cl ? pk * W * C : (H % pk ? H * W : pk * W);
    return base >= FUSED_CHUNK ? base : (FUSED_CHUNK / base) * base;
}
/* lpool[i]: neuron i's pooled index relative to the chunk's first pooled output *p0, or -1 (no
   window); returns the chunk's number of pooled outputs */
static int64_t pool_map(int64_t i0, int64_t len, int64_t pk, int64_t H, int64_t W, int64_t C, int cl,
                        int32_t* lpool, int64_t* p0) {
    const int64_t Ho = H / pk, Wo = W / pk;
    int64_t first = -1, last = -1;
    for (int64_t i = 0; i < len; ++i) {
        const int64_t g = i0 + i;
        int64_t c, y, x;
        if (cl) { c = g % C; x = (g / C) % W; y = g / (C * W); }
        else { c = g / (H * W); y = (g / W) % H; x = g % W; }
        if (y / pk >= Ho || x / pk >= Wo) { lpool[i] = -1; continue; }
        const int64_t p = cl ? ((y / pk) * Wo + x / pk) * C + c : c * Ho * Wo + (y / pk) * Wo + x / pk;
        if (first < 0) first = p;
        if (p > last) last = p;
        lpool[i] = (int32_t)(p - first);
    }
    *p0 = first < 0 ? 0 : first;
    return first < 0 ? 0 : last - first + 1;
}

#define DEFINE_FUSED_KERNELS(T_, SUF)                                                           \
DEFINE_FUSED_STEPS(T_, SUF)                                                                    \
/* channels-last chunk of whole k-row groups: pacc[(g Wo + x / k) C + c] += tmp[((g k + dy) W    \
   + x) C + c], innermost over the contiguous channels so it vectorizes */                     \
static void pool_sum_cl_##SUF(const T_* restrict tmp, double* restrict pacc, int64_t len, \
        int64_t k, int64_t W, int64_t C) {                                                     \
    const int64_t Wo = W / k, groups = len / (k * W * C);                                      \
    for (int64_t g = 0; g < groups; ++g)                                                       \
        for (int64_t dy = 0; dy < k; ++dy)                                                     \
            for (int64_t x = 0; x < W; ++x) {                                                  \
                const T_* src = tmp + ((g * k + dy) * W + x) * C;                              \
                double* dst = pacc + (g * Wo + x / k) * C;                                     \
                for (int64_t c = 0; c < C; ++c) dst[c] += (double)src[c];                      \
            }                                                                                  \
}                                                                                              \
/* the reverse of pool_sum_cl: every neuron of whole k-row groups gets its window's gradient   \
   times pscale (rows past the last whole group: zero) */                                      \
static void pool_spread_cl_##SUF(const T_* restrict gp, T_* restrict tmp, int64_t len, \
        int64_t k, int64_t W, int64_t C, T_ pscale) {                                          \
    const int64_t Wo = W / k, groups = len / (k * W * C);                                      \
    for (int64_t g = 0; g < groups; ++g)                                                       \
        for (int64_t dy = 0; dy < k; ++dy)                                                     \
            for (int64_t x = 0; x < W; ++x) {                                                  \
                T_* dst = tmp + ((g * k + dy) * W + x) * C;                                    \
                const T_* src = gp + (g * Wo + x / k) * C;                                     \
                for (int64_t c = 0; c < C; ++c) dst[c] = src[c] * pscale;                      \
            }                                                                                  \
    for (int64_t i = groups * k * W * C; i < len; ++i) tmp[i] = (T_)0;                         \
}                                                                                              \
/* one step's (P, C) channels-last values to (C, P) channel-first (back = 0), or back (1); the   \
   destination is written in order (its source read with a stride: vector gathers) */         \
static void transpose_cl_##SUF(const T_* restrict src, T_* restrict dst, int64_t P, int64_t C, int back) { \
    if (back) for (int64_t p = 0; p < P; ++p) for (int64_t c = 0; c < C; ++c) dst[p * C + c] = src[c * P + p]; \
    else for (int64_t c = 0; c < C; ++c) for (int64_t p = 0; p < P; ++p) dst[c * P + p] = src[p * C + c]; \
}                                                                                              \
/* s: spikes (N, T, M), or with pk > 0 their k x k sums times pscale (N, T, M / k^2). Sums are   \
   accumulated in double, like avg_pool2d's, so they do not depend on the order. */            \
void neuron_fwd_##SUF(const T_* u, const T_* off, const T_* mask, T_* v, T_* s,                \
        int64_t n, int64_t steps, int64_t m, int64_t S, int64_t C, int exact, double a,          \
        double theta, int64_t keep, int64_t ith, int delay, int64_t pk, int64_t H, int64_t W,    \
        double pscale, int cl, int qcur, int ocf, int64_t nthreads) {                           \
    /* ocf (channels-last neurons, no pool): spikes written channel-first per step (what a      \
       following flatten reads as is); a job is then a whole sample */                         \
    const int64_t chunk = ocf ? m : fused_chunk(pk, H, W, C, cl), nchunk = (m + chunk - 1) / chunk; \
    const int64_t mp = pk ? (H / pk) * (W / pk) * C : m;                                       \
    _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                        \
    for (int64_t job = 0; job < n * nchunk; ++job) {                                           \
        const int64_t b = job / nchunk, i0 = (job % nchunk) * chunk;                           \
        const int64_t len = m - i0 < chunk ? m - i0 : chunk;                                   \
        int64_t lp = len;                                                                      \
        T_* fst = (T_*)snn_alloc(4 * chunk * sizeof(T_)); T_* of = fst + chunk; T_* mk = of + chunk; \
        T_* tmp = mk + chunk;                                                                  \
        double* ist = (double*)snn_alloc(chunk * sizeof(double));                                  \
        int32_t* lpool = pk ? (int32_t*)malloc(chunk * sizeof(int32_t)) : NULL;                \
        double* pacc = pk ? (double*)snn_alloc(chunk * sizeof(double)) : NULL;                    \
        int64_t p0 = i0;                                                                       \
        if (pk) lp = pool_map(i0, len, pk, H, W, C, cl, lpool, &p0);                           \
        for (int64_t i = 0; i < len; ++i) {                                                    \
            fst[i] = (T_)0; ist[i] = 0.0;                                                      \
            of[i] = off ? off[((i0 + i) / S) % C] : (T_)0;                                     \
            mk[i] = mask ? mask[b * m + i0 + i] : (T_)1;                                       \
        }                                                                                      \
        const T_* ub = u + b * steps * m + i0; T_* vb = v + b * steps * m + i0;                \
        T_* sb = s + b * steps * mp + p0;                                                      \
        if (delay) for (int64_t i = 0; i < lp; ++i) sb[i] = (T_)0;                             \
        for (int64_t t = 0; t < steps; ++t) {                                                  \
            T_* st = delay ? (t + 1 < steps ? sb + (t + 1) * mp : NULL) : sb + t * mp;         \
            T_* dst = pk || ocf ? (st ? tmp : NULL) : st;                                      \
            if (exact) fwd_exact_step_##SUF(ub + t * m, of, mk, vb + t * m, dst, ist, len, keep, ith, qcur); \
            else fwd_float_step_##SUF(ub + t * m, of, mk, vb + t * m, dst, fst, len, (T_)a, (T_)theta); \
            if (pk && st) {                                                                    \
                for (int64_t j = 0; j < lp; ++j) pacc[j] = 0.0;                                \
                if (cl && W % pk == 0) pool_sum_cl_##SUF(tmp, pacc, len, pk, W, C);            \
                else for (int64_t i = 0; i < len; ++i) if (lpool[i] >= 0) pacc[lpool[i]] += (double)tmp[i]; \
                if (pscale != 1.0) for (int64_t j = 0; j < lp; ++j) st[j] = (T_)pacc[j] * (T_)pscale; \
                else for (int64_t j = 0; j < lp; ++j) st[j] = (T_)pacc[j];                     \
            }                                                                                  \
            if (ocf && st) transpose_cl_##SUF(tmp, st, m / C, C, 0);                            \
        }                                                                                      \
        free(fst); free(ist); free(lpool); free(pacc);                                         \
    }                                                                                          \
}                                                                                              \
/* g[t] = a g[t+1] + sur(v[t]) mask gs[t (+1)]; sur = c exp(-|v - theta| / tau). With pk > 0,    \
   gs is the gradient of the pooled sums (N, T, M / k^2), spread over each window (times        \
   pscale). With norm, then g -= inside[c] * mean_c(g) (the batch mean's gradient). g may be v. */ \
void neuron_bwd_##SUF(const T_* v, const T_* gs, const T_* mask, T_* g, int64_t n,             \
        int64_t steps, int64_t m, int64_t S, int64_t C, double a, double theta, double tau,      \
        double c, int delay, int norm, const T_* inside, int64_t pk, int64_t H, int64_t W,       \
        double pscale, int cl, T_* sub_out, int gcf, int64_t nthreads) {                        \
    /* gcf: gs is channel-first per step (the layout neuron_fwd's ocf wrote) */                \
    const int64_t chunk = gcf ? m : fused_chunk(pk, H, W, C, cl), nchunk = (m + chunk - 1) / chunk; \
    const int64_t mp = pk ? (H / pk) * (W / pk) * C : m;                                       \
    double* sums = norm ? (double*)calloc(C * nthreads, sizeof(double)) : NULL;                \
    _Pragma("omp parallel num_threads(nthreads)")                                             \
    {                                                                                          \
        double* my = norm ? sums + C * omp_get_thread_num() : NULL;                            \
        _Pragma("omp for schedule(static)")                                                    \
        for (int64_t job = 0; job < n * nchunk; ++job) {                                       \
            const int64_t b = job / nchunk, i0 = (job % nchunk) * chunk;                       \
            const int64_t len = m - i0 < chunk ? m - i0 : chunk;                               \
            T_* acc = (T_*)snn_alloc(4 * chunk * sizeof(T_)); T_* mk = acc + chunk;               \
            T_* cs = mk + chunk; T_* tmp = cs + chunk;                                         \
            double* ctot = (double*)snn_alloc(chunk * sizeof(double));                            \
            int32_t* lpool = pk ? (int32_t*)malloc(chunk * sizeof(int32_t)) : NULL;            \
            int64_t p0 = i0;                                                                   \
            if (pk) pool_map(i0, len, pk, H, W, C, cl, lpool, &p0);                            \
            for (int64_t i = 0; i < len; ++i) {                                                \
                acc[i] = (T_)0; cs[i] = (T_)0; ctot[i] = 0.0;                                  \
                mk[i] = (mask ? mask[b * m + i0 + i] : (T_)1) * (T_)c;                         \
            }                                                                                  \
            const T_* vb = v + b * steps * m + i0; const T_* gb = gs + b * steps * mp + p0;    \
            T_* ob = g + b * steps * m + i0;                                                   \
            for (int64_t t = steps - 1; t >= 0; --t) {                                         \
                const T_* gt = delay ? (t + 1 < steps ? gb + (t + 1) * mp : NULL) : gb + t * mp; \
                if (pk && gt) {                                                                \
                    if (cl && W % pk == 0) pool_spread_cl_##SUF(gt, tmp, len, pk, W, C, (T_)pscale); \
                    else for (int64_t i = 0; i < len; ++i)                                     \
                        tmp[i] = lpool[i] < 0 ? (T_)0 : gt[lpool[i]] * (T_)pscale;             \
                    gt = tmp;                                                                  \
                } else if (gcf && gt) {                                                        \
                    transpose_cl_##SUF(gt, tmp, m / C, C, 1);                                   \
                    gt = tmp;                                                                  \
                }                                                                              \
                bwd_step_##SUF(vb + t * m, gt, mk, acc, ob + t * m, cs, len, (T_)a, (T_)theta,  \
                               (T_)(-1.0 / tau));                                              \
                if ((t & 15) == 0)  /* flush the per-neuron sums to double every 16 steps */    \
                    for (int64_t i = 0; i < len; ++i) { ctot[i] += (double)cs[i]; cs[i] = (T_)0; } \
            }                                                                                  \
            for (int64_t i = 0; i < len; ++i) ctot[i] += (double)cs[i];                        \
            if (norm) for (int64_t i = 0; i < len; ++i) my[((i0 + i) / S) % C] += ctot[i];     \
            free(acc); free(ctot); free(lpool);                                                \
        }                                                                                      \
    }                                                                                          \
    if (!norm) return;                                                                         \
    T_* sub = (T_*)malloc(C * sizeof(T_));                                                     \
    for (int64_t ch = 0; ch < C; ++ch) {                                                       \
        double tot = 0.0;                                                                      \
        for (int64_t q = 0; q < nthreads; ++q) tot += sums[q * C + ch];                        \
        sub[ch] = (T_)(tot / (double)(n * steps * (m / C))) * (inside ? inside[ch] : (T_)1);   \
    }                                                                                          \
    free(sums);                                                                                \
    if (sub_out) {  /* the caller subtracts it later, where it is cheaper than a pass over g */ \
        memcpy(sub_out, sub, C * sizeof(T_)); free(sub); return;                               \
    }                                                                                          \
    T_* subv = (T_*)malloc(m * sizeof(T_));  /* per neuron */                                  \
    for (int64_t i = 0; i < m; ++i) subv[i] = sub[(i / S) % C];                                \
    _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                        \
    for (int64_t r = 0; r < n * steps; ++r) {                                                  \
        T_* row = g + r * m;                                                                   \
        for (int64_t i = 0; i < m; ++i) row[i] -= subv[i];                                     \
    }                                                                                          \
    free(sub); free(subv);                                                                     \
}

DEFINE_FUSED_KERNELS(float, f32)
DEFINE_FUSED_KERNELS(double, f64)

/* One output row oy of sample b of the channels-last input pool, all channels: the k*k input
   rows of every output (time-last, `steps` bytes each) are summed into acc[j][steps] (j = ox*C
   + c, uint16: k*k*255 fits), then acc is written transposed, one contiguous run of Wo*C outputs
   per step. Vector adds of 16/32 lanes (the clones); acc (Wo*C*steps*2 bytes) stays in cache. */
#define DEFINE_INPUT_POOL_ROW(T_, SUF)                                                         \
static void input_pool_row_##SUF(const uint8_t* restrict x, T_* restrict out,        \
        uint16_t* restrict acc, int64_t b, int64_t oy, int64_t C, int64_t H, int64_t W,         \
        int64_t steps, int64_t k, T_ scale) {                                                  \
    const int64_t Ho = H / k, Wo = W / k, J = Wo * C, M = C * Ho * Wo;                         \
    memset(acc, 0, J * steps * sizeof(uint16_t));                                              \
    for (int64_t c = 0; c < C; ++c)                                                            \
        for (int64_t dy = 0; dy < k; ++dy)                                                     \
            for (int64_t xi = 0; xi < Wo * k; ++xi) {                                          \
                const uint8_t* restrict row = x + (((b * C + c) * H + oy * k + dy) * W + xi) * steps; \
                uint16_t* restrict a = acc + (xi / k * C + c) * steps;                          \
                for (int64_t t = 0; t < steps; ++t) a[t] = (uint16_t)(a[t] + row[t]);          \
            }                                                                                  \
    T_* ob = out + b * steps * M + oy * J;                                                     \
    int64_t t16 = 0, j16 = 0;  /* the part written by the vector tiles */                      \
    pool_tiles_##SUF(acc, J, steps, ob, M, scale, &t16, &j16);                                 \
    for (int64_t t = 0; t < steps; ++t) {                                                      \
        T_* restrict o = ob + t * M;                                                           \
        for (int64_t j = t < t16 ? j16 : 0; j < J; ++j) o[j] = (T_)acc[j * steps + t] * scale; \
    }                                                                                          \
}
DEFINE_INPUT_POOL_ROW(float, f32)
DEFINE_INPUT_POOL_ROW(double, f64)

/* k x k sum pool of a raw time-last uint8 input x (N, C, H, W, T) straight into time-major
   (N, T, C, H/k, W/k) output times scale: the big input is read once, in its own layout. */
#define DEFINE_INPUT_POOL(T_, SUF)                                                             \
void input_pool_##SUF(const uint8_t* x, T_* out, int64_t n, int64_t C, int64_t H, int64_t W,   \
                      int64_t steps, int64_t k, double scale, int cl, int64_t nthreads) {        \
    const int64_t Ho = H / k, Wo = W / k, M = C * Ho * Wo;                                     \
    if (n * Ho * Wo * C * steps == 0) return;                                                 \
    if (cl && k * k * 255 <= 65535) {  /* channels-last (what the blocks use): vectorised rows */ \
        _Pragma("omp parallel num_threads(nthreads)")                                          \
        {                                                                                      \
            uint16_t* acc = (uint16_t*)malloc(Wo * C * steps * sizeof(uint16_t));               \
            _Pragma("omp for schedule(static)")                                                \
            for (int64_t job = 0; job < n * Ho; ++job)                                         \
                input_pool_row_##SUF(x, out, acc, job / Ho, job % Ho, C, H, W, steps, k, (T_)scale); \
            free(acc);                                                                         \
        }                                                                                      \
        return;                                                                                \
    }                                                                                          \
    _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                        \
    for (int64_t job = 0; job < n * C * Ho; ++job) {                                           \
        const int64_t b = job / (C * Ho), c = (job / Ho) % C, oy = job % Ho;                   \
        int32_t* acc = (int32_t*)calloc(Wo * steps, sizeof(int32_t));                          \
        for (int64_t ox = 0; ox < Wo; ++ox) {                                                  \
            int32_t* a = acc + ox * steps;                                                     \
            for (int64_t dy = 0; dy < k; ++dy)                                                 \
                for (int64_t dx = 0; dx < k; ++dx) {                                           \
                    const uint8_t* row = x + (((b * C + c) * H + oy * k + dy) * W + ox * k + dx) * steps; \
                    for (int64_t t = 0; t < steps; ++t) a[t] += row[t];                        \
                }                                                                              \
        }                                                                                      \
        /* channel-first (N, T, C, Ho, Wo) or channels-last (N, T, Ho, Wo, C) */               \
        T_* ob = out + b * steps * M + (cl ? oy * Wo * C + c : (c * Ho + oy) * Wo);            \
        const int64_t sx = cl ? C : 1;                                                         \
        for (int64_t t = 0; t < steps; ++t) {                                                  \
            T_* o = ob + t * M;                                                                \
            if (scale != 1.0) for (int64_t ox = 0; ox < Wo; ++ox) o[ox * sx] = (T_)acc[ox * steps + t] * (T_)scale; \
            else for (int64_t ox = 0; ox < Wo; ++ox) o[ox * sx] = (T_)acc[ox * steps + t];     \
        }                                                                                      \
        free(acc);                                                                             \
    }                                                                                          \
}
DEFINE_INPUT_POOL(float, f32)
DEFINE_INPUT_POOL(double, f64)

/* ---- spike synapses: conv / linear that skip zero inputs ---------------------------------
   After the first spiking layer a synapse's input is mostly zeros (spike rates of a few %), so
   the forward and the weight gradient loop over the non-zero inputs only: each adds its value
   times one run of weights (forward) or of output gradients (weight gradient). Any input
   values work (not only 0/1); only the order of the float additions differs from a dense conv.
   Frames (N*T) are independent; x per frame is (C, H, W) or channels-last (H, W, C), the
   output (and its gradient) per frame is channels-last (Ho, Wo, O). Conv weights are passed
   as wt[C][k][k][O] with kx reversed (wt[c][ky][k-1-kx][o] = w[o][c][ky][kx]), so the taps of
   one input row land on one contiguous run of outputs. */
#define SPIKE_OCHUNK 128

/* GCC vector types (any ISA: zmm in the avx512f clone, 2 ymm in avx2, xmm otherwise); plain
   loops here were unrolled-and-jammed into scalar code. aligned(...) allows unaligned access. */
typedef float vec_f32 __attribute__((vector_size(64), aligned(4)));
typedef double vec_f64 __attribute__((vector_size(64), aligned(8)));
#define VLEN_f32 16
#define VLEN_f64 8
#define SPIKE_FBLOCK 64

#define DEFINE_SPIKE_SYNAPSE(T_, SUF)                                                          \
static inline void spike_unpack_##SUF(const uint8_t* restrict q, T_* restrict x, int64_t len) { \
    for (int64_t i = 0; i < len; ++i) x[i] = (T_)q[i];                                         \
}                                                                                              \
/* the non-zero entries of xf (branch-free: spikes are too random to predict) */               \
static inline int64_t spike_gather_##SUF(const T_* restrict xf, int64_t len,                   \
        int32_t* restrict ids, T_* restrict vals) {                                           \
    int64_t nz = 0;                                                                            \
    for (int64_t i = 0; i < len; ++i) { ids[nz] = (int32_t)i; vals[nz] = xf[i]; nz += xf[i] != (T_)0; } \
    return nz;                                                                                 \
}                                                                                              \
static inline void spike_axpy_##SUF(T_* restrict d, const T_* restrict s, T_ v, int64_t len) { \
    int64_t i = 0;                                                                             \
    const vec_##SUF vv = v + (vec_##SUF){0};                                                   \
    for (; i + VLEN_##SUF <= len; i += VLEN_##SUF)                                             \
        *(vec_##SUF*)(d + i) += vv * *(const vec_##SUF*)(s + i);                               \
    for (; i < len; ++i) d[i] += v * s[i];                                                     \
}                                                                                              \
/* the linear's output chunk [o0, o0 + SPIKE_OCHUNK) of a frame with nz inputs, kept in vector \
   registers: y = sum_j v_j wt[id_j][o0 ..] */                                                 \
static void spike_linear_chunk_##SUF(const int32_t* restrict ids, const T_* restrict vals, \
        int64_t nz, const T_* restrict wt, T_* restrict y, int64_t O) {                        \
    vec_##SUF acc[SPIKE_OCHUNK / VLEN_##SUF];                                                  \
    _Pragma("GCC unroll 16")                                                                   \
    for (int q = 0; q < SPIKE_OCHUNK / VLEN_##SUF; ++q) acc[q] = (vec_##SUF){0};               \
    for (int64_t j = 0; j < nz; ++j) {                                                         \
        const T_* s = wt + (int64_t)ids[j] * O;                                                \
        const vec_##SUF vv = vals[j] + (vec_##SUF){0};                                         \
        _Pragma("GCC unroll 16")                                                               \
        for (int q = 0; q < SPIKE_OCHUNK / VLEN_##SUF; ++q)                                    \
            acc[q] += vv * *(const vec_##SUF*)(s + q * VLEN_##SUF);                            \
    }                                                                                          \
    _Pragma("GCC unroll 16")                                                                   \
    for (int q = 0; q < SPIKE_OCHUNK / VLEN_##SUF; ++q) *(vec_##SUF*)(y + q * VLEN_##SUF) = acc[q]; \
}                                                                                              \
/* a frame block's rows for one output chunk of oc: forward (wgrad = 0) or weight gradient */  \
static void spike_linear_block_##SUF(const int32_t* ids, const T_* vals,            \
        const int64_t* nzs, int64_t nf, int64_t C, const T_* src, T_* dst, int64_t O, int64_t o0, \
        int64_t oc, int wgrad) {                                                               \
    for (int64_t f = 0; f < nf; ++f) {                                                         \
        const int32_t* id = ids + f * C; const T_* va = vals + f * C;                          \
        if (wgrad) {                                                                           \
            const T_* gf = src + f * O + o0;                                                   \
            for (int64_t j = 0; j < nzs[f]; ++j) spike_axpy_##SUF(dst + (int64_t)id[j] * O + o0, gf, va[j], oc); \
        } else if (oc == SPIKE_OCHUNK) {                                                       \
            spike_linear_chunk_##SUF(id, va, nzs[f], src + o0, dst + f * O + o0, O);            \
        } else {                                                                               \
            T_* yf = dst + f * O + o0;                                                         \
            for (int64_t o = 0; o < oc; ++o) yf[o] = (T_)0;                                    \
            for (int64_t j = 0; j < nzs[f]; ++j) spike_axpy_##SUF(yf, src + (int64_t)id[j] * O + o0, va[j], oc); \
        }                                                                                      \
    }                                                                                          \
}                                                                                              \
/* Conv frames run on a zero-padded copy of the output (gradient) frame, (Ho + 2(k-1)) x         \
   (Wo + 2(k-1)) x O: every spike's taps are then k runs of k*O values at fixed offsets, with   \
   no bounds tests. A spike at (c, iy, ix) and tap row ky meets padded row iy + pad - ky + k-1,  \
   columns ix + pad ... ix + pad + k-1. The non-zero inputs are gathered channel by channel.   */ \
static inline int64_t spike_gather_ch_##SUF(const T_* restrict xf, int64_t C, int64_t HW, int cl, \
        int32_t* restrict pix, T_* restrict vals, int64_t* restrict cstart) {                  \
    int64_t nz = 0;                                                                            \
    for (int64_t c = 0; c < C; ++c) {                                                          \
        cstart[c] = nz;                                                                        \
        const T_* xc = cl ? xf + c : xf + c * HW;                                              \
        const int64_t step = cl ? C : 1;                                                       \
        for (int64_t i = 0; i < HW; ++i) {                                                     \
            const T_ v = xc[i * step];                                                         \
            pix[nz] = (int32_t)i; vals[nz] = v; nz += v != (T_)0;                              \
        }                                                                                      \
    }                                                                                          \
    cstart[C] = nz;                                                                            \
    return nz;                                                                                 \
}                                                                                              \
static void spike_channel_sums_##SUF(const T_* restrict yf, int64_t npos, int64_t O, \
        int qsum, double* restrict sum) {                                                      \
    for (int64_t p = 0; p < npos; ++p) {                                                       \
        const T_* r = yf + p * O;                                                              \
        if (qsum) for (int64_t o = 0; o < O; ++o) sum[o] += (double)((T_)(int64_t)(r[o] * (T_)4096) / (T_)4096); \
        else for (int64_t o = 0; o < O; ++o) sum[o] += (double)r[o];                          \
    }                                                                                          \
}                                                                                              \
/* the conv of one frame into the padded frame buffer yp (output at rows/cols + k-1), whose      \
   interior the caller zeroed (it zeroes each row once it has read it; the border only collects   \
   taps that fall outside the output and is never read, so it is never cleared) */              \
static void spike_conv_pad_frame_##SUF(const T_* restrict xf, const T_* restrict wt, \
        T_* restrict yp, int32_t* restrict pix, T_* restrict vals,                             \
        int64_t* restrict cstart, int64_t C, int64_t H, int64_t W, int64_t O, int64_t k,       \
        int64_t pad, int cl) {                                                                 \
    const int64_t Wo = W + 2 * pad - k + 1, Wp = Wo + 2 * (k - 1);                             \
    const int64_t run = k * O;                                                                 \
    spike_gather_ch_##SUF(xf, C, H * W, cl, pix, vals, cstart);                                \
    for (int64_t c = 0; c < C; ++c)                                                            \
        for (int64_t j = cstart[c]; j < cstart[c + 1]; ++j) {                                  \
            const int64_t iy = pix[j] / W, ix = pix[j] % W;                                    \
            T_* base = yp + ((iy + pad + k - 1) * Wp + ix + pad) * O;                          \
            for (int64_t ky = 0; ky < k; ++ky)                                                 \
                spike_axpy_##SUF(base - ky * Wp * O, wt + (c * k + ky) * run, vals[j], run);   \
        }                                                                                      \
}                                                                                              \
/* one frame of the conv into its output frame yf (Ho, Wo, O) */                              \
static void spike_conv_fwd_frame_##SUF(const T_* restrict xf, const T_* restrict wt, \
        T_* restrict yf, T_* restrict yp, int32_t* restrict pix, T_* restrict vals,            \
        int64_t* restrict cstart, int64_t C, int64_t H, int64_t W, int64_t O, int64_t k,       \
        int64_t pad, int cl) {                                                                 \
    const int64_t Ho = H + 2 * pad - k + 1, Wo = W + 2 * pad - k + 1, Wp = Wo + 2 * (k - 1);   \
    spike_conv_pad_frame_##SUF(xf, wt, yp, pix, vals, cstart, C, H, W, O, k, pad, cl);          \
    for (int64_t oy = 0; oy < Ho; ++oy) {                                                      \
        T_* row = yp + ((oy + k - 1) * Wp + k - 1) * O;                                        \
        memcpy(yf + oy * Wo * O, row, Wo * O * sizeof(T_));                                    \
        memset(row, 0, Wo * O * sizeof(T_));                                                   \
    }                                                                                          \
}                                                                                              \
/* the weight gradient's k*O values of (c, ky) summed over channel c's spikes; NV vectors kept \
   in registers (NV is a constant where this is inlined) */                                    \
static inline __attribute__((always_inline)) void spike_wg_rows_##SUF(const int32_t* restrict pix, \
        const T_* restrict vals, int64_t j0, int64_t j1, const T_* restrict gp, int64_t W,       \
        int64_t Wp, int64_t O, int64_t off, int64_t cpad, double* restrict tot, const int NV) { \
    vec_##SUF acc[16];                                                                         \
    for (int q = 0; q < NV; ++q) acc[q] = (vec_##SUF){0};                                      \
    for (int64_t j = j0; j < j1; ++j) {                                                        \
        const int64_t iy = pix[j] / W, ix = pix[j] % W;                                        \
        const T_* s = gp + ((iy + off) * Wp + ix + cpad) * O;                                   \
        const vec_##SUF vv = vals[j] + (vec_##SUF){0};                                         \
        for (int q = 0; q < NV; ++q) acc[q] += vv * *(const vec_##SUF*)(s + q * VLEN_##SUF);   \
    }                                                                                          \
    for (int q = 0; q < NV; ++q)                                                               \
        for (int e = 0; e < VLEN_##SUF; ++e) tot[q * VLEN_##SUF + e] += (double)acc[q][e];     \
}                                                                                              \
/* gp: the padded gradient frame, whose border the caller zeroed once (it is never written); gf:  \
   the frame's gradient, copied into gp's interior, or NULL where the caller wrote it there */   \
static void spike_conv_wgrad_frame_##SUF(const T_* restrict xf, const T_* restrict gf, \
        double* restrict tot, T_* restrict gp, int32_t* restrict pix, T_* restrict vals,        \
        int64_t* restrict cstart, int64_t C, int64_t H, int64_t W, int64_t O, int64_t k,       \
        int64_t pad, int cl, double* restrict xsum) {                                          \
    const int64_t Ho = H + 2 * pad - k + 1, Wo = W + 2 * pad - k + 1, Wp = Wo + 2 * (k - 1);   \
    const int64_t run = k * O;                                                                 \
    if (!spike_gather_ch_##SUF(xf, C, H * W, cl, pix, vals, cstart)) return;                   \
    if (xsum)                                                                                  \
        for (int64_t c = 0; c < C; ++c)                                                        \
            for (int64_t j = cstart[c]; j < cstart[c + 1]; ++j) xsum[c * H * W + pix[j]] += (double)vals[j]; \
    if (gf)                                                                                    \
        for (int64_t oy = 0; oy < Ho; ++oy)                                                    \
            memcpy(gp + ((oy + k - 1) * Wp + k - 1) * O, gf + oy * Wo * O, Wo * O * sizeof(T_)); \
    const int nv = run % VLEN_##SUF == 0 && run / VLEN_##SUF <= 16 ? (int)(run / VLEN_##SUF) : 0; \
    for (int64_t c = 0; c < C; ++c)                                                            \
        for (int64_t ky = 0; ky < k; ++ky) {                                                   \
            /* padded row of a spike at iy for tap row ky: iy + pad - ky + k - 1 */            \
            const int64_t off = pad + k - 1 - ky, j0 = cstart[c], j1 = cstart[c + 1];          \
            double* t = tot + (c * k + ky) * run;                                              \
            const T_* g0 = gp;                                                                 \
            switch (nv) {                                                                      \
            case 1: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 1); break; \
            case 2: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 2); break;    \
            case 3: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 3); break;    \
            case 4: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 4); break;    \
            case 5: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 5); break;    \
            case 6: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 6); break;    \
            case 8: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 8); break;    \
            case 9: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 9); break;    \
            case 10: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 10); break;  \
            case 12: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 12); break;  \
            case 14: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 14); break;  \
            case 15: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 15); break;  \
            case 16: spike_wg_rows_##SUF(pix, vals, j0, j1, g0, W, Wp, O, off, pad, t, 16); break;  \
            default:                                                                           \
                for (int64_t j = j0; j < j1; ++j) {                                            \
                    const int64_t iy = pix[j] / W, ix = pix[j] % W;                            \
                    const T_* src = gp + ((iy + off) * Wp + ix + pad) * O;                     \
                    for (int64_t i = 0; i < run; ++i) t[i] += (double)(vals[j] * src[i]);      \
                }                                                                              \
            }                                                                                  \
        }                                                                                      \
}                                                                                              \
/* csum (optional, [O]): the output's sums per channel over all frames and positions, taken  \
   while each frame is in cache (what a following batch norm needs); qsum: of trunc(4096 y) /   \
   4096, the exact-mode current */                                                           \
void spike_conv_fwd_##SUF(const T_* x, const T_* wt, T_* y, int64_t F, int64_t C, int64_t H,    \
        int64_t W, int64_t O, int64_t k, int64_t pad, int cl, double* csum, int qsum,            \
        int64_t nthreads) {                                                                    \
    const int64_t Ho = H + 2 * pad - k + 1, Wo = W + 2 * pad - k + 1;                          \
    const int64_t fin = C * H * W, fout = Ho * Wo * O, fpad = (Ho + 2 * k) * (Wo + 2 * k) * O;  \
    double* sums = csum ? (double*)calloc(nthreads * O, sizeof(double)) : NULL;                \
    _Pragma("omp parallel num_threads(nthreads)")                                             \
    {                                                                                          \
        int32_t* pix = (int32_t*)malloc(fin * sizeof(int32_t));                                \
        T_* vals = (T_*)malloc(fin * sizeof(T_));                                              \
        int64_t* cstart = (int64_t*)malloc((C + 1) * sizeof(int64_t));                         \
        T_* yp = (T_*)snn_alloc(fpad * sizeof(T_));                                            \
        memset(yp, 0, fpad * sizeof(T_));                                                      \
        double* my = csum ? sums + omp_get_thread_num() * O : NULL;                            \
        _Pragma("omp for schedule(static)")                                                    \
        for (int64_t f = 0; f < F; ++f) {                                                      \
            spike_conv_fwd_frame_##SUF(x + f * fin, wt, y + f * fout, yp, pix, vals, cstart, C, H, W, O, k, pad, cl); \
            if (my) spike_channel_sums_##SUF(y + f * fout, Ho * Wo, O, qsum, my);              \
        }                                                                                      \
        free(pix); free(vals); free(cstart); free(yp);                                         \
    }                                                                                          \
    if (!csum) return;                                                                         \
    for (int64_t o = 0; o < O; ++o) {                                                          \
        double t = 0.0;                                                                        \
        for (int64_t q = 0; q < nthreads; ++q) t += sums[q * O + o];                           \
        csum[o] = t;                                                                           \
    }                                                                                          \
    free(sums);                                                                                \
}                                                                                              \
/* dwt[c][ky][k-1-kx][o] = sum_f sum_pos x[f][c][iy][ix] g[f][oy][ox][o]: each frame's sums   \
   (in T_, in registers) are added to the thread's double totals, which are added at the end.  \
   xsum (optional, [C][H][W] double): the input summed over the frames. */                    \
void spike_conv_wgrad_##SUF(const T_* x, const T_* g, T_* dwt, int64_t F, int64_t C, int64_t H, \
        int64_t W, int64_t O, int64_t k, int64_t pad, int cl, double* xsum, const uint8_t* xq,    \
        int64_t nthreads) {                                                                    \
    const int64_t Ho = H + 2 * pad - k + 1, Wo = W + 2 * pad - k + 1;                          \
    const int64_t fin = C * H * W, fout = Ho * Wo * O, fpad = (Ho + 2 * k) * (Wo + 2 * k) * O;  \
    const int64_t nw = C * k * k * O, nx = xsum ? fin : 0;                                     \
    double* tots = (double*)calloc(nthreads * (nw + nx), sizeof(double));                      \
    _Pragma("omp parallel num_threads(nthreads)")                                             \
    {                                                                                          \
        double* tot = tots + omp_get_thread_num() * (nw + nx);                                 \
        int32_t* pix = (int32_t*)malloc(fin * sizeof(int32_t));                                \
        T_* vals = (T_*)malloc(fin * sizeof(T_));                                              \
        int64_t* cstart = (int64_t*)malloc((C + 1) * sizeof(int64_t));                         \
        T_* gp = (T_*)snn_alloc(fpad * sizeof(T_));                                            \
        memset(gp, 0, fpad * sizeof(T_));  /* the border stays zero */                         \
        T_* xb = xq ? (T_*)snn_alloc(fin * sizeof(T_)) : NULL;                                 \
        _Pragma("omp for schedule(static)")                                                    \
        for (int64_t f = 0; f < F; ++f) {                                                      \
            const T_* xf = x + f * fin;                                                        \
            if (xq) { spike_unpack_##SUF(xq + f * fin, xb, fin); xf = xb; }                    \
            spike_conv_wgrad_frame_##SUF(xf, g + f * fout, tot, gp, pix, vals, cstart, C, H, W, O, k, pad, cl, \
                                         xsum ? tot + nw : NULL);                              \
        }                                                                                      \
        free(pix); free(vals); free(cstart); free(gp); free(xb);                               \
    }                                                                                          \
    for (int64_t i = 0; i < nw + nx; ++i) {                                                    \
        double s = 0.0;                                                                        \
        for (int64_t q = 0; q < nthreads; ++q) s += tots[q * (nw + nx) + i];                   \
        if (i < nw) dwt[i] = (T_)s; else xsum[i - nw] = s;                                     \
    }                                                                                          \
    free(tots);                                                                                \
}                                                                                              \
/* Linear: blocks of SPIKE_FBLOCK frames are gathered once, then run chunk by chunk of         \
   SPIKE_OCHUNK outputs, so one chunk's weight rows stay in cache across the block.            \
   Forward: y[f][o] = sum_c x[f][c] wt[c][o]. Weight gradient (wgrad = 1, dst = dwt [C][O]):    \
   sum_f x[f][c] g[f][o], per thread in T_, flushed into double every 4 blocks (each weight   \
   gets at most one term per frame), the threads' doubles then added. */                       \
static void spike_linear_##SUF(const T_* x, const uint8_t* xq, const T_* src, T_* dst, int64_t F, int64_t C, int64_t O, \
        int wgrad, int64_t nthreads) {                                                         \
    const int64_t nw = C * O, nb = (F + SPIKE_FBLOCK - 1) / SPIKE_FBLOCK;                      \
    double* tots = wgrad ? (double*)calloc(nthreads * nw, sizeof(double)) : NULL;              \
    _Pragma("omp parallel num_threads(nthreads)")                                             \
    {                                                                                          \
        int32_t* ids = (int32_t*)malloc(SPIKE_FBLOCK * C * sizeof(int32_t));                   \
        T_* xb = xq ? (T_*)malloc(C * sizeof(T_)) : NULL;                                      \
        T_* vals = (T_*)malloc(SPIKE_FBLOCK * C * sizeof(T_));                                 \
        int64_t nzs[SPIKE_FBLOCK];                                                             \
        T_* acc = wgrad ? (T_*)calloc(nw, sizeof(T_)) : NULL;                                  \
        double* tot = wgrad ? tots + omp_get_thread_num() * nw : NULL;                         \
        int64_t blocks_done = 0;                                                               \
        _Pragma("omp for schedule(static)")                                                    \
        for (int64_t blk = 0; blk < nb; ++blk) {                                               \
            const int64_t f0 = blk * SPIKE_FBLOCK, nf = F - f0 < SPIKE_FBLOCK ? F - f0 : SPIKE_FBLOCK; \
            for (int64_t f = 0; f < nf; ++f) {                                                 \
                const T_* xf = x + (f0 + f) * C;                                               \
                if (xq) { spike_unpack_##SUF(xq + (f0 + f) * C, xb, C); xf = xb; }             \
                nzs[f] = spike_gather_##SUF(xf, C, ids + f * C, vals + f * C);                 \
            }                                                                                  \
            for (int64_t o0 = 0; o0 < O; o0 += SPIKE_OCHUNK) {                                 \
                const int64_t oc = O - o0 < SPIKE_OCHUNK ? O - o0 : SPIKE_OCHUNK;              \
                if (wgrad) spike_linear_block_##SUF(ids, vals, nzs, nf, C, src + f0 * O, acc, O, o0, oc, 1); \
                else spike_linear_block_##SUF(ids, vals, nzs, nf, C, src, dst + f0 * O, O, o0, oc, 0); \
            }                                                                                  \
            if (wgrad && ++blocks_done % 4 == 0)  /* <= 256 terms per weight in T_ */        \
                for (int64_t i = 0; i < nw; ++i) { tot[i] += (double)acc[i]; acc[i] = (T_)0; } \
        }                                                                                      \
        if (wgrad) for (int64_t i = 0; i < nw; ++i) tot[i] += (double)acc[i];                  \
        free(ids); free(vals); free(acc); free(xb);                                            \
    }                                                                                          \
    if (!wgrad) return;                                                                        \
    for (int64_t i = 0; i < nw; ++i) {                                                         \
        double s = 0.0;                                                                        \
        for (int64_t q = 0; q < nthreads; ++q) s += tots[q * nw + i];                          \
        dst[i] = (T_)s;                                                                        \
    }                                                                                          \
    free(tots);                                                                                \
}                                                                                              \
void spike_linear_fwd_##SUF(const T_* x, const T_* wt, T_* y, int64_t F, int64_t C, int64_t O,  \
        int64_t nthreads) { spike_linear_##SUF(x, NULL, wt, y, F, C, O, 0, nthreads); }         \
void spike_linear_wgrad_##SUF(const T_* x, const T_* g, T_* dwt, int64_t F, int64_t C, int64_t O, \
        const uint8_t* xq, int64_t nthreads) { spike_linear_##SUF(x, xq, g, dwt, F, C, O, 1, nthreads); }

DEFINE_SPIKE_SYNAPSE(float, f32)
DEFINE_SPIKE_SYNAPSE(double, f64)

/* ---- zero-skipping conv fused with the neuron (and its sum pool) ---------------------------
   Frame by frame per sample: the conv's frame is computed into the padded buffer (in cache)
   and the neuron's step runs on it right away, so the synaptic input z is never stored; only
   the voltage (saved for backward) and the (pooled) spikes are written. Neurons are
   channels-last (Ho, Wo, O) per step; the norm offset, dropout mask and pool are those of
   neuron_fwd. v may be NULL (inference: no voltage saved, none written). */
#define DEFINE_CONV_NEURON(T_, SUF)                                                            \
/* One pass over a synapse's input x (F frames of fin values, dense memory): flags[0] its      \
   non-zero count, flags[1] whether every value is an integer, flags[2] whether every value is   \
   0 or 1; optional xsum[fin] (double, summed over the frames) and packed[F * fin] (x != 0 as     \
   uint8, what backward keeps of 0/1 spikes). */                                              \
static void spike_stats_frame_##SUF(const T_* restrict xf, int64_t fin, double* restrict my, \
        uint8_t* restrict q, int64_t* restrict nz, int64_t* restrict bad_int, int64_t* restrict bad_bin) { \
    int64_t n = 0, bi = 0, bb = 0;                                                             \
    for (int64_t i = 0; i < fin; ++i) {                                                        \
        const T_ v = xf[i];                                                                    \
        n += v != (T_)0; bi |= v != trunc_##SUF(v); bb |= v != (T_)0 && v != (T_)1;            \
    }                                                                                          \
    if (q) for (int64_t i = 0; i < fin; ++i) q[i] = (uint8_t)(xf[i] != (T_)0);                 \
    if (my) for (int64_t i = 0; i < fin; ++i) my[i] += (double)xf[i];                          \
    *nz += n; *bad_int |= bi; *bad_bin |= bb;                                                  \
}                                                                                              \
void spike_stats_##SUF(const T_* x, int64_t F, int64_t fin, double* xsum, uint8_t* packed,      \
        int64_t* flags, int64_t nthreads) {                                                    \
    double* sums = xsum ? (double*)calloc(nthreads * fin, sizeof(double)) : NULL;              \
    int64_t nz = 0, bad_int = 0, bad_bin = 0;                                                  \
    _Pragma("omp parallel num_threads(nthreads) reduction(+:nz) reduction(|:bad_int, bad_bin)") \
    {                                                                                          \
        double* my = xsum ? sums + omp_get_thread_num() * fin : NULL;                          \
        _Pragma("omp for schedule(static)")                                                    \
        for (int64_t f = 0; f < F; ++f)                                                        \
            spike_stats_frame_##SUF(x + f * fin, fin, my, packed ? packed + f * fin : NULL, &nz, &bad_int, &bad_bin); \
    }                                                                                          \
    if (xsum) {                                                                                \
        for (int64_t i = 0; i < fin; ++i) {                                                    \
            double t = 0.0;                                                                    \
            for (int64_t q = 0; q < nthreads; ++q) t += sums[q * fin + i];                     \
            xsum[i] = t;                                                                       \
        }                                                                                      \
        free(sums);                                                                            \
    }                                                                                          \
    flags[0] = nz; flags[1] = !bad_int; flags[2] = !bad_bin;                                   \
}                                                                                              \
void conv_neuron_fwd_##SUF(const T_* x, const T_* wt, int64_t n, int64_t steps, int64_t C,      \
        int64_t H, int64_t W, int64_t O, int64_t k, int64_t pad, int xcl, const T_* off,         \
        const T_* mask, T_* v, T_* s, int exact, double a, double theta, int64_t keep,           \
        int64_t ith, int delay, int64_t pk, double pscale, int qcur, int64_t nthreads) {         \
    const int64_t Ho = H + 2 * pad - k + 1, Wo = W + 2 * pad - k + 1, Wp = Wo + 2 * (k - 1);   \
    const int64_t fin = C * H * W, m = Ho * Wo * O, fpad = (Ho + 2 * k) * (Wo + 2 * k) * O;    \
    const int64_t mp = pk ? (Ho / pk) * (Wo / pk) * O : m;                                     \
    _Pragma("omp parallel num_threads(nthreads)")                                             \
    {                                                                                          \
        int32_t* pix = (int32_t*)malloc(fin * sizeof(int32_t));                                \
        T_* vals = (T_*)malloc(fin * sizeof(T_));                                              \
        int64_t* cstart = (int64_t*)malloc((C + 1) * sizeof(int64_t));                         \
        T_* yp = (T_*)snn_alloc(fpad * sizeof(T_));                                            \
        memset(yp, 0, fpad * sizeof(T_));                                                      \
        T_* fst = (T_*)snn_alloc(4 * m * sizeof(T_)); T_* of = fst + m; T_* mk = of + m; T_* tmp = mk + m; \
        double* ist = (double*)snn_alloc(m * sizeof(double));                                     \
        int32_t* lpool = pk ? (int32_t*)malloc(m * sizeof(int32_t)) : NULL;                    \
        double* pacc = pk ? (double*)snn_alloc(m * sizeof(double)) : NULL;                        \
        T_* vrow = (T_*)snn_alloc(Wo * O * sizeof(T_));  /* one row's voltage, then streamed to v */ \
        int64_t p0 = 0;                                                                        \
        if (pk) pool_map(0, m, pk, Ho, Wo, O, 1, lpool, &p0);                                  \
        /* of[i] = off[i % O]: every output row (Wo * O values) has the same offsets, so each   \
           row's step reads the first row's, which stays in L1 */                             \
        for (int64_t i = 0; i < Wo * O; ++i) of[i] = off ? off[i % O] : (T_)0;                 \
        _Pragma("omp for schedule(dynamic, 1)")                                                \
        for (int64_t b = 0; b < n; ++b) {                                                      \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                fst[i] = (T_)0; ist[i] = 0.0; mk[i] = mask ? mask[b * m + i] : (T_)1;          \
            }                                                                                  \
            T_* sb = s + b * steps * mp;                                                       \
            if (delay) for (int64_t i = 0; i < mp; ++i) sb[i] = (T_)0;                         \
            for (int64_t t = 0; t < steps; ++t) {                                              \
                const int64_t f = b * steps + t;                                               \
                spike_conv_pad_frame_##SUF(x + f * fin, wt, yp, pix, vals, cstart, C, H, W, O, k, pad, xcl); \
                T_* st = delay ? (t + 1 < steps ? sb + (t + 1) * mp : NULL) : sb + t * mp;     \
                T_* dst = pk ? (st ? tmp : NULL) : st;                                         \
                for (int64_t oy = 0; oy < Ho; ++oy) {                                          \
                    const int64_t i0 = oy * Wo * O, len = Wo * O;                              \
                    const T_* ut = yp + ((oy + k - 1) * Wp + k - 1) * O;                       \
                    if (exact) fwd_exact_step_##SUF(ut, of, mk + i0, vrow, dst ? dst + i0 : NULL, ist + i0, \
                                                    len, keep, ith, qcur);                     \
                    else fwd_float_step_##SUF(ut, of, mk + i0, vrow, dst ? dst + i0 : NULL, fst + i0, \
                                              len, (T_)a, (T_)theta);                          \
                    if (v) stream_copy_##SUF(v + f * m + i0, vrow, len);  /* no v: inference */   \
                    memset((T_*)ut, 0, len * sizeof(T_));  /* read: cleared for the next frame */ \
                }                                                                              \
                if (pk && st) {                                                                \
                    for (int64_t j = 0; j < mp; ++j) pacc[j] = 0.0;                            \
                    if (Wo % pk == 0) pool_sum_cl_##SUF(tmp, pacc, (Ho / pk) * pk * Wo * O, pk, Wo, O); \
                    else for (int64_t i = 0; i < m; ++i) if (lpool[i] >= 0) pacc[lpool[i]] += (double)tmp[i]; \
                    if (pscale != 1.0) for (int64_t j = 0; j < mp; ++j) st[j] = (T_)pacc[j] * (T_)pscale; \
                    else for (int64_t j = 0; j < mp; ++j) st[j] = (T_)pacc[j];                 \
                }                                                                              \
            }                                                                                  \
        }                                                                                      \
        free(pix); free(vals); free(cstart); free(yp); free(fst); free(ist); free(lpool); free(pacc); free(vrow); \
        stream_fence();                                                                        \
    }                                                                                          \
}                                                                                              \
/* Backward of conv_neuron_fwd where the conv's input needs no gradient (the first conv): the   \
   neuron's reverse scan runs frame by frame per sample (g[t] = a g[t+1] + sur(v[t]) mask       \
   gs[t+1], gs the pooled gradient spread over each window), and each gradient frame goes       \
   straight into the weight gradient with the input frame: g is never stored. sub_out (norm):   \
   the batch mean's gradient per channel (times inside), left for the caller to take off the   \
   weight gradient (with xsum, the input's frame sums). x or its uint8 copy xq. */             \
void conv_neuron_bwd_wgrad_##SUF(const T_* x, const uint8_t* xq, const T_* v, const T_* gs,     \
        const T_* mask, T_* dwt, double* xsum, T_* sub_out, const T_* inside, int64_t n,         \
        int64_t steps, int64_t C, int64_t H, int64_t W, int64_t O, int64_t k, int64_t pad, int xcl, \
        double a, double theta, double tau, double c, int64_t pk, double pscale, int64_t nthreads) { \
    const int64_t Ho = H + 2 * pad - k + 1, Wo = W + 2 * pad - k + 1, Wp = Wo + 2 * (k - 1);   \
    const int64_t fin = C * H * W, m = Ho * Wo * O, fpad = (Ho + 2 * k) * (Wo + 2 * k) * O;    \
    const int64_t mp = pk ? (Ho / pk) * (Wo / pk) * O : m, nw = C * k * k * O, nx = xsum ? fin : 0; \
    double* tots = (double*)calloc(nthreads * (nw + nx + O), sizeof(double));                  \
    _Pragma("omp parallel num_threads(nthreads)")                                             \
    {                                                                                          \
        double* tot = tots + omp_get_thread_num() * (nw + nx + O);                             \
        double* chs = tot + nw + nx;  /* per-channel sums of g */                              \
        int32_t* pix = (int32_t*)malloc(fin * sizeof(int32_t));                                \
        T_* vals = (T_*)malloc(fin * sizeof(T_));                                              \
        int64_t* cstart = (int64_t*)malloc((C + 1) * sizeof(int64_t));                         \
        T_* gp = (T_*)snn_alloc(fpad * sizeof(T_));                                            \
        memset(gp, 0, fpad * sizeof(T_));  /* the border stays zero */                         \
        T_* xb = (T_*)snn_alloc(fin * sizeof(T_));                                             \
        T_* acc = (T_*)snn_alloc(4 * m * sizeof(T_)); T_* mk = acc + m; T_* cs = mk + m;       \
        T_* tmp = cs + m;                                                                      \
        double* ctot = (double*)snn_alloc(m * sizeof(double));                                    \
        int32_t* lpool = pk ? (int32_t*)malloc(m * sizeof(int32_t)) : NULL;                    \
        int64_t p0 = 0;                                                                        \
        if (pk) pool_map(0, m, pk, Ho, Wo, O, 1, lpool, &p0);                                  \
        _Pragma("omp for schedule(dynamic, 1)")                                                \
        for (int64_t b = 0; b < n; ++b) {                                                      \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                acc[i] = (T_)0; cs[i] = (T_)0; ctot[i] = 0.0;                                  \
                mk[i] = (mask ? mask[b * m + i] : (T_)1) * (T_)c;                              \
            }                                                                                  \
            for (int64_t t = steps - 1; t >= 0; --t) {                                         \
                const int64_t f = b * steps + t;                                               \
                const T_* gt = t + 1 < steps ? gs + (f + 1) * mp : NULL;  /* 1-step delay */   \
                if (pk && gt) {                                                                \
                    if (Wo % pk == 0) pool_spread_cl_##SUF(gt, tmp, m, pk, Wo, O, (T_)pscale); \
                    else for (int64_t i = 0; i < m; ++i) tmp[i] = lpool[i] < 0 ? (T_)0 : gt[lpool[i]] * (T_)pscale; \
                    gt = tmp;                                                                  \
                }                                                                              \
                for (int64_t oy = 0; oy < Ho; ++oy) {  /* straight into the padded frame */  \
                    const int64_t i0 = oy * Wo * O;                                            \
                    bwd_step_##SUF(v + f * m + i0, gt ? gt + i0 : NULL, mk + i0, acc + i0,     \
                                   gp + ((oy + k - 1) * Wp + k - 1) * O, cs + i0, Wo * O, (T_)a, (T_)theta, \
                                   (T_)(-1.0 / tau));                                          \
                }                                                                              \
                if ((t & 15) == 0)                                                             \
                    for (int64_t i = 0; i < m; ++i) { ctot[i] += (double)cs[i]; cs[i] = (T_)0; } \
                const T_* xf = x ? x + f * fin : xb;                                           \
                if (!x) spike_unpack_##SUF(xq + f * fin, xb, fin);                              \
                spike_conv_wgrad_frame_##SUF(xf, NULL, tot, gp, pix, vals, cstart, C, H, W, O, k, pad, xcl, \
                                             xsum ? tot + nw : NULL);                          \
            }                                                                                  \
            for (int64_t i = 0; i < m; ++i) chs[i % O] += ctot[i] + (double)cs[i];             \
        }                                                                                      \
        free(pix); free(vals); free(cstart); free(gp); free(xb); free(acc); free(ctot); free(lpool); \
    }                                                                                          \
    for (int64_t i = 0; i < nw + nx + O; ++i) {                                                \
        double t = 0.0;                                                                        \
        for (int64_t q = 0; q < nthreads; ++q) t += tots[q * (nw + nx + O) + i];               \
        if (i < nw) dwt[i] = (T_)t;                                                            \
        else if (i < nw + nx) xsum[i - nw] = t;                                                \
        else if (sub_out) {                                                                    \
            const int64_t o = i - nw - nx;                                                     \
            sub_out[o] = (T_)(t / (double)(n * steps * Ho * Wo)) * (inside ? inside[o] : (T_)1); \
        }                                                                                      \
    }                                                                                          \
    free(tots);                                                                                \
}

DEFINE_CONV_NEURON(float, f32)
DEFINE_CONV_NEURON(double, f64)
