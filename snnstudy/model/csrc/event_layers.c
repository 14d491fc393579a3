/* One step of one layer of the event engine (event.h): the scatter of its input spikes' weight
   rows into the synaptic input, and the update of every neuron (current, bias, voltage,
   threshold, reset) that writes the layer's spike list. Portable loops, and AVX-512 ones
   compiled in only for that level (the AVX2 ones are in event_avx2.c). */
#include "event.h"

static inline void add_i8(int32_t* restrict a, const int8_t* restrict w, int64_t n, int32_t c) {
    if (c == 1) for (int64_t o = 0; o < n; ++o) a[o] += w[o];
    else for (int64_t o = 0; o < n; ++o) a[o] += c * (int32_t)w[o];
}

static inline void add_i8_16(int16_t* restrict a, const int8_t* restrict w, int64_t n) {
    for (int64_t o = 0; o < n; ++o) a[o] = (int16_t)(a[o] + w[o]);
}


/* acc: int32_t*, or int16_t* when L->acc16 (then the inputs are spikes: cnt is NULL) */
void ev_scatter_portable(const layer_t* L, void* restrict acc_, const int32_t* idx, const uint8_t* cnt, int64_t ne) {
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
            if (narrow) ev_add_i16(a16 + at - r * astep, (const int16_t*)L->w + wo + r * wstep, len);
            else add_i8(acc + at - r * astep, (const int8_t*)L->w + wo + r * wstep, len, c);
        }
    }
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

#ifdef SNN_AVX512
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
    if (L->type == 0) { ev_scatter_portable(L, acc_, idx, cnt, ne); return; }
    if (L->type == 1 && L->acc16) {
        switch ((k * oc + 31) / 32) {
        case 1: conv16_1(L, a16, idx, ne); return;
        case 2: conv16_2(L, a16, idx, ne); return;
        case 3: conv16_3(L, a16, idx, ne); return;
        case 4: conv16_4(L, a16, idx, ne); return;
        default: ev_scatter_portable(L, acc_, idx, cnt, ne); return;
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
    /* channel-last: bias[i] = bias[i % out_c], so when out_c is a multiple of 16 the vector at i
       is the one at i % out_c, read from the first out_c values (cache-resident) instead of a
       stream as long as the layer */
    const int64_t bwrap = L->out_c % 16 == 0 ? L->out_c : 0;
    int64_t bo = 0;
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
        const __m512i V = _mm512_add_epi32(_mm512_sub_epi32(Vin, _mm512_loadu_si512(bias + (bwrap ? bo : i))),
                                           RSTZ(_mm512_loadu_si512(v + i), vkv));
        bo += 16;
        if (bo == bwrap) bo = 0;
        const __mmask16 fire = _mm512_cmpgt_epi32_mask(V, th);
        _mm512_storeu_si512(v + i, _mm512_mask_mov_epi32(V, fire, zero));
        _mm512_storeu_si512(spk + ns, _mm512_maskz_compress_epi32(fire, ids));
        ns += __builtin_popcount((unsigned)fire);
        ids = _mm512_add_epi32(ids, sixteen);
    }
#undef RSTZ
    for (; i < n; ++i)  /* tail: the portable arithmetic */
        if (ev_update_one(L, acc_, u, v, i)) spk[ns++] = (int32_t)i;
    return ns;
}
#endif

void ev_scatter(const layer_t* L, void* restrict acc, const int32_t* idx, const uint8_t* cnt, int64_t ne) {
#ifdef SNN_AVX512
    scatter_avx512(L, acc, idx, cnt, ne); return;
#elif defined(SNN_AVX2)
    ev_scatter_avx2(L, acc, idx, cnt, ne); return;
#endif
    ev_scatter_portable(L, acc, idx, cnt, ne);
}

int64_t ev_update(const layer_t* L, void* restrict acc, int32_t* restrict u, int32_t* restrict v,
                  int32_t* restrict spk, uint8_t* restrict fire) {
#ifdef SNN_AVX512
    (void)fire; return update_avx512(L, acc, u, v, spk);
#elif defined(SNN_AVX2)
    (void)fire; return ev_update_avx2(L, acc, u, v, spk);
#endif
    return update_generic(L, acc, u, v, spk, fire);
}
