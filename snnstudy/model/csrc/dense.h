/* Internal to the dense-path kernels (neuron.c, pool.c, conv.c, linear.c, spike_stats.c): the
   headers they use, aligned scratch, scalar helpers of both float types and the vector
   primitives of the zero-skipping synapses. Static inline, so each file compiles on its own and
   keeps its own copy; not part of the ctypes interface (kernels.h). */
#ifndef SNNSTUDY_DENSE_H
#define SNNSTUDY_DENSE_H

#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <omp.h>

#include "kernels.h"

/* 64-byte aligned scratch (a cache line, a zmm): the rows the vector loops read and write at
   multiples of 16 floats from it then never straddle two lines */
static inline void* snn_alloc(size_t bytes) { return aligned_alloc(64, (bytes + 63) / 64 * 64); }

static inline float trunc_f32(float x) { return truncf(x); }
static inline double trunc_f64(double x) { return trunc(x); }

/* ---- spike synapses: conv / linear that skip zero inputs ---------------------------------
   After the first spiking layer a synapse's input is mostly zeros (spike rates of a few %), so
   the forward and the weight gradient loop over the non-zero inputs only: each adds its value
   times one run of weights (forward) or of output gradients (weight gradient). Any input
   values work (not only 0/1); only the order of the float additions differs from a dense conv.
   Frames (N*T) are independent; x per frame is (C, H, W) or channels-last (H, W, C), the
   output (and its gradient) per frame is channels-last (Ho, Wo, O). Conv weights are passed
   as wt[C][k][k][O] with kx reversed (wt[c][ky][k-1-kx][o] = w[o][c][ky][kx]), so the taps of
   one input row land on one contiguous run of outputs. */

/* GCC vector types, one register wide where the level has them: a zmm in the avx512 build, a
   ymm in the avx2 one (a 64-byte vector there took 2 ymm, and the accumulators of a synapse's
   run no longer fit the 16 registers: the weight gradient spilled them every spike), and 4 xmm
   in the baseline build. Plain loops here were unrolled-and-jammed into scalar code.
   aligned(...) allows unaligned access. Each output's sum is taken in the same order whatever
   the width. */
#if defined(SNN_AVX2) && !defined(SNN_AVX512)
typedef float vec_f32 __attribute__((vector_size(32), aligned(4)));
typedef double vec_f64 __attribute__((vector_size(32), aligned(8)));
#define VLEN_f32 8
#define VLEN_f64 4
#else
typedef float vec_f32 __attribute__((vector_size(64), aligned(4)));
typedef double vec_f64 __attribute__((vector_size(64), aligned(8)));
#define VLEN_f32 16
#define VLEN_f64 8
#endif

#define DEFINE_SPIKE_PRIMITIVES(T_, SUF)                                                       \
static inline void spike_unpack_##SUF(const uint8_t* restrict q, T_* restrict x, int64_t len) { \
    for (int64_t i = 0; i < len; ++i) x[i] = (T_)q[i];                                         \
}                                                                                              \
static inline void spike_axpy_##SUF(T_* restrict d, const T_* restrict s, T_ v, int64_t len) { \
    int64_t i = 0;                                                                             \
    const vec_##SUF vv = v + (vec_##SUF){0};                                                   \
    for (; i + VLEN_##SUF <= len; i += VLEN_##SUF)                                             \
        *(vec_##SUF*)(d + i) += vv * *(const vec_##SUF*)(s + i);                               \
    for (; i < len; ++i) d[i] += v * s[i];                                                     \
}

DEFINE_SPIKE_PRIMITIVES(float, f32)
DEFINE_SPIKE_PRIMITIVES(double, f64)

#endif
