/* The event engine's AVX2 kernels (event.h), compiled in only at the avx2 level: the three
   paths of a layer step the compiler does not vectorize well from the portable loops, in 256-bit
   lanes. A dense layer's weight rows summed in registers over the step's spikes; a conv's tap
   rows of a length fixed at compile time; the neuron update writing its spike list without a
   branch per neuron. The rest runs the portable loops. The same integer arithmetic, so the same
   spikes (integer sums do not depend on their order). */
#include "event.h"

#ifdef SNN_AVX2

/* for each 8-bit fire mask: the lanes set in it, one per byte, ascending (the AVX2 stand-in for
   AVX-512's compress) */
static uint64_t lane_ids[256];

__attribute__((constructor)) static void fill_lane_ids(void) {
    for (int m = 0; m < 256; ++m) {
        uint64_t w = 0;
        int n = 0;
        for (int b = 0; b < 8; ++b)
            if (m >> b & 1) w |= (uint64_t)b << (8 * n++);
        lane_ids[m] = w;
    }
}

/* rstz32 on 8 lanes; |x| < 2^19 (the usual case) needs one product: |x| keep < 2^31 */
static inline __m256i rstz_avx2(__m256i x, __m256i keep) {
    const __m256i a = _mm256_abs_epi32(x);
    __m256i r;
    if (_mm256_movemask_epi8(_mm256_cmpgt_epi32(a, _mm256_set1_epi32((1 << 19) - 1))))
        r = _mm256_add_epi32(_mm256_mullo_epi32(_mm256_srai_epi32(a, 12), keep),
                             _mm256_srai_epi32(_mm256_mullo_epi32(_mm256_and_si256(a, _mm256_set1_epi32(4095)), keep), 12));
    else
        r = _mm256_srai_epi32(_mm256_mullo_epi32(a, keep), 12);
    return _mm256_sign_epi32(r, x);  /* r is 0 where x is */
}

/* 8 neurons [i, i + 8) with bias vector `b`: their update, the fire lanes' ids looked up from
   their mask (plus `base`, i in every lane) and stored whole, the list end moved by the
   popcount (the store stays inside the slot: ns <= i). Returns the new list end. */
static inline __attribute__((always_inline)) int64_t update8(
        int narrow, int kc_on, int16_t* restrict a16, int32_t* restrict acc, int32_t* restrict u, int32_t* restrict v,
        int32_t* restrict spk, int64_t i, __m256i base, __m256i b, __m256i vkc, __m256i vkv, __m256i th, int64_t ns) {
    __m256i A;
    if (narrow) {
        A = _mm256_cvtepi16_epi32(_mm_loadu_si128((const __m128i*)(a16 + i)));
        _mm_storeu_si128((__m128i*)(a16 + i), _mm_setzero_si128());
    } else {
        A = _mm256_loadu_si256((const __m256i*)(acc + i));
        _mm256_storeu_si256((__m256i*)(acc + i), _mm256_setzero_si256());
    }
    __m256i U = _mm256_slli_epi32(A, 7);
    if (kc_on) {
        U = _mm256_add_epi32(U, rstz_avx2(_mm256_loadu_si256((const __m256i*)(u + i)), vkc));
        _mm256_storeu_si256((__m256i*)(u + i), U);
    }
    const __m256i V = _mm256_add_epi32(_mm256_sub_epi32(U, b), rstz_avx2(_mm256_loadu_si256((const __m256i*)(v + i)), vkv));
    const __m256i fire = _mm256_cmpgt_epi32(V, th);
    _mm256_storeu_si256((__m256i*)(v + i), _mm256_andnot_si256(fire, V));
    const int m = _mm256_movemask_ps(_mm256_castsi256_ps(fire));
    const __m256i ids = _mm256_add_epi32(_mm256_cvtepu8_epi32(_mm_loadl_epi64((const __m128i*)(lane_ids + m))), base);
    _mm256_storeu_si256((__m256i*)(spk + ns), ids);
    return ns + __builtin_popcount((unsigned)m);
}

