/* The event-driven exact-mode network of snnstudy.model.event.

   Integer lava-exact CUBA numerics (int32 states in 1/4096, lava's own width). Only active
   inputs touch their fan-out (scatter of int8 weight rows); every neuron of a layer is updated
   each step. All blocks emit with lava's 1-step delay, so within one step the layers are
   independent: layer l at step t reads layer l-1's spike list of step t-1, kept in a ring of
   `ring` slots indexed by the global step. States and rings persist across calls (streaming);
   the caller zeroes them to reset.
   A first layer that is a sum pool on the raw input runs ahead: for all of the call's steps, before
   the others (layer0_run), its spikes kept as a bitmap that layer 1 reads.
   Batch >= threads: samples run in parallel. Fewer samples than threads: the layers are split
   into contiguous stages, one thread each, pipelined through the rings (a stage waits only when
   its input is not produced yet or its output ring is full: no per-step barrier). */
#include <stdlib.h>
#include <string.h>
#include <omp.h>
#include <sched.h>

#include "kernels.h"

static inline int64_t layer_n(const layer_t* L) { return L->out_h * L->out_w * L->out_c; }
static inline int32_t* spk_slot(const layer_t* L, int64_t b, int64_t slot) {
    return L->spk + (b * L->ring + slot) * layer_n(L);
}

static inline void add_i8(int32_t* restrict a, const int8_t* restrict w, int64_t n, int32_t c) {
    if (c == 1) for (int64_t o = 0; o < n; ++o) a[o] += w[o];
    else for (int64_t o = 0; o < n; ++o) a[o] += c * (int32_t)w[o];
}

static inline void add_i8_16(int16_t* restrict a, const int8_t* restrict w, int64_t n) {
    for (int64_t o = 0; o < n; ++o) a[o] = (int16_t)(a[o] + w[o]);
}

static inline void add_i16_16(int16_t* restrict a, const int16_t* restrict w, int64_t n) {
    for (int64_t o = 0; o < n; ++o) a[o] = (int16_t)(a[o] + w[o]);
}

/* acc: int32_t*, or int16_t* when L->acc16 (then the inputs are spikes: cnt is NULL) */
static void scatter_generic(const layer_t* L, void* restrict acc_, const int32_t* idx, const uint8_t* cnt, int64_t ne) {
    const int64_t oc = L->out_c, k = L->k, ow = L->out_w;
    const int32_t* map = L->map;
    int32_t* restrict acc = (int32_t*)acc_;
    int16_t* restrict a16 = (int16_t*)acc_;
    const int narrow = L->acc16 != 0;
    if (L->type == 2) {
        for (int64_t j = 0; j < ne; ++j) {
            const int8_t* w = (const int8_t*)L->w + (int64_t)idx[j] * oc;
            if (narrow) add_i8_16(a16, w, oc);
            else add_i8(acc, w, oc, cnt ? (int32_t)cnt[j] : 1);
        }
        return;
    }
    if (L->type == 0) {
        const int32_t w0 = (int32_t)L->pool_w;
        for (int64_t j = 0; j < ne; ++j) {
            const int32_t o = map[idx[j]];
            if (o < 0) continue;
            if (narrow) a16[o] = (int16_t)(a16[o] + w0);
            else acc[o] += (cnt ? (int32_t)cnt[j] : 1) * w0;
        }
        return;
    }
    const int64_t astep = ow * oc, wstep = k * oc;
    for (int64_t j = 0; j < ne; ++j) {
        const int32_t* m = map + 4 * (int64_t)idx[j];
        const int64_t at = m[0], wo = m[1], rows = m[2], len = m[3];
        const int32_t c = cnt ? (int32_t)cnt[j] : 1;
        for (int64_t r = 0; r < rows; ++r) {
            if (narrow) add_i16_16(a16 + at - r * astep, (const int16_t*)L->w + wo + r * wstep, len);
            else add_i8(acc + at - r * astep, (const int8_t*)L->w + wo + r * wstep, len, c);
        }
    }
}

/* rstz(x * keep) = sign(x) (|x| keep >> 12) in int32 without a 64-bit product: with
   |x| = 4096 h + l, |x| keep >> 12 = h keep + (l keep >> 12) exactly, and neither term overflows
   (h < 2^19, keep <= 4096). Pure 32-bit lanes, so it vectorizes at full width. */
static inline int32_t rstz32(int32_t x, int32_t keep) {
    const int32_t a = x < 0 ? -x : x;
    const int32_t r = (a >> 12) * keep + (((a & 4095) * keep) >> 12);
    return x < 0 ? -r : r;
}

/* One pass over the layer (current, bias, voltage, threshold, reset) writing 0/1 fire bytes,
   then the spike list from the fire bytes, 8 at a time (zero words are skipped). */
static int64_t update_generic(const layer_t* L, void* restrict acc_, int32_t* restrict u, int32_t* restrict v,
                                 int32_t* restrict spk, uint8_t* restrict fire) {
    const int64_t n = layer_n(L);
    const int32_t kc = (int32_t)L->keep_c, kv = (int32_t)L->keep_v, th = (int32_t)L->theta;
    const int32_t* restrict bias = L->bias;
    int32_t* restrict acc = (int32_t*)acc_;
    if (L->acc16) {
        int16_t* restrict a16 = (int16_t*)acc_;
        for (int64_t i = 0; i < n; ++i) {
            const int32_t A = a16[i];
            a16[i] = 0;
            const int32_t U = A * 128 + (kc != 0 ? rstz32(u[i], kc) : 0);
            if (kc != 0) u[i] = U;
            const int32_t V = U - bias[i] + rstz32(v[i], kv);
            const int32_t s = V > th;
            v[i] = s ? 0 : V;
            fire[i] = (uint8_t)s;
        }
    } else if (kc != 0) {
        for (int64_t i = 0; i < n; ++i) {
            const int32_t U = acc[i] * 128 + rstz32(u[i], kc);
            acc[i] = 0;
            u[i] = U;
            const int32_t V = U - bias[i] + rstz32(v[i], kv);
            const int32_t s = V > th;
            v[i] = s ? 0 : V;
            fire[i] = (uint8_t)s;
        }
    } else {  /* current_decay 1: no current memory */
        for (int64_t i = 0; i < n; ++i) {
            const int32_t V = acc[i] * 128 - bias[i] + rstz32(v[i], kv);
            acc[i] = 0;
            const int32_t s = V > th;
            v[i] = s ? 0 : V;
            fire[i] = (uint8_t)s;
        }
    }
    for (int64_t i = n; i < ((n + 7) & ~(int64_t)7); ++i) fire[i] = 0;
    int64_t ns = 0;
    for (int64_t i0 = 0; i0 < n; i0 += 8) {
        uint64_t word; memcpy(&word, fire + i0, 8);
        while (word) { spk[ns++] = (int32_t)(i0 + (__builtin_ctzll(word) >> 3)); word &= word - 1; }
    }
    return ns;
}

#ifdef SNN_AVX2
#include <immintrin.h>
#endif
#ifdef SNN_AVX512
#define AVX512 __attribute__((target("avx512f,avx512bw,avx512vl")))

