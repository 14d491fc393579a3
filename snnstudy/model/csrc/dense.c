/* Dense-path kernels of snnstudy.model (see native.py): the neuron time recurrences on
   time-major (N, T, M) memory, the fused neuron and the raw-input sum pool. Samples (and chunks
   of neurons) run in parallel with OpenMP. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <omp.h>

#include "kernels.h"

/* ---- dense-path recurrences, time-major (N, T, M) ------------------------------------- */
#define DEFINE_FLOAT_KERNELS(T_, SUF)                                                          \
void float_voltage_fwd_##SUF(const T_* u, T_* v, T_* s, int64_t n, int64_t steps, int64_t m, \
                             double a, double theta, int delay) {                              \
    _Pragma("omp parallel for schedule(static)")                                              \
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
                             int64_t m, double a, double theta, double tau, double c, int delay) { \
    _Pragma("omp parallel for schedule(static)")                                              \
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
void scan_##SUF(const T_* x, T_* y, int64_t n, int64_t steps, int64_t m, double a, int reverse) { \
    _Pragma("omp parallel for schedule(static)")                                              \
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
void exact_current_fwd_##SUF(const T_* z, T_* out, int64_t n, int64_t steps, int64_t m, int64_t keep) { \
    _Pragma("omp parallel for schedule(static)")                                              \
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
                             int64_t keep, int64_t theta, int delay) {                          \
    _Pragma("omp parallel for schedule(static)")                                              \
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

/* One step of a chunk of neurons; separate (cloned) functions so the vector ISA of the CPU is
   used: OpenMP's outlined loop bodies do not inherit target_clones. */
#define DEFINE_FUSED_STEPS(T_, SUF)                                                            \
SNN_CLONES static void fwd_float_step_##SUF(const T_* ut, const T_* restrict of,              \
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
SNN_CLONES static void fwd_exact_step_##SUF(const T_* ut, const T_* restrict of,              \
        const T_* restrict mk, T_* vt, T_* restrict st, int64_t* restrict ist,                 \
        int64_t len, int64_t keep, int64_t ith) {                                              \
    if (st) {                                                                                  \
        _Pragma("GCC ivdep")                                                                   \
        for (int64_t i = 0; i < len; ++i) {                                                    \
            const int64_t x = (ist[i] * keep) / 4096 + (int64_t)((ut[i] - of[i]) * (T_)4096);  \
            vt[i] = (T_)x / (T_)4096;                                                          \
            const int fire = x > ith;                                                          \
            ist[i] = fire ? 0 : x; st[i] = fire ? mk[i] : (T_)0;                               \
        }                                                                                      \
    } else {                                                                                   \
        _Pragma("GCC ivdep")                                                                   \
        for (int64_t i = 0; i < len; ++i) {                                                    \
            const int64_t x = (ist[i] * keep) / 4096 + (int64_t)((ut[i] - of[i]) * (T_)4096);  \
            vt[i] = (T_)x / (T_)4096; ist[i] = x > ith ? 0 : x;                                \
        }                                                                                      \
    }                                                                                          \
}                                                                                              \
/* ot may be vt (the gradient overwrites the saved voltage in place): element i is read and    \
   then written, never another element, hence ivdep */                                        \
SNN_CLONES static void bwd_step_##SUF(const T_* vt, const T_* restrict gt,                     \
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

/* Chunks of neurons per job. With a fused k x k sum pool (H, W divisible by k) a chunk is made
   of whole groups of k rows, so every pooled output belongs to exactly one chunk; lpool[i] is
   neuron i's pooled index relative to the chunk's first pooled output. */
static int64_t fused_chunk(int64_t pk, int64_t W) {
    if (!pk) return FUSED_CHUNK;
    const int64_t base = pk * W;
    return base >= FUSED_CHUNK ? base : (FUSED_CHUNK / base) * base;
}
static void pool_map(int64_t i0, int64_t len, int64_t pk, int64_t H, int64_t W, int64_t C, int cl,
                     int32_t* lpool, int64_t* p0) {
    const int64_t Ho = H / pk, Wo = W / pk;
    int64_t first = -1;
    for (int64_t i = 0; i < len; ++i) {
        const int64_t g = i0 + i;
        int64_t p;
        if (cl) { const int64_t c = g % C, x = (g / C) % W, y = g / (C * W); p = ((y / pk) * Wo + x / pk) * C + c; }
        else { const int64_t c = g / (H * W), y = (g / W) % H, x = g % W; p = c * Ho * Wo + (y / pk) * Wo + x / pk; }
        if (first < 0) first = p;
        lpool[i] = (int32_t)(p - first);
    }
    *p0 = first;
}

#define DEFINE_FUSED_KERNELS(T_, SUF)                                                           \
DEFINE_FUSED_STEPS(T_, SUF)                                                                    \
/* channels-last chunk of whole k-row groups: pacc[(g Wo + x / k) C + c] += tmp[((g k + dy) W    \
   + x) C + c], innermost over the contiguous channels so it vectorizes */                     \
SNN_CLONES static void pool_sum_cl_##SUF(const T_* restrict tmp, double* restrict pacc, int64_t len, \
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
/* s: spikes (N, T, M), or with pk > 0 their k x k sums times pscale (N, T, M / k^2). Sums are   \
   accumulated in double, like avg_pool2d's, so they do not depend on the order. */            \