/* Neurons from *i_ on, 8 per vector: with nb > 0 the bias repeats every nb vectors (out_c = 8 nb,
   channel-last) and stays in registers, the loop unrolled by nb; with nb = 0 it is read per
   neuron. narrow, kc_on and nb are constants where this is inlined. */
static inline __attribute__((always_inline)) int64_t update_run(
        int narrow, int kc_on, int nb, const layer_t* L, void* restrict acc_, int32_t* restrict u,
        int32_t* restrict v, int32_t* restrict spk, int64_t* i_, int64_t ns) {
    const int64_t n = layer_n(L);
    int16_t* a16 = (int16_t*)acc_;
    int32_t* acc = (int32_t*)acc_;
    const __m256i vkc = _mm256_set1_epi32((int32_t)L->keep_c), vkv = _mm256_set1_epi32((int32_t)L->keep_v);
    const __m256i th = _mm256_set1_epi32((int32_t)L->theta);
    const __m256i eight = _mm256_set1_epi32(8);
    int64_t i = *i_;
    __m256i base = _mm256_set1_epi32((int32_t)i);
    if (nb > 0) {
        __m256i bv[4];
        for (int q = 0; q < nb; ++q) bv[q] = _mm256_loadu_si256((const __m256i*)(L->bias + 8 * q));
        for (; i + 8 * nb <= n; i += 8 * nb)
            for (int q = 0; q < nb; ++q) {
                ns = update8(narrow, kc_on, a16, acc, u, v, spk, i + 8 * q, base, bv[q], vkc, vkv, th, ns);
                base = _mm256_add_epi32(base, eight);
            }
    }
    for (; i + 8 <= n; i += 8, base = _mm256_add_epi32(base, eight))
        ns = update8(narrow, kc_on, a16, acc, u, v, spk, i, base, _mm256_loadu_si256((const __m256i*)(L->bias + i)),
                     vkc, vkv, th, ns);
    *i_ = i;
    return ns;
}

/* The layer's update. A conv or pool layer's bias is one per channel, repeated (channel-last):
   with 8, 16 or 32 channels, in registers (the common exact-mode case, int16 accumulators and no
   current memory, specialized); the last neurons past whole vectors by the portable step. */
int64_t ev_update_avx2(const layer_t* L, void* restrict acc_, int32_t* restrict u, int32_t* restrict v,
                       int32_t* restrict spk) {
    const int64_t n = layer_n(L), oc = L->out_c;
    const int nb = oc == 8 ? 1 : oc == 16 ? 2 : oc == 32 ? 4 : 0;
    int64_t i = 0, ns = 0;
    if (L->acc16 && L->keep_c == 0) {
        switch (nb) {
        case 1: ns = update_run(1, 0, 1, L, acc_, u, v, spk, &i, 0); break;
        case 2: ns = update_run(1, 0, 2, L, acc_, u, v, spk, &i, 0); break;
        case 4: ns = update_run(1, 0, 4, L, acc_, u, v, spk, &i, 0); break;
        default: ns = update_run(1, 0, 0, L, acc_, u, v, spk, &i, 0);
        }
    } else if (L->acc16) {
        ns = update_run(1, 1, 0, L, acc_, u, v, spk, &i, 0);
    } else {
        ns = L->keep_c == 0 ? update_run(0, 0, 0, L, acc_, u, v, spk, &i, 0) : update_run(0, 1, 0, L, acc_, u, v, spk, &i, 0);
    }
    for (; i < n; ++i)
        if (ev_update_one(L, acc_, u, v, i)) spk[ns++] = (int32_t)i;
    return ns;
}

/* Conv into int16 lanes whose full tap row (k out_c outputs) is NV vectors of 16 and a scalar
   rest: the interior inputs (all k columns inside) run a body fixed at compile time per row;
   border inputs take the general row. */