/* a[0:n] += c * w[0:n], int8 weights widened to int32 lanes (scalar tail) */
AVX512 static inline void add_i8_avx512(int32_t* restrict a, const int8_t* restrict w, int64_t n, int32_t c) {
    int64_t o = 0;
    if (c == 1) {
        for (; o + 16 <= n; o += 16)
            _mm512_storeu_si512(a + o, _mm512_add_epi32(_mm512_loadu_si512(a + o),
                                _mm512_cvtepi8_epi32(_mm_loadu_si128((const __m128i*)(w + o)))));
    } else {
        const __m512i cv = _mm512_set1_epi32(c);
        for (; o + 16 <= n; o += 16)
            _mm512_storeu_si512(a + o, _mm512_add_epi32(_mm512_loadu_si512(a + o), _mm512_mullo_epi32(cv,
                                _mm512_cvtepi8_epi32(_mm_loadu_si128((const __m128i*)(w + o))))));
    }
    for (; o < n; ++o) a[o] += c * (int32_t)w[o];
}

/* int16 weights into int16 lanes (a conv with acc16), a masked tail */
AVX512 static inline void add_i16_16_avx512(int16_t* restrict a, const int16_t* restrict w, int64_t n) {
    int64_t o = 0;
    for (; o + 32 <= n; o += 32)
        _mm512_storeu_si512(a + o, _mm512_add_epi16(_mm512_loadu_si512(a + o), _mm512_loadu_si512(w + o)));
    if (o < n) {
        const __mmask32 m = (__mmask32)((1u << (n - o)) - 1);
        _mm512_mask_storeu_epi16(a + o, m, _mm512_add_epi16(_mm512_maskz_loadu_epi16(m, a + o),
                                                            _mm512_maskz_loadu_epi16(m, w + o)));
    }
}

/* Conv into int16 lanes, a full tap row being NV vectors (the last one masked) known at compile
   time: the interior inputs (all k columns inside) run a fixed body per row; border inputs take
   the general row. */
#define DEFINE_CONV16(NV)                                                                       \
AVX512 static void conv16_##NV(const layer_t* L, int16_t* restrict a16, const int32_t* idx, int64_t ne) { \
    const int64_t oc = L->out_c, k = L->k, astep = L->out_w * oc, wstep = k * oc;               \
    const int16_t* restrict wt = (const int16_t*)L->w;                                         \
    const int32_t* map = L->map;                                                               \
    const int64_t rem = (k * oc) % 32;                                                         \
    const __mmask32 last = rem ? (__mmask32)((1u << rem) - 1) : (__mmask32)0xFFFFFFFFu;        \
    for (int64_t j = 0; j < ne; ++j) {                                                         \
        const int32_t* m = map + 4 * (int64_t)idx[j];                                          \
        const int64_t rows = m[2], len = m[3];                                                 \
        int16_t* a = a16 + m[0];                                                               \
        const int16_t* w = wt + m[1];                                                          \
        if (len != wstep) {                                                                    \
            for (int64_t r = 0; r < rows; ++r, a -= astep, w += wstep) add_i16_16_avx512(a, w, len); \
            continue;                                                                          \
        }                                                                                      \
        for (int64_t r = 0; r < rows; ++r, a -= astep, w += wstep) {                           \
            for (int v = 0; v < NV - 1; ++v)                                                   \
                _mm512_storeu_si512(a + 32 * v, _mm512_add_epi16(_mm512_loadu_si512(a + 32 * v), \
                                                                 _mm512_loadu_si512(w + 32 * v))); \
            _mm512_mask_storeu_epi16(a + 32 * (NV - 1), last, _mm512_add_epi16(                \
                _mm512_maskz_loadu_epi16(last, a + 32 * (NV - 1)), _mm512_maskz_loadu_epi16(last, w + 32 * (NV - 1)))); \
        }                                                                                      \
    }                                                                                          \
}
DEFINE_CONV16(1)
DEFINE_CONV16(2)
DEFINE_CONV16(3)
DEFINE_CONV16(4)

/* A dense layer's outputs [o0, o0 + NV vectors) summed over all the step's spikes in registers,
   then added to acc once: no read-modify-write of acc per spike (the rows of successive spikes hit
   the same outputs, a chain through memory). Int16 lanes (acc16: the exact step total fits int16,
   so the wrapping partial sums still end exact) or int32 lanes; the last vector takes `last`. */
#define DEFINE_DENSE(NV)                                                                        \
AVX512 static void dense16_##NV(int16_t* restrict acc, const int8_t* restrict wt, int64_t oc, int64_t o0, \
                                __mmask32 last, const int32_t* idx, int64_t ne) {              \
    __m512i s[NV];                                                                             \
    _Pragma("GCC unroll 16") for (int v = 0; v < NV; ++v) s[v] = _mm512_setzero_si512();       \
    for (int64_t j = 0; j < ne; ++j) {                                                         \
        const int8_t* w = wt + (int64_t)idx[j] * oc + o0;                                      \
        if (j + 4 < ne) {  /* the rows are scattered over a large matrix: fetch ahead */        \
            const char* p = (const char*)(wt + (int64_t)idx[j + 4] * oc + o0);                  \
            _Pragma("GCC unroll 16") for (int q = 0; q < (NV + 1) / 2; ++q) _mm_prefetch(p + 64 * q, _MM_HINT_T0); \
        }                                                                                      \
        _Pragma("GCC unroll 16") for (int v = 0; v < NV - 1; ++v)                              \
            s[v] = _mm512_add_epi16(s[v], _mm512_cvtepi8_epi16(_mm256_loadu_si256((const __m256i*)(w + 32 * v)))); \
        s[NV - 1] = _mm512_add_epi16(s[NV - 1], _mm512_cvtepi8_epi16(_mm256_maskz_loadu_epi8(last, w + 32 * (NV - 1)))); \
    }                                                                                          \
    _Pragma("GCC unroll 16") for (int v = 0; v < NV - 1; ++v)                                  \
        _mm512_storeu_si512(acc + o0 + 32 * v, _mm512_add_epi16(_mm512_loadu_si512(acc + o0 + 32 * v), s[v])); \
    int16_t* a = acc + o0 + 32 * (NV - 1);                                                     \
    _mm512_mask_storeu_epi16(a, last, _mm512_add_epi16(_mm512_maskz_loadu_epi16(last, a), s[NV - 1])); \
}                                                                                              \
AVX512 static void dense32_##NV(int32_t* restrict acc, const int8_t* restrict wt, int64_t oc, int64_t o0, \
                                __mmask16 last, const int32_t* idx, int64_t ne) {              \
    __m512i s[NV];                                                                             \
    _Pragma("GCC unroll 16") for (int v = 0; v < NV; ++v) s[v] = _mm512_setzero_si512();       \
    for (int64_t j = 0; j < ne; ++j) {                                                         \
        const int8_t* w = wt + (int64_t)idx[j] * oc + o0;                                      \
        if (j + 4 < ne) {                                                                      \
            const char* p = (const char*)(wt + (int64_t)idx[j + 4] * oc + o0);                  \
            _Pragma("GCC unroll 16") for (int q = 0; q < (NV + 3) / 4; ++q) _mm_prefetch(p + 64 * q, _MM_HINT_T0); \
        }                                                                                      \
        _Pragma("GCC unroll 16") for (int v = 0; v < NV - 1; ++v)                              \
            s[v] = _mm512_add_epi32(s[v], _mm512_cvtepi8_epi32(_mm_loadu_si128((const __m128i*)(w + 16 * v)))); \
        s[NV - 1] = _mm512_add_epi32(s[NV - 1], _mm512_cvtepi8_epi32(_mm_maskz_loadu_epi8(last, w + 16 * (NV - 1)))); \
    }                                                                                          \
    _Pragma("GCC unroll 16") for (int v = 0; v < NV - 1; ++v)                                  \
        _mm512_storeu_si512(acc + o0 + 16 * v, _mm512_add_epi32(_mm512_loadu_si512(acc + o0 + 16 * v), s[v])); \
    int32_t* a = acc + o0 + 16 * (NV - 1);                                                     \
    _mm512_mask_storeu_epi32(a, last, _mm512_add_epi32(_mm512_maskz_loadu_epi32(last, a), s[NV - 1])); \
}
DEFINE_DENSE(1)
DEFINE_DENSE(2)
DEFINE_DENSE(4)
DEFINE_DENSE(8)
DEFINE_DENSE(16)

