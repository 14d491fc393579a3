/* The neuron time recurrences of the dense path (see native.py) on time-major (N, T, M)
   memory: the float and exact voltage / current passes and the scan, and the fused neuron
   (norm offset, voltage, threshold, reset, dropout scale, 1-step delay, optional sum pool),
   forward and backward. Samples (and chunks of neurons) run in parallel with OpenMP. */
#include "neuron_step.h"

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

/* Chunks of neurons per job. With a fused k x k sum pool (stride k; rows and columns past the
   last whole window have no output, as in avg_pool2d) a chunk is made of whole groups of k rows
   (channel-first with H not divisible by k: of whole channel planes), so every pooled output
   belongs to exactly one chunk and a chunk's outputs are one contiguous run. */
static int64_t fused_chunk(int64_t pk, int64_t H, int64_t W, int64_t C, int cl) {
    if (!pk) return FUSED_CHUNK;
    const int64_t base = cl ? pk * W * C : (H % pk ? H * W : pk * W);
    return base >= FUSED_CHUNK ? base : (FUSED_CHUNK / base) * base;
}

#define DEFINE_FUSED_KERNELS(T_, SUF)                                                          \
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