#define DEFINE_CONV16(NV)                                                                        \
static void conv16_##NV(const layer_t* L, int16_t* restrict a16, const int32_t* idx, int64_t ne) { \
    const int64_t oc = L->out_c, k = L->k, astep = L->out_w * oc, wstep = k * oc;                \
    const int16_t* restrict wt = (const int16_t*)L->w;                                          \
    const int32_t* map = L->map;                                                                \
    for (int64_t j = 0; j < ne; ++j) {                                                          \
        const int32_t* m = map + 4 * (int64_t)idx[j];                                           \
        const int64_t rows = m[2], len = m[3];                                                  \
        int16_t* a = a16 + m[0];                                                                \
        const int16_t* w = wt + m[1];                                                           \
        if (len != wstep) {                                                                     \
            for (int64_t r = 0; r < rows; ++r, a -= astep, w += wstep) ev_add_i16(a, w, len);      \
            continue;                                                                           \
        }                                                                                       \
        for (int64_t r = 0; r < rows; ++r, a -= astep, w += wstep) {                            \
            _Pragma("GCC unroll 8") for (int q = 0; q < NV; ++q)                                \
                _mm256_storeu_si256((__m256i*)(a + 16 * q), _mm256_add_epi16(                   \
                    _mm256_loadu_si256((const __m256i*)(a + 16 * q)),                           \
                    _mm256_loadu_si256((const __m256i*)(w + 16 * q))));                         \
            if (wstep > 16 * NV) ev_add_i16(a + 16 * NV, w + 16 * NV, wstep - 16 * NV);            \
        }                                                                                       \
    }                                                                                           \
}
DEFINE_CONV16(1)
DEFINE_CONV16(2)
DEFINE_CONV16(3)
DEFINE_CONV16(4)
DEFINE_CONV16(5)
DEFINE_CONV16(6)
DEFINE_CONV16(7)
DEFINE_CONV16(8)

/* A dense layer's outputs [o0, o0 + NV vectors) summed over all the step's spikes in registers,
   then added to acc once: no read-modify-write of acc per spike. Int32 lanes (8 a vector) or,
   with acc16, int16 lanes (16: the exact step total fits int16, so the wrapping partial sums
   still end exact). */
#define DEFINE_DENSE(NV)                                                                         \
static void dense32_##NV(int32_t* restrict acc, const int8_t* restrict wt, int64_t oc, int64_t o0, \
                         const int32_t* idx, int64_t ne) {                                       \
    __m256i s[NV];                                                                               \
    _Pragma("GCC unroll 8") for (int q = 0; q < NV; ++q) s[q] = _mm256_setzero_si256();          \
    for (int64_t j = 0; j < ne; ++j) {                                                           \
        const int8_t* w = wt + (int64_t)idx[j] * oc + o0;                                        \
        if (j + 4 < ne) /* the rows are scattered over a large matrix: fetch ahead */            \
            _mm_prefetch((const char*)(wt + (int64_t)idx[j + 4] * oc + o0), _MM_HINT_T0);       \
        _Pragma("GCC unroll 8") for (int q = 0; q < NV; ++q)                                     \
            s[q] = _mm256_add_epi32(s[q], _mm256_cvtepi8_epi32(_mm_loadl_epi64((const __m128i*)(w + 8 * q)))); \
    }                                                                                            \
    _Pragma("GCC unroll 8") for (int q = 0; q < NV; ++q) {                                       \
        __m256i* a = (__m256i*)(acc + o0 + 8 * q);                                               \
        _mm256_storeu_si256(a, _mm256_add_epi32(_mm256_loadu_si256(a), s[q]));                   \
    }                                                                                            \
}                                                                                                \
static void dense16_##NV(int16_t* restrict acc, const int8_t* restrict wt, int64_t oc, int64_t o0, \
                         const int32_t* idx, int64_t ne) {                                       \
    __m256i s[NV];                                                                               \
    _Pragma("GCC unroll 8") for (int q = 0; q < NV; ++q) s[q] = _mm256_setzero_si256();          \
    for (int64_t j = 0; j < ne; ++j) {                                                           \
        const int8_t* w = wt + (int64_t)idx[j] * oc + o0;                                        \
        if (j + 4 < ne) {                                                                        \
            const char* p = (const char*)(wt + (int64_t)idx[j + 4] * oc + o0);                   \
            _Pragma("GCC unroll 8") for (int q = 0; q < (NV + 3) / 4; ++q) _mm_prefetch(p + 64 * q, _MM_HINT_T0); \
        }                                                                                        \
        _Pragma("GCC unroll 8") for (int q = 0; q < NV; ++q)                                     \
            s[q] = _mm256_add_epi16(s[q], _mm256_cvtepi8_epi16(_mm_loadu_si128((const __m128i*)(w + 16 * q)))); \
    }                                                                                            \
    _Pragma("GCC unroll 8") for (int q = 0; q < NV; ++q) {                                       \
        __m256i* a = (__m256i*)(acc + o0 + 16 * q);                                              \
        _mm256_storeu_si256(a, _mm256_add_epi16(_mm256_loadu_si256(a), s[q]));                   \
    }                                                                                            \
}
DEFINE_DENSE(1)
DEFINE_DENSE(2)
DEFINE_DENSE(4)
DEFINE_DENSE(8)