/* spike inputs (no counts) of a dense layer: the outputs in runs of 16, 8, 4, 2 or 1 vectors */
AVX512 static void dense_avx512(const layer_t* L, void* restrict acc_, const int32_t* idx, int64_t ne) {
    const int64_t oc = L->out_c, lanes = L->acc16 ? 32 : 16;
    const int8_t* wt = (const int8_t*)L->w;
    for (int64_t o = 0; o < oc;) {
        const int64_t r = (oc - o + lanes - 1) / lanes;  /* vectors left */
        const int nv = r >= 16 ? 16 : r >= 8 ? 8 : r >= 4 ? 4 : r >= 2 ? 2 : 1;
        const int64_t rem = oc - o - (nv - 1) * lanes;  /* lanes of the run's last vector, if it ends the row */
        if (L->acc16) {
            int16_t* a = (int16_t*)acc_;
            const __mmask32 m = rem >= 32 ? (__mmask32)0xFFFFFFFFu : (__mmask32)((1u << rem) - 1);
            switch (nv) {
            case 16: dense16_16(a, wt, oc, o, m, idx, ne); break;
            case 8: dense16_8(a, wt, oc, o, m, idx, ne); break;
            case 4: dense16_4(a, wt, oc, o, m, idx, ne); break;
            case 2: dense16_2(a, wt, oc, o, m, idx, ne); break;
            default: dense16_1(a, wt, oc, o, m, idx, ne);
            }
        } else {
            int32_t* a = (int32_t*)acc_;
            const __mmask16 m = rem >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << rem) - 1);
            switch (nv) {
            case 16: dense32_16(a, wt, oc, o, m, idx, ne); break;
            case 8: dense32_8(a, wt, oc, o, m, idx, ne); break;
            case 4: dense32_4(a, wt, oc, o, m, idx, ne); break;
            case 2: dense32_2(a, wt, oc, o, m, idx, ne); break;
            default: dense32_1(a, wt, oc, o, m, idx, ne);
            }
        }
        o += nv * lanes;
    }
}

AVX512 static void scatter_avx512(const layer_t* L, void* restrict acc_, const int32_t* idx, const uint8_t* cnt, int64_t ne) {
    const int64_t oc = L->out_c, k = L->k;
    const int8_t* restrict wt = (const int8_t*)L->w;
    const int32_t* map = L->map;
    int32_t* restrict acc = (int32_t*)acc_;
    int16_t* restrict a16 = (int16_t*)acc_;
    if (L->type == 0) { scatter_generic(L, acc_, idx, cnt, ne); return; }
    if (L->type == 1 && L->acc16) {
        switch ((k * oc + 31) / 32) {
        case 1: conv16_1(L, a16, idx, ne); return;
        case 2: conv16_2(L, a16, idx, ne); return;
        case 3: conv16_3(L, a16, idx, ne); return;
        case 4: conv16_4(L, a16, idx, ne); return;
        default: scatter_generic(L, acc_, idx, cnt, ne); return;
        }
    }
    if (L->type == 2 && !cnt) { dense_avx512(L, acc_, idx, ne); return; }
    if (L->type == 2) {  /* counts: the first layer */
        for (int64_t j = 0; j < ne; ++j) add_i8_avx512(acc, wt + (int64_t)idx[j] * oc, oc, (int32_t)cnt[j]);
        return;
    }
    const int64_t astep = L->out_w * oc, wstep = k * oc;
    for (int64_t j = 0; j < ne; ++j) {  /* conv into int32 lanes */
        const int32_t* m = map + 4 * (int64_t)idx[j];
        const int32_t c = cnt ? (int32_t)cnt[j] : 1;
        for (int64_t r = 0; r < m[2]; ++r) add_i8_avx512(acc + m[0] - r * astep, wt + m[1] + r * wstep, m[3], c);
    }
}

/* AVX-512 update: 16 neurons per vector; the threshold compare yields the fire bits as a mask
   that compresses the spiking ids in a register, stored whole and the list end moved by the
   popcount: no branch on the data (the store stays inside the slot: ns <= i). Same arithmetic as the generic path. */
AVX512 static int64_t update_avx512(const layer_t* L, void* restrict acc_, int32_t* restrict u,
                                    int32_t* restrict v, int32_t* restrict spk) {
    const int64_t n = layer_n(L);
    const int32_t kc = (int32_t)L->keep_c, kv = (int32_t)L->keep_v;
    const int32_t* restrict bias = L->bias;
    int32_t* restrict acc = (int32_t*)acc_;
    int16_t* restrict a16 = (int16_t*)acc_;
    const int narrow = L->acc16 != 0;
    const __m512i vkc = _mm512_set1_epi32(kc), vkv = _mm512_set1_epi32(kv), th = _mm512_set1_epi32((int32_t)L->theta);
    const __m512i lo = _mm512_set1_epi32(4095), zero = _mm512_setzero_si512(), sixteen = _mm512_set1_epi32(16);
    const __m512i small = _mm512_set1_epi32((1 << 19) - 1);
    __m512i ids = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    int64_t ns = 0, i = 0;
    /* rstz32 on 16 lanes; |x| < 2^19 (the usual case) needs one product: |x| keep < 2^31 */
#define RSTZ(x, k) ({ const __m512i a_ = _mm512_abs_epi32(x);                                              \
        const __m512i r_ = _mm512_cmpgt_epi32_mask(a_, small)                                                \
            ? _mm512_add_epi32(_mm512_mullo_epi32(_mm512_srai_epi32(a_, 12), k),                             \
                               _mm512_srai_epi32(_mm512_mullo_epi32(_mm512_and_si512(a_, lo), k), 12))       \
            : _mm512_srai_epi32(_mm512_mullo_epi32(a_, k), 12);                                              \
        _mm512_mask_sub_epi32(r_, _mm512_cmplt_epi32_mask(x, zero), zero, r_); })
    for (; i + 16 <= n; i += 16) {
        __m512i A;
        if (narrow) {
            A = _mm512_slli_epi32(_mm512_cvtepi16_epi32(_mm256_loadu_si256((const __m256i*)(a16 + i))), 7);
            _mm256_storeu_si256((__m256i*)(a16 + i), _mm256_setzero_si256());
        } else {
            A = _mm512_slli_epi32(_mm512_loadu_si512(acc + i), 7);
            _mm512_storeu_si512(acc + i, zero);
        }
        __m512i Vin;
        if (kc != 0) {
            const __m512i U = _mm512_add_epi32(A, RSTZ(_mm512_loadu_si512(u + i), vkc));
            _mm512_storeu_si512(u + i, U);
            Vin = U;
        } else Vin = A;
        const __m512i V = _mm512_add_epi32(_mm512_sub_epi32(Vin, _mm512_loadu_si512(bias + i)),
                                           RSTZ(_mm512_loadu_si512(v + i), vkv));
        const __mmask16 fire = _mm512_cmpgt_epi32_mask(V, th);
        _mm512_storeu_si512(v + i, _mm512_mask_mov_epi32(V, fire, zero));
        _mm512_storeu_si512(spk + ns, _mm512_maskz_compress_epi32(fire, ids));
        ns += __builtin_popcount((unsigned)fire);
        ids = _mm512_add_epi32(ids, sixteen);
    }
