/* The zero-skipping linear synapse (forward and weight gradient) of the dense path: see the
   spike synapses in dense.h. Blocks of frames run in parallel with OpenMP. */
#include "dense.h"

/* outputs per chunk: 8 vectors of sums kept in registers (128 floats in a zmm build, 64 in a
   ymm one, where 128 took all 16 registers and spilled) */
#define SPIKE_OCHUNK (8 * VLEN_f32)
#define SPIKE_FBLOCK 64

#define DEFINE_SPIKE_LINEAR(T_, SUF)                                                           \
/* the non-zero entries of xf (branch-free: spikes are too random to predict) */               \
static inline int64_t spike_gather_##SUF(const T_* restrict xf, int64_t len,                   \
        int32_t* restrict ids, T_* restrict vals) {                                           \
    int64_t nz = 0;                                                                            \
    for (int64_t i = 0; i < len; ++i) { ids[nz] = (int32_t)i; vals[nz] = xf[i]; nz += xf[i] != (T_)0; } \
    return nz;                                                                                 \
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

DEFINE_SPIKE_LINEAR(float, f32)
DEFINE_SPIKE_LINEAR(double, f64)
