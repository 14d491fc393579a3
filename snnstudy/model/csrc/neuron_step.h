/* Internal: one time step of a chunk of neurons (float and exact modes, forward and backward)
   and the maps of the fused k x k sum pool's windows, shared by the fused neuron (neuron.c) and
   the conv fused with its neuron (conv.c). */
#ifndef SNNSTUDY_NEURON_STEP_H
#define SNNSTUDY_NEURON_STEP_H

#include "dense.h"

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

/* One step of a chunk of neurons (neuron_fwd / neuron_bwd per chunk, the fused conv per output
   row). */
#define DEFINE_FUSED_STEPS(T_, SUF)                                                            \
static inline void fwd_float_step_##SUF(const T_* ut, const T_* restrict of,              \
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
static inline void fwd_exact_step_##SUF(const T_* ut, const T_* restrict of,              \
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
static inline void bwd_step_##SUF(const T_* vt, const T_* restrict gt,                     \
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

/* lpool[i]: neuron i's pooled index relative to the chunk's first pooled output *p0, or -1 (no
   window); returns the chunk's number of pooled outputs */
static inline int64_t pool_map(int64_t i0, int64_t len, int64_t pk, int64_t H, int64_t W, int64_t C, int cl,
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

#define DEFINE_POOL_WINDOWS(T_, SUF)                                                           \
/* channels-last chunk of whole k-row groups: pacc[(g Wo + x / k) C + c] += tmp[((g k + dy) W    \
   + x) C + c], innermost over the contiguous channels so it vectorizes */                     \
static inline void pool_sum_cl_##SUF(const T_* restrict tmp, double* restrict pacc, int64_t len, \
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
static inline void pool_spread_cl_##SUF(const T_* restrict gp, T_* restrict tmp, int64_t len, \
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
}

DEFINE_FUSED_STEPS(float, f32)
DEFINE_FUSED_STEPS(double, f64)
DEFINE_POOL_WINDOWS(float, f32)
DEFINE_POOL_WINDOWS(double, f64)

#endif