#undef RSTZ
    for (; i < n; ++i) {  /* tail: the generic arithmetic */
        int32_t A;
        if (narrow) { A = a16[i]; a16[i] = 0; } else { A = acc[i]; acc[i] = 0; }
        const int32_t U = A * 128 + (kc != 0 ? rstz32(u[i], kc) : 0);
        if (kc != 0) u[i] = U;
        const int32_t V = U - bias[i] + rstz32(v[i], kv);
        const int32_t s = V > (int32_t)L->theta;
        v[i] = s ? 0 : V;
        if (s) spk[ns++] = (int32_t)i;
    }
    return ns;
}
#endif

static void scatter(const layer_t* L, void* restrict acc, const int32_t* idx, const uint8_t* cnt, int64_t ne) {
#ifdef SNN_AVX512
    scatter_avx512(L, acc, idx, cnt, ne); return;
#endif
    scatter_generic(L, acc, idx, cnt, ne);
}

static int64_t update(const layer_t* L, void* restrict acc, int32_t* restrict u, int32_t* restrict v,
                      int32_t* restrict spk, uint8_t* restrict fire) {
#ifdef SNN_AVX512
    (void)fire; return update_avx512(L, acc, u, v, spk);
#endif
    return update_generic(L, acc, u, v, spk, fire);
}

/* Layer 0 a sum pool (stride = kernel) on the raw channel-first input, run for all the call's
   steps at once: it reads only the input, so its whole time course can be computed before the
   other layers start. Its spikes go to a bitmap bits[step][words] (bit i: neuron i fired), which
   layer 1 reads; its states persist in L->u / L->v like any layer's. The input is streamed once
   in its time-last layout, one output row at a time: the k*k rows of each output are summed into
   sums[c][xo][steps] (sequential reads and adds), then every neuron of the row runs through time.
   Output rows [yo_lo, yo_hi) only (callers split the work on 64-neuron word boundaries, so no two
   threads write one word). Returns the number of spikes. */
static int64_t layer0_generic(const layer_t* L, const uint8_t* x, int64_t steps, int64_t b, uint64_t* bits,
                                       int64_t words, int64_t yo_lo, int64_t yo_hi) {
    const int64_t C = L->out_c, ow = L->out_w, k = L->k, H = L->in_h, W = L->in_w, n0 = layer_n(L);
    const int64_t row_n = ow * C;     /* outputs of one output row, consecutive neuron ids */
    const int32_t w0 = (int32_t)L->pool_w, kc = (int32_t)L->keep_c, kv = (int32_t)L->keep_v, th = (int32_t)L->theta;
    int32_t* u = L->u + b * n0;
    int32_t* v = L->v + b * n0;
    uint16_t* sums = (uint16_t*)malloc(row_n * steps * sizeof(uint16_t));
    int64_t count = 0;
    for (int64_t yo = yo_lo; yo < yo_hi; ++yo) {
        memset(sums, 0, row_n * steps * sizeof(uint16_t));
        for (int64_t c = 0; c < C; ++c)
            for (int64_t dy = 0; dy < k; ++dy)
                for (int64_t xi = 0; xi < ow * k; ++xi) {
                    const uint8_t* restrict row = x + ((c * H + yo * k + dy) * W + xi) * steps;
                    uint16_t* restrict s = sums + (xi / k * C + c) * steps;
                    for (int64_t t = 0; t < steps; ++t) s[t] += row[t];
                }
        for (int64_t j = 0; j < row_n; ++j) {
            const int64_t i = yo * row_n + j;
            const uint16_t* restrict s = sums + j * steps;
            int32_t U = u[i], V = v[i];
            for (int64_t t = 0; t < steps; ++t) {
                const int32_t A = w0 * (int32_t)s[t];
                U = A * 128 + (kc != 0 ? rstz32(U, kc) : 0);
                V = U - L->bias[i] + rstz32(V, kv);
                if (V > th) { V = 0; bits[t * words + (i >> 6)] |= (uint64_t)1 << (i & 63); ++count; }
            }
            if (kc != 0) u[i] = U;
            v[i] = V;
        }
    }
    free(sums);
    return count;
}

#ifdef SNN_AVX512
/* rstz32 on 16 lanes; |x| < 2^19 (the usual case) needs one product: |x| keep < 2^31 */
AVX512 static inline __m512i rstz_avx512(__m512i x, __m512i k) {
    const __m512i a = _mm512_abs_epi32(x);
    const __m512i r = _mm512_cmpgt_epi32_mask(a, _mm512_set1_epi32((1 << 19) - 1))
        ? _mm512_add_epi32(_mm512_mullo_epi32(_mm512_srai_epi32(a, 12), k),
                           _mm512_srai_epi32(_mm512_mullo_epi32(_mm512_and_si512(a, _mm512_set1_epi32(4095)), k), 12))
        : _mm512_srai_epi32(_mm512_mullo_epi32(a, k), 12);
    return _mm512_mask_sub_epi32(r, _mm512_cmplt_epi32_mask(x, _mm512_setzero_si512()), _mm512_setzero_si512(), r);
}

/* The same with 32-step blocks: sums[block][j][32] (one vector per output and block); then for
   each tile of 32 neurons, block by block, the 32 x 32 tile is transposed in registers (5 rounds
   of pairwise block swaps; round b exchanges bit b of the row and column indices) and its 32
   neurons step through the block's 32 steps, their states in registers. */