/* spike inputs (no counts) of a dense layer: the full vectors in runs of 8, 4, 2 or 1, then the
   outputs past the last full vector one by one */
static void dense_avx2(const layer_t* L, void* restrict acc_, const int32_t* idx, int64_t ne) {
    const int64_t oc = L->out_c, lanes = L->acc16 ? 16 : 8, full = oc / lanes;
    const int8_t* wt = (const int8_t*)L->w;
    int32_t* acc = (int32_t*)acc_;
    int16_t* a16 = (int16_t*)acc_;
    for (int64_t q = 0; q < full;) {
        const int64_t r = full - q;
        const int nv = r >= 8 ? 8 : r >= 4 ? 4 : r >= 2 ? 2 : 1;
        const int64_t o = q * lanes;
        if (L->acc16) {
            switch (nv) {
            case 8: dense16_8(a16, wt, oc, o, idx, ne); break;
            case 4: dense16_4(a16, wt, oc, o, idx, ne); break;
            case 2: dense16_2(a16, wt, oc, o, idx, ne); break;
            default: dense16_1(a16, wt, oc, o, idx, ne);
            }
        } else {
            switch (nv) {
            case 8: dense32_8(acc, wt, oc, o, idx, ne); break;
            case 4: dense32_4(acc, wt, oc, o, idx, ne); break;
            case 2: dense32_2(acc, wt, oc, o, idx, ne); break;
            default: dense32_1(acc, wt, oc, o, idx, ne);
            }
        }
        q += nv;
    }
    if (full * lanes == oc) return;
    for (int64_t j = 0; j < ne; ++j) {
        const int8_t* w = wt + (int64_t)idx[j] * oc;
        for (int64_t o = full * lanes; o < oc; ++o) {
            if (L->acc16) a16[o] = (int16_t)(a16[o] + w[o]);
            else acc[o] += w[o];
        }
    }
}

void ev_scatter_avx2(const layer_t* L, void* restrict acc, const int32_t* idx, const uint8_t* cnt, int64_t ne) {
    if (L->type == 2 && !cnt) { dense_avx2(L, acc, idx, ne); return; }
    if (L->type == 1 && L->acc16) {
        int16_t* a16 = (int16_t*)acc;
        switch (L->k * L->out_c / 16) {
        case 1: conv16_1(L, a16, idx, ne); return;
        case 2: conv16_2(L, a16, idx, ne); return;
        case 3: conv16_3(L, a16, idx, ne); return;
        case 4: conv16_4(L, a16, idx, ne); return;
        case 5: conv16_5(L, a16, idx, ne); return;
        case 6: conv16_6(L, a16, idx, ne); return;
        case 7: conv16_7(L, a16, idx, ne); return;
        case 8: conv16_8(L, a16, idx, ne); return;
        default: break;  /* rows under 16 or over 128 outputs */
        }
    }
    ev_scatter_portable(L, acc, idx, cnt, ne);
}

#endif
