/* spike_stats (see native.py): the statistics of a synapse's input from which the caller picks
   the synapse's path (zero-skipping or dense) and what its backward keeps of the input. */
#include "dense.h"

#define DEFINE_SPIKE_STATS(T_, SUF)                                                            \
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
}

DEFINE_SPIKE_STATS(float, f32)
DEFINE_SPIKE_STATS(double, f64)