AVX512 static int64_t layer0_avx512(const layer_t* L, const uint8_t* x, int64_t steps, int64_t b, uint64_t* bits,
                                    int64_t words, int64_t yo_lo, int64_t yo_hi) {
    const int64_t C = L->out_c, ow = L->out_w, k = L->k, H = L->in_h, W = L->in_w, n0 = layer_n(L);
    /* a block holds rows32 + 1 vectors: the spare one keeps consecutive blocks off a 4 KiB stride,
       which would map them all to one L1 set */
    const int64_t row_n = ow * C, nb = (steps + 31) / 32, rows32 = (row_n + 31) / 32 * 32, bstride = (rows32 + 1) * 32;
    const int kc = L->keep_c != 0;
    const __m512i vkc = _mm512_set1_epi32((int32_t)L->keep_c), vkv = _mm512_set1_epi32((int32_t)L->keep_v);
    const __m512i th = _mm512_set1_epi32((int32_t)L->theta), w0 = _mm512_set1_epi32((int32_t)L->pool_w);
    const __m512i zero = _mm512_setzero_si512();
    int32_t* u = L->u + b * n0;
    int32_t* v = L->v + b * n0;
    uint16_t* sums = (uint16_t*)aligned_alloc(64, nb * bstride * sizeof(uint16_t));
    __m512i lo_idx[5], hi_idx[5];
    for (int r = 0; r < 5; ++r) {
        const int bit = 1 << r;
        uint16_t lo[32], hi[32];
        for (int p = 0; p < 32; ++p) {
            lo[p] = (uint16_t)((p & bit) ? 32 + p - bit : p);
            hi[p] = (uint16_t)((p & bit) ? 32 + p : p + bit);
        }
        lo_idx[r] = _mm512_loadu_si512(lo);
        hi_idx[r] = _mm512_loadu_si512(hi);
    }
    const __mmask32 tail = steps % 32 ? (__mmask32)((1u << (steps % 32)) - 1) : (__mmask32)0xFFFFFFFFu;
    int64_t count = 0;
    for (int64_t yo = yo_lo; yo < yo_hi; ++yo) {
        if (row_n < rows32) memset(sums, 0, nb * bstride * sizeof(uint16_t));  /* unused tile rows */
        for (int64_t c = 0; c < C; ++c)
            for (int64_t dy = 0; dy < k; ++dy)
                for (int64_t xi = 0; xi < ow * k; ++xi) {
                    const uint8_t* row = x + ((c * H + yo * k + dy) * W + xi) * steps;
                    uint16_t* s = sums + (xi / k * C + c) * 32;
                    const int first = dy == 0 && xi % k == 0;  /* the first of the output's k*k rows */
                    for (int64_t blk = 0; blk < nb; ++blk) {
                        const __mmask32 m = blk + 1 < nb ? (__mmask32)0xFFFFFFFFu : tail;
                        const __m512i in = _mm512_cvtepu8_epi16(_mm256_maskz_loadu_epi8(m, row + 32 * blk));
                        uint16_t* d = s + blk * bstride;
                        _mm512_store_si512(d, first ? in : _mm512_add_epi16(_mm512_load_si512(d), in));
                    }
                }
        for (int64_t j0 = 0; j0 < row_n; j0 += 32) {
            const int64_t i0 = yo * row_n + j0, nl = row_n - j0 < 32 ? row_n - j0 : 32;
            const __mmask32 cols = nl == 32 ? (__mmask32)0xFFFFFFFFu : (__mmask32)((1u << nl) - 1);
            const __mmask16 m0 = (__mmask16)cols, m1 = (__mmask16)(cols >> 16);
            __m512i U0 = _mm512_maskz_loadu_epi32(m0, u + i0), U1 = _mm512_maskz_loadu_epi32(m1, u + i0 + 16);
            __m512i V0 = _mm512_maskz_loadu_epi32(m0, v + i0), V1 = _mm512_maskz_loadu_epi32(m1, v + i0 + 16);
            const __m512i B0 = _mm512_maskz_loadu_epi32(m0, L->bias + i0), B1 = _mm512_maskz_loadu_epi32(m1, L->bias + i0 + 16);
            uint64_t* word = bits + (i0 >> 6);
            const int sh = (int)(i0 & 63);
            for (int64_t blk = 0; blk < nb; ++blk) {
                const int64_t nt = blk + 1 < nb ? 32 : steps - 32 * blk;
                __m512i* r = (__m512i*)(sums + blk * bstride + j0 * 32);  /* the tile, transposed in place */
                for (int lev = 0; lev < 5; ++lev) {
                    const int bit = 1 << lev;
                    for (int i = 0; i < 32; ++i) {
                        if (i & bit) continue;
                        const __m512i a = r[i], bb = r[i + bit];
                        r[i] = _mm512_permutex2var_epi16(a, lo_idx[lev], bb);
                        r[i + bit] = _mm512_permutex2var_epi16(a, hi_idx[lev], bb);
                    }
                }
                for (int64_t t = 0; t < nt; ++t) {  /* r[t]: the 32 neurons' input sums at step 32 blk + t */
                    const __m512i A0 = _mm512_slli_epi32(_mm512_mullo_epi32(w0, _mm512_cvtepu16_epi32(_mm512_castsi512_si256(r[t]))), 7);
                    const __m512i A1 = _mm512_slli_epi32(_mm512_mullo_epi32(w0, _mm512_cvtepu16_epi32(_mm512_extracti64x4_epi64(r[t], 1))), 7);
                    if (kc) {
                        U0 = _mm512_add_epi32(A0, rstz_avx512(U0, vkc));
                        U1 = _mm512_add_epi32(A1, rstz_avx512(U1, vkc));
                    } else { U0 = A0; U1 = A1; }
                    V0 = _mm512_add_epi32(_mm512_sub_epi32(U0, B0), rstz_avx512(V0, vkv));
                    V1 = _mm512_add_epi32(_mm512_sub_epi32(U1, B1), rstz_avx512(V1, vkv));
                    const __mmask16 f0 = _mm512_mask_cmpgt_epi32_mask(m0, V0, th), f1 = _mm512_mask_cmpgt_epi32_mask(m1, V1, th);
                    V0 = _mm512_mask_mov_epi32(V0, f0, zero);
                    V1 = _mm512_mask_mov_epi32(V1, f1, zero);
                    const uint64_t f = (uint64_t)f0 | (uint64_t)f1 << 16;
                    if (f) {
                        uint64_t* w = word + (32 * blk + t) * words;
                        w[0] |= f << sh;
                        if (sh > 32) w[1] |= f >> (64 - sh);
                        count += __builtin_popcountll(f);
                    }
                }
            }
            if (kc) { _mm512_mask_storeu_epi32(u + i0, m0, U0); _mm512_mask_storeu_epi32(u + i0 + 16, m1, U1); }
            _mm512_mask_storeu_epi32(v + i0, m0, V0);
            _mm512_mask_storeu_epi32(v + i0 + 16, m1, V1);
        }
    }
    free(sums);
    return count;
}
#endif

static int64_t layer0_run(const layer_t* L, const uint8_t* x, int64_t steps, int64_t b, uint64_t* bits, int64_t words,
                          int64_t yo_lo, int64_t yo_hi) {
#ifdef SNN_AVX512
    return layer0_avx512(L, x, steps, b, bits, words, yo_lo, yo_hi);
#endif
    return layer0_generic(L, x, steps, b, bits, words, yo_lo, yo_hi);
}

/* the ids of the bits set in one bitmap row (ascending) */
static int64_t bits_to_ids(const uint64_t* row, int64_t words, int32_t* ids) {
    int64_t ns = 0;
    for (int64_t w = 0; w < words; ++w)
        for (uint64_t m = row[w]; m; m &= m - 1) ids[ns++] = (int32_t)(64 * w + __builtin_ctzll(m));
    return ns;
}

/* After a call: layer 0's last spike list into its ring (layer 1 reads it at the next call's
   first step) and its spike count. */
static void layer0_finish(layer_t* L, int64_t b, int64_t tg_last, const uint64_t* last_row, int64_t words, int64_t count) {
    const int64_t slot = tg_last % L->ring;
    L->nspk[b * L->ring + slot] = bits_to_ids(last_row, words, spk_slot(L, b, slot));
    L->count[b] += count;
}

