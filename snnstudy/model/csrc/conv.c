/* The zero-skipping conv synapse of the dense path (forward and weight gradient; see the spike
   synapses in dense.h) and the same conv fused with the neuron after it (and its sum pool).
   Frames, or samples, run in parallel with OpenMP. */
#include "neuron_step.h"

/* Copies of rows into a large buffer that is read again only much later (the voltage a conv's
   neuron saves for backward) bypass the caches (non-temporal stores): no read of each fresh line
   before it is written, no eviction of what the next frames use. stream_fence() before other
   threads read them. Portable builds copy plainly. */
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
#else
static void stream_copy_f32(float* restrict d, const float* restrict s, int64_t n) {
    memcpy(d, s, n * sizeof(float));
}
static inline void stream_fence(void) {}
#endif
static void stream_copy_f64(double* restrict d, const double* restrict s, int64_t n) {
    memcpy(d, s, n * sizeof(double));
}

/* vectors of a weight-gradient run summed per pass over a channel's spikes: all 32 zmm, or 8
   of the 16 ymm (with the broadcast value and a load) */
#ifdef SNN_AVX512
#define WG_BLOCK 16
#else
#define WG_BLOCK 8
#endif

#define DEFINE_SPIKE_CONV(T_, SUF)                                                             \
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
   in registers (NV is a constant where this is inlined); pix holds each spike's offset into the \
   padded gradient frame gp, which already points at the tap row */                            \
static inline __attribute__((always_inline)) void spike_wg_rows_##SUF(const int32_t* restrict pix, \
        const T_* restrict vals, int64_t j0, int64_t j1, const T_* restrict gp,                 \
        double* restrict tot, const int NV) {                                                  \
    vec_##SUF acc[16];                                                                         \
    for (int q = 0; q < NV; ++q) acc[q] = (vec_##SUF){0};                                      \
    for (int64_t j = j0; j < j1; ++j) {                                                        \
        const T_* s = gp + pix[j];                                                             \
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
    /* each spike's pixel as its offset in the padded frame (tap row 0): one division per spike, \
       not one per spike and tap row */                                                       \
    for (int64_t j = 0; j < cstart[C]; ++j)                                                    \
        pix[j] = (int32_t)(((pix[j] / W) * Wp + pix[j] % W + pad) * O);                       \
    if (gf)                                                                                    \
        for (int64_t oy = 0; oy < Ho; ++oy)                                                    \
            memcpy(gp + ((oy + k - 1) * Wp + k - 1) * O, gf + oy * Wo * O, Wo * O * sizeof(T_)); \
    const int nv = run % VLEN_##SUF == 0 ? (int)(run / VLEN_##SUF) : 0;                        \
    for (int64_t c = 0; c < C; ++c)                                                            \
        for (int64_t ky = 0; ky < k; ++ky) {                                                   \
            /* padded row of a spike at iy for tap row ky: iy + pad - ky + k - 1 */            \
            const int64_t off = pad + k - 1 - ky, j0 = cstart[c], j1 = cstart[c + 1];          \
            double* t = tot + (c * k + ky) * run;                                              \
            const T_* g0 = gp + off * Wp * O;                                                  \
            /* the run in blocks of at most WG_BLOCK vectors, whose sums stay in registers */  \
            for (int q0 = 0; q0 < nv; q0 += WG_BLOCK) {                                        \
                const T_* gq = g0 + q0 * VLEN_##SUF;                                           \
                double* tq = t + q0 * VLEN_##SUF;                                              \
                switch (nv - q0 < WG_BLOCK ? nv - q0 : WG_BLOCK) {                             \
                case 1: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 1); break;              \
                case 2: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 2); break;              \
                case 3: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 3); break;              \
                case 4: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 4); break;              \
                case 5: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 5); break;              \
                case 6: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 6); break;              \
                case 7: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 7); break;              \
                case 8: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 8); break;              \
                case 9: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 9); break;              \
                case 10: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 10); break;            \
                case 11: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 11); break;            \
                case 12: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 12); break;            \
                case 13: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 13); break;            \
                case 14: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 14); break;            \
                case 15: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 15); break;            \
                case 16: spike_wg_rows_##SUF(pix, vals, j0, j1, gq, tq, 16); break;            \
                }                                                                              \
            }                                                                                  \
            if (nv == 0)  /* a run that is no whole number of vectors */                    \
                for (int64_t j = j0; j < j1; ++j) {                                            \
                    const T_* src = g0 + pix[j];                                               \
                    for (int64_t i = 0; i < run; ++i) t[i] += (double)(vals[j] * src[i]);      \
                }                                                                              \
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
}

DEFINE_SPIKE_CONV(float, f32)
DEFINE_SPIKE_CONV(double, f64)

/* ---- zero-skipping conv fused with the neuron (and its sum pool) ---------------------------
   Frame by frame per sample: the conv's frame is computed into the padded buffer (in cache)
   and the neuron's step runs on it right away, so the synaptic input z is never stored; only
   the voltage (saved for backward) and the (pooled) spikes are written. Neurons are
   channels-last (Ho, Wo, O) per step; the norm offset, dropout mask and pool are those of
   neuron_fwd. v may be NULL (inference: no voltage saved, none written). */
#define DEFINE_CONV_NEURON(T_, SUF)                                                            \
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
