/* The k x k sum pool on the raw time-last uint8 input (N, C, H, W, T), straight into the
   time-major output the first neuron reads (see native.py). Jobs of output rows run in parallel
   with OpenMP. */
#include "dense.h"

#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#endif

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
/* double outputs have no vector tiles: the scalar loop writes them all */
static void pool_tiles_f64(const uint16_t* acc, int64_t J, int64_t steps, double* ob, int64_t M, double scale,
                           int64_t* t_done, int64_t* j_done) {
    (void)acc; (void)J; (void)steps; (void)ob; (void)M; (void)scale; (void)t_done; (void)j_done;
}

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