/* input events of one sample in CSR by local step: ids [off[t], off[t+1]) */
typedef struct { int64_t* off; int32_t* id; uint8_t* cnt; } csr_t;

/* rows [r0, r1) of a time-last uint8 sample x[n_in][steps] -> CSR by step (ids ascending) */
static void build_csr(const uint8_t* x, int64_t steps, int64_t r0, int64_t r1, csr_t* out) {
    int64_t cap = 1024, ne = 0;
    int32_t* id = (int32_t*)malloc(cap * sizeof(int32_t));
    int32_t* tt = (int32_t*)malloc(cap * sizeof(int32_t));
    uint8_t* cn = (uint8_t*)malloc(cap);
    for (int64_t r = r0; r < r1; ++r) {
        const uint8_t* row = x + r * steps;
        for (int64_t t = 0; t < steps; t += 8) {
            uint64_t word = 0;
            if (t + 8 <= steps) memcpy(&word, row + t, 8);
            else for (int64_t q = t; q < steps; ++q) word |= (uint64_t)row[q] << (8 * (q - t));
            if (!word) continue;
            /* high bit of every nonzero byte */
            uint64_t mask = (((word & 0x7f7f7f7f7f7f7f7fULL) + 0x7f7f7f7f7f7f7f7fULL) | word) & 0x8080808080808080ULL;
            if (ne + 8 > cap) {
                cap *= 2;
                id = (int32_t*)realloc(id, cap * sizeof(int32_t));
                tt = (int32_t*)realloc(tt, cap * sizeof(int32_t));
                cn = (uint8_t*)realloc(cn, cap);
            }
            while (mask) {
                const int64_t q = t + (__builtin_ctzll(mask) >> 3);
                id[ne] = (int32_t)r; tt[ne] = (int32_t)q; cn[ne++] = row[q];
                mask &= mask - 1;
            }
        }
    }
    out->off = (int64_t*)calloc(steps + 1, sizeof(int64_t));
    for (int64_t j = 0; j < ne; ++j) out->off[tt[j] + 1]++;
    for (int64_t t = 0; t < steps; ++t) out->off[t + 1] += out->off[t];
    int64_t* pos = (int64_t*)malloc((steps + 1) * sizeof(int64_t));
    memcpy(pos, out->off, (steps + 1) * sizeof(int64_t));
    out->id = (int32_t*)malloc((ne ? ne : 1) * sizeof(int32_t));
    out->cnt = (uint8_t*)malloc(ne ? ne : 1);
    for (int64_t j = 0; j < ne; ++j) { const int64_t q = pos[tt[j]]++; out->id[q] = id[j]; out->cnt[q] = cn[j]; }
    free(pos); free(id); free(tt); free(cn);
}

static void free_csr(csr_t* c) { free(c->off); free(c->id); free(c->cnt); }

/* bits: layer 0's spike bitmap of this call (layer0_run), or NULL: layer 0 then steps like the
   others, on the CSR input `in`; ids: scratch for one step's layer-0 spike list */
static void layer_step(layer_t* layers, int64_t l, int64_t b, int64_t tg, const csr_t* in, int64_t nparts,
                       int64_t tl, uint8_t* fire, const uint64_t* bits, int64_t words, int32_t* ids) {
    layer_t* L = &layers[l];
    if (l == 0 && bits) return;  /* already run for the whole call */
    const int64_t n = layer_n(L), cur = tg % L->ring;
    void* acc_ = L->acc16 ? (void*)((int16_t*)L->acc + b * n) : (void*)(L->acc + b * n);
    if (l == 0) {
        for (int64_t p = 0; p < nparts; ++p) {
            const int64_t a = in[p].off[tl], e = in[p].off[tl + 1];
            scatter(L, acc_, in[p].id + a, in[p].cnt + a, e - a);
        }
    } else if (l == 1 && bits && tl > 0) {
        scatter(L, acc_, ids, NULL, bits_to_ids(bits + (tl - 1) * words, words, ids));
    } else if (tg > 0) {
        const layer_t* P = &layers[l - 1];
        const int64_t prev = (tg - 1) % P->ring;
        scatter(L, acc_, spk_slot(P, b, prev), NULL, P->nspk[b * P->ring + prev]);
    }
    const int64_t ns = update(L, acc_, L->u + b * n, L->v + b * n, spk_slot(L, b, cur), fire);
    L->nspk[b * L->ring + cur] = ns;
    L->count[b] += ns;
}

static void emit(const layer_t* last, int64_t b, int64_t tg, int64_t tl, int64_t steps, float* ob) {
    /* the delayed output at step t is the last layer's spike list of step t - 1 */
    if (tg == 0) return;
    const int64_t prev = (tg - 1) % last->ring;
    const int32_t* sp = spk_slot(last, b, prev);
    for (int64_t j = 0; j < last->nspk[b * last->ring + prev]; ++j) ob[(int64_t)sp[j] * steps + tl] = 1.0f;
}

static void wait_until(volatile int64_t* counter, int64_t at_least) {
    int spins = 0;
    while (__atomic_load_n(counter, __ATOMIC_ACQUIRE) < at_least) {
        if (++spins > 64) { sched_yield(); spins = 0; }
    }
}

/* ---- event lists in (a camera's or a reader's (x, y, t, p) records), no dense tensor -------- */

/* The events of steps [0, steps) as (local step, raw input id (c H + y) W + x of the engine's
   channel-first input, count) and, where layer 0 is a sum pool, the id of the pool neuron the
   input feeds (pid; -1 past the last window): coordinates scaled x W' / W like the encoder (by
   lookup tables: no division per event), channel 1 for p > 0; "binary" keeps one per input and
   step, otherwise counts saturate at 255 (the dense input's uint8). Steps ascend (the records
   must be sorted by t: returns -1 if not; -2 for a coordinate outside the sensor). */
static int64_t map_events(const ev_list_t* ev, const layer_t* L0, int64_t steps, int32_t* st, int32_t* id,
                          int32_t* pid, uint8_t* cnt) {
    const int64_t H = L0->in_h, W = L0->in_w, n_in = L0->in_c * H * W, sw = ev->sensor_w, sh = ev->sensor_h;
    const int64_t k = L0->type == 0 ? L0->k : 1, ow = L0->out_w, oh = L0->out_h, C = L0->out_c;
    int32_t* last = (int32_t*)malloc(n_in * sizeof(int32_t));
    int64_t* at = (int64_t*)malloc(n_in * sizeof(int64_t));
    int32_t* xr = (int32_t*)malloc(2 * (sw + sh) * sizeof(int32_t));  /* raw column, row; pool column, row */
    int32_t *yr = xr + sw, *xo = yr + sh, *yo = xo + sw;
    for (int64_t x = 0; x < sw; ++x) { xr[x] = (int32_t)(x * W / sw); xo[x] = xr[x] / k < ow ? (int32_t)(xr[x] / k) : -1; }
    for (int64_t y = 0; y < sh; ++y) { yr[y] = (int32_t)(y * H / sh); yo[y] = yr[y] / k < oh ? (int32_t)(yr[y] / k) : -1; }
    for (int64_t i = 0; i < n_in; ++i) last[i] = -1;
    int64_t ne = 0, t_prev = INT64_MIN, s = 0, next = ev->t0_us + ev->dt_us;  /* step s covers [next - dt, next) */
    for (int64_t j = 0; j < ev->n; ++j) {
        const uint8_t* r = ev->base + j * ev->stride;
        uint16_t x, y; int64_t t; uint8_t p;
        memcpy(&x, r + ev->off_x, 2); memcpy(&y, r + ev->off_y, 2); memcpy(&t, r + ev->off_t, 8); p = r[ev->off_p];
        if (t < t_prev) { ne = -1; break; }
        t_prev = t;
        if (x >= sw || y >= sh) { ne = -2; break; }
        if (t < ev->t0_us) continue;
        while (t >= next && s < steps) { ++s; next += ev->dt_us; }
        if (s >= steps) continue;  /* (not break: the rest is still checked for order) */
        const int64_t c = p > 0, i = (c * H + yr[y]) * W + xr[x];
        if (last[i] == s) {
            if (!ev->binary && cnt[at[i]] < 255) cnt[at[i]]++;
            continue;
        }
        last[i] = (int32_t)s; at[i] = ne;
        st[ne] = (int32_t)s; id[ne] = (int32_t)i; cnt[ne] = 1;
        pid[ne++] = xo[x] < 0 || yo[y] < 0 ? -1 : (int32_t)(((int64_t)yo[y] * ow + xo[x]) * C + c);
    }
    free(last); free(at); free(xr);
    return ne;
}