void neuron_fwd_##SUF(const T_* u, const T_* off, const T_* mask, T_* v, T_* s,                \
        int64_t n, int64_t steps, int64_t m, int64_t S, int64_t C, int exact, double a,          \
        double theta, int64_t keep, int64_t ith, int delay, int64_t pk, int64_t H, int64_t W,    \
        double pscale, int cl, int64_t nthreads) {                                              \
    const int64_t chunk = fused_chunk(pk, cl ? W * C : W), nchunk = (m + chunk - 1) / chunk;   \
    const int64_t mp = pk ? m / (pk * pk) : m;                                                 \
    _Pragma("omp parallel for schedule(static) num_threads(nthreads)")                        \
    for (int64_t job = 0; job < n * nchunk; ++job) {                                           \
        const int64_t b = job / nchunk, i0 = (job % nchunk) * chunk;                           \
        const int64_t len = m - i0 < chunk ? m - i0 : chunk, lp = pk ? len / (pk * pk) : len;  \
        T_* fst = (T_*)malloc(4 * chunk * sizeof(T_)); T_* of = fst + chunk; T_* mk = of + chunk; \
        T_* tmp = mk + chunk;                                                                  \
        int64_t* ist = (int64_t*)malloc(chunk * sizeof(int64_t));                              \
        int32_t* lpool = pk ? (int32_t*)malloc(chunk * sizeof(int32_t)) : NULL;                \
        double* pacc = pk ? (double*)malloc(lp * sizeof(double)) : NULL;                       \
        int64_t p0 = i0;                                                                       \
        if (pk) pool_map(i0, len, pk, H, W, C, cl, lpool, &p0);                                \
        for (int64_t i = 0; i < len; ++i) {                                                    \
            fst[i] = (T_)0; ist[i] = 0;                                                        \
            of[i] = off ? off[((i0 + i) / S) % C] : (T_)0;                                     \
            mk[i] = mask ? mask[b * m + i0 + i] : (T_)1;                                       \
        }                                                                                      \
        const T_* ub = u + b * steps * m + i0; T_* vb = v + b * steps * m + i0;                \
        T_* sb = s + b * steps * mp + p0;                                                      \
        if (delay) for (int64_t i = 0; i < lp; ++i) sb[i] = (T_)0;                             \
        for (int64_t t = 0; t < steps; ++t) {                                                  \
            T_* st = delay ? (t + 1 < steps ? sb + (t + 1) * mp : NULL) : sb + t * mp;         \
            T_* dst = pk ? (st ? tmp : NULL) : st;                                             \
            if (exact) fwd_exact_step_##SUF(ub + t * m, of, mk, vb + t * m, dst, ist, len, keep, ith); \
            else fwd_float_step_##SUF(ub + t * m, of, mk, vb + t * m, dst, fst, len, (T_)a, (T_)theta); \
            if (pk && st) {                                                                    \
                for (int64_t j = 0; j < lp; ++j) pacc[j] = 0.0;                                \
                if (cl) pool_sum_cl_##SUF(tmp, pacc, len, pk, W, C);                           \
                else for (int64_t i = 0; i < len; ++i) pacc[lpool[i]] += (double)tmp[i];       \
                if (pscale != 1.0) for (int64_t j = 0; j < lp; ++j) st[j] = (T_)pacc[j] * (T_)pscale; \
                else for (int64_t j = 0; j < lp; ++j) st[j] = (T_)pacc[j];                     \
            }                                                                                  \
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
        double pscale, int cl, int64_t nthreads) {                                              \
    const int64_t chunk = fused_chunk(pk, cl ? W * C : W), nchunk = (m + chunk - 1) / chunk;   \
    const int64_t mp = pk ? m / (pk * pk) : m;                                                 \
    double* sums = norm ? (double*)calloc(C * nthreads, sizeof(double)) : NULL;                \
    _Pragma("omp parallel num_threads(nthreads)")                                             \
    {                                                                                          \
        double* my = norm ? sums + C * omp_get_thread_num() : NULL;                            \
        _Pragma("omp for schedule(static)")                                                    \
        for (int64_t job = 0; job < n * nchunk; ++job) {                                       \
            const int64_t b = job / nchunk, i0 = (job % nchunk) * chunk;                       \
            const int64_t len = m - i0 < chunk ? m - i0 : chunk;                               \
            T_* acc = (T_*)malloc(4 * chunk * sizeof(T_)); T_* mk = acc + chunk;               \
            T_* cs = mk + chunk; T_* tmp = cs + chunk;                                         \
            double* ctot = (double*)malloc(chunk * sizeof(double));                            \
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
                    if (pscale != 1.0) for (int64_t i = 0; i < len; ++i) tmp[i] = gt[lpool[i]] * (T_)pscale; \
                    else for (int64_t i = 0; i < len; ++i) tmp[i] = gt[lpool[i]];              \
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

/* k x k sum pool of a raw time-last uint8 input x (N, C, H, W, T) straight into time-major
   (N, T, C, H/k, W/k) output times scale: the big input is read once, in its own layout. */
#define DEFINE_INPUT_POOL(T_, SUF)                                                             \
void input_pool_##SUF(const uint8_t* x, T_* out, int64_t n, int64_t C, int64_t H, int64_t W,   \
                      int64_t steps, int64_t k, double scale, int cl, int64_t nthreads) {        \
    const int64_t Ho = H / k, Wo = W / k, M = C * Ho * Wo;                                     \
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