/* The mapped events (steps ascending) -> the CSR by step that layer 0 steps on */
static void events_csr(const int32_t* st, const int32_t* id, const uint8_t* cnt, int64_t ne, int64_t steps,
                       csr_t* out) {
    out->off = (int64_t*)calloc(steps + 1, sizeof(int64_t));
    for (int64_t j = 0; j < ne; ++j) out->off[st[j] + 1]++;
    for (int64_t t = 0; t < steps; ++t) out->off[t + 1] += out->off[t];
    out->id = (int32_t*)malloc((ne ? ne : 1) * sizeof(int32_t));
    out->cnt = (uint8_t*)malloc(ne ? ne : 1);
    memcpy(out->id, id, ne * sizeof(int32_t));
    memcpy(out->cnt, cnt, ne);
}

/* Layer 0 (a sum pool that runs ahead) from the mapped events, its neurons [i_lo, i_hi) only
   (i_lo on a 64-neuron word boundary: callers split the work so that no two threads write one
   word): the events are summed into its pool time-major, sums[step][neuron], then those
   neurons step through time (a vector loop over the neurons of a step), their spikes packed
   into the bitmap that layer 1 reads. Returns the number of spikes. */
static int64_t layer0_events(const layer_t* L, const int32_t* st, const int32_t* pid, const uint8_t* cnt, int64_t ne,
                             int64_t steps, int64_t b, uint64_t* bits, int64_t words, int64_t i_lo, int64_t i_hi) {
    const int64_t n0 = layer_n(L), m = i_hi - i_lo;
    if (m <= 0) return 0;
    const int32_t w0 = (int32_t)L->pool_w, kc = (int32_t)L->keep_c, kv = (int32_t)L->keep_v, th = (int32_t)L->theta;
    uint16_t* sums = (uint16_t*)calloc(steps * m, sizeof(uint16_t));
    for (int64_t j = 0; j < ne; ++j)
        if (pid[j] >= i_lo && pid[j] < i_hi) sums[st[j] * m + pid[j] - i_lo] += cnt[j];
    int32_t* restrict u = L->u + b * n0 + i_lo;
    int32_t* restrict v = L->v + b * n0 + i_lo;
    const int32_t* restrict bias = L->bias + i_lo;
    const int64_t wlo = i_lo / 64, whi = (i_hi + 63) / 64;
    uint8_t* fire = (uint8_t*)calloc((whi - wlo) * 64, 1);
    int64_t count = 0;
    for (int64_t t = 0; t < steps; ++t) {
        const uint16_t* restrict s = sums + t * m;
        for (int64_t i = 0; i < m; ++i) {
            const int32_t U = w0 * (int32_t)s[i] * 128 + (kc != 0 ? rstz32(u[i], kc) : 0);
            if (kc != 0) u[i] = U;
            const int32_t V = U - bias[i] + rstz32(v[i], kv);
            const int32_t f = V > th;
            v[i] = f ? 0 : V;
            fire[i] = (uint8_t)f;
        }
        uint64_t* row = bits + t * words;
        for (int64_t w = wlo; w < whi; ++w) {
            uint64_t word = 0;
            for (int q = 0; q < 8; ++q) {
                uint64_t mbits; memcpy(&mbits, fire + 64 * (w - wlo) + 8 * q, 8);
#ifdef SNN_AVX2
                word |= _pext_u64(mbits, 0x0101010101010101ULL) << (8 * q);
#else
                word |= ((mbits * 0x0102040810204080ULL) >> 56) << (8 * q);
#endif
            }
            row[w] = word;
            count += __builtin_popcountll(word);
        }
    }
    free(fire); free(sums);
    return count;
}

/* Whether layer 0 runs ahead of the others (layer0_run): a sum pool with stride = kernel on the
   raw channel-first input whose k*k inputs of 0..255 fit the uint16 sums. */
int64_t snn_event_layer0_ahead(const layer_t* layers) {
    const layer_t* L = &layers[0];
    return L->type == 0 && L->in_cf && L->k * L->k * 255 <= 65535;
}

/* The first output row of part s of nt of layer 0's rows: a row whose first neuron starts a
   bitmap word (parts never share a word; a part may be empty). */
static int64_t layer0_part(const layer_t* L, int64_t s, int64_t nt) {
    const int64_t oh = L->out_h, row_n = L->out_w * L->out_c;
    if (s >= nt) return oh;
    int64_t yo = oh * s / nt;
    while (yo < oh && (yo * row_n) % 64) ++yo;
    return yo;
}

/* mapped events (map_events) of a one-sample call */
typedef struct { const int32_t* st; const int32_t* id; const int32_t* pid; const uint8_t* cnt; int64_t n; } ev_mapped_t;

/* layer 0's input of sample b, rows [r0, r1) of n_in: from the dense x, or (ev) the event list's
   CSR for the first part and empty ones for the others */
static void input_csr(const uint8_t* x, const ev_mapped_t* ev, int64_t b, int64_t n_in, int64_t steps, int64_t r0,
                      int64_t r1, int first, csr_t* out) {
    if (!ev) { build_csr(x + b * n_in * steps, steps, r0, r1, out); return; }
    events_csr(ev->st, ev->id, ev->cnt, first ? ev->n : 0, steps, out);
}

static void event_run(layer_t* layers, int64_t n_layers, const uint8_t* x, const ev_mapped_t* ev, int64_t batch,
                      int64_t steps, int64_t n_in, int64_t t0, float* out, int64_t nthreads) {
    const layer_t* last = &layers[n_layers - 1];
    const int64_t K = layer_n(last);
    int64_t nmax = 0, nstages = 1;
    for (int64_t l = 0; l < n_layers; ++l) {
        if (layer_n(&layers[l]) > nmax) nmax = layer_n(&layers[l]);
        if (layers[l].stage + 1 > nstages) nstages = layers[l].stage + 1;
    }
    if (nthreads < 1) nthreads = 1;
    const int ahead = snn_event_layer0_ahead(layers) != 0;
    layer_t* L0 = &layers[0];
    const int64_t n0 = layer_n(L0), oh0 = L0->out_h, words = (n0 + 63) / 64 + 1;  /* +1: a tile's bits may spill over */
    if (batch >= nthreads || nthreads == 1 || nstages == 1) {
        const int64_t nt = batch < nthreads ? batch : nthreads;
        _Pragma("omp parallel for schedule(dynamic) num_threads(nt)")
        for (int64_t b = 0; b < batch; ++b) {
            uint8_t* fire = (uint8_t*)malloc(nmax + 8);
            int32_t* ids = (int32_t*)malloc(n0 * sizeof(int32_t));
            csr_t in = {NULL, NULL, NULL};
            uint64_t* bits = ahead ? (uint64_t*)calloc(steps * words, sizeof(uint64_t)) : NULL;
            int64_t c0 = 0;
            if (ahead && ev) c0 = layer0_events(L0, ev->st, ev->pid, ev->cnt, ev->n, steps, b, bits, words, 0, n0);
            else if (ahead) c0 = layer0_run(L0, x + b * n_in * steps, steps, b, bits, words, 0, oh0);
            else input_csr(x, ev, b, n_in, steps, 0, n_in, 1, &in);
            float* ob = out + b * K * steps;
            for (int64_t tl = 0; tl < steps; ++tl) {
                const int64_t tg = t0 + tl;
                emit(last, b, tg, tl, steps, ob);
                for (int64_t l = 0; l < n_layers; ++l) layer_step(layers, l, b, tg, &in, 1, tl, fire, bits, words, ids);
            }
            if (ahead) layer0_finish(L0, b, t0 + steps - 1, bits + (steps - 1) * words, words, c0);
            else free_csr(&in);
            free(bits); free(ids); free(fire);
        }
        return;
    }
    /* pipelined stages: stage s may run step t once stage s-1 finished step t-1, and must not
       overwrite a ring slot stage s+1 has still to read (ring of its last layer) */
    csr_t* parts = (csr_t*)malloc(nstages * sizeof(csr_t));
    int64_t* done = (int64_t*)calloc(nstages * 8, sizeof(int64_t));  /* one cache line each */
    int64_t* lo = (int64_t*)malloc(nstages * sizeof(int64_t));
    int64_t* hi = (int64_t*)malloc(nstages * sizeof(int64_t));
    for (int64_t s = 0; s < nstages; ++s) { lo[s] = n_layers; hi[s] = -1; }
    for (int64_t l = 0; l < n_layers; ++l) {
        const int64_t s = layers[l].stage;
        if (l < lo[s]) lo[s] = l;
        if (l > hi[s]) hi[s] = l;
    }
    uint64_t* bits = ahead ? (uint64_t*)malloc(steps * words * sizeof(uint64_t)) : NULL;
    int32_t* ids = (int32_t*)malloc(n0 * sizeof(int32_t));  /* used by layer 1's stage only */
    for (int64_t b = 0; b < batch; ++b) {
        for (int64_t s = 0; s < nstages; ++s) done[s * 8] = 0;
        if (ahead) memset(bits, 0, steps * words * sizeof(uint64_t));
        int64_t c0 = 0;
        _Pragma("omp parallel num_threads(nstages) reduction(+:c0)")
        {
            const int64_t s = omp_get_thread_num(), nt = omp_get_num_threads();
            uint8_t* fire = (uint8_t*)malloc(nmax + 8);
            const int64_t row_n = L0->out_w * L0->out_c;
            if (ahead && ev) c0 += layer0_events(L0, ev->st, ev->pid, ev->cnt, ev->n, steps, b, bits, words,
                                                 layer0_part(L0, s, nt) * row_n, layer0_part(L0, s + 1, nt) * row_n);
            else if (ahead) c0 += layer0_run(L0, x + b * n_in * steps, steps, b, bits, words,
                                             layer0_part(L0, s, nt), layer0_part(L0, s + 1, nt));
            else if (!ahead) input_csr(x, ev, b, n_in, steps, n_in * s / nt, n_in * (s + 1) / nt, s == 0, &parts[s]);
            _Pragma("omp barrier")
            if (nt == nstages) {
                float* ob = out + b * K * steps;
                const int64_t out_ring = hi[s] >= 0 ? layers[hi[s]].ring : 2;
                for (int64_t tl = 0; tl < steps; ++tl) {
                    const int64_t tg = t0 + tl;
                    if (s > 0) wait_until(&done[(s - 1) * 8], tl);
                    if (s + 1 < nstages) wait_until(&done[(s + 1) * 8], tl - out_ring + 2);
                    for (int64_t l = lo[s]; l <= hi[s]; ++l) {
                        if (l == n_layers - 1) emit(last, b, tg, tl, steps, ob);
                        layer_step(layers, l, b, tg, parts, nt, tl, fire, bits, words, ids);
                    }
                    __atomic_store_n(&done[s * 8], tl + 1, __ATOMIC_RELEASE);
                }
            } else if (s == 0) {  /* got fewer threads than stages: run the sample serially */
                float* ob = out + b * K * steps;
                for (int64_t tl = 0; tl < steps; ++tl) {
                    const int64_t tg = t0 + tl;
                    emit(last, b, tg, tl, steps, ob);
                    for (int64_t l = 0; l < n_layers; ++l) layer_step(layers, l, b, tg, parts, nt, tl, fire, bits, words, ids);
                }
            }
            _Pragma("omp barrier")
            free(fire);
            if (!ahead) free_csr(&parts[s]);
        }
        if (ahead) layer0_finish(L0, b, t0 + steps - 1, bits + (steps - 1) * words, words, c0);
    }
    free(parts); free(done); free(lo); free(hi); free(bits); free(ids);
}

/* x: [B][n_in][steps] uint8 counts, time-last (the model's (N, C, H, W, T) layout); t0: global
   index of the first step; out: [B][K][steps] float, zeroed by the caller. */
void snn_event_run(layer_t* layers, int64_t n_layers, const uint8_t* x, int64_t batch, int64_t steps,
                   int64_t n_in, int64_t t0, float* out, int64_t nthreads) {
    event_run(layers, n_layers, x, NULL, batch, steps, n_in, t0, out, nthreads);
}

/* One sample given as an event list (ev_list_t: packed records sorted by t), binned on the fly
   into `steps` steps of dt_us from t0_us; the rest as snn_event_run. Returns the events used, or
   (nothing run) -1 when the records are not sorted by time, -2 for one outside the sensor. */
int64_t snn_event_run_list(layer_t* layers, int64_t n_layers, const ev_list_t* list, int64_t steps, int64_t t0,
                           float* out, int64_t nthreads) {
    const int64_t cap = list->n ? list->n : 1;
    int32_t* st = (int32_t*)malloc(cap * sizeof(int32_t));
    int32_t* id = (int32_t*)malloc(2 * cap * sizeof(int32_t));
    int32_t* pid = id + cap;
    uint8_t* cnt = (uint8_t*)malloc(cap);
    const int64_t ne = map_events(list, &layers[0], steps, st, id, pid, cnt);
    if (ne >= 0) {
        const ev_mapped_t ev = {st, id, pid, cnt, ne};
        const layer_t* L0 = &layers[0];
        event_run(layers, n_layers, NULL, &ev, 1, steps, L0->in_c * L0->in_h * L0->in_w, t0, out, nthreads);
    }
    free(st); free(id); free(cnt);
    return ne;
}
