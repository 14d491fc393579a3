/* Layer 0 of the event engine run ahead (event.h): a sum pool on the raw input, computed for all
   of a call's steps before the other layers, from the dense input or from mapped events; its
   spikes go to a bitmap that layer 1 reads. */
#include "event.h"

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
                        /* the next word only when bits land there: those neurons are this part's,
                           while a store of no bits would still rewrite a word that may be the next
                           part's, racing with its thread */
                        const uint64_t spill = sh > 32 ? f >> (64 - sh) : 0;
                        if (spill) w[1] |= spill;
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

int64_t ev_layer0_run(const layer_t* L, const uint8_t* x, int64_t steps, int64_t b, uint64_t* bits, int64_t words,
                      int64_t yo_lo, int64_t yo_hi) {
#ifdef SNN_AVX512
    return layer0_avx512(L, x, steps, b, bits, words, yo_lo, yo_hi);
#endif
    return layer0_generic(L, x, steps, b, bits, words, yo_lo, yo_hi);
}

/* After a call: layer 0's last spike list into its ring (layer 1 reads it at the next call's
   first step) and its spike count. */
void ev_layer0_finish(layer_t* L, int64_t b, int64_t tg_last, const uint64_t* last_row, int64_t words, int64_t count) {
    const int64_t slot = tg_last % L->ring;
    L->nspk[b * L->ring + slot] = bits_to_ids(last_row, words, spk_slot(L, b, slot));
    L->count[b] += count;
}

/* Neurons [i_lo, i_hi) of layer 0 (i_lo on a 64-neuron word boundary: callers split the work so
   that no two threads write one word) through steps [t_lo, t_hi), their input sums in
   sums[(t - t_lo) stride + i - i_lo]: a vector loop over the neurons of a step, their spikes
   packed into the bitmap rows bits[t] that layer 1 reads. fire: scratch of (i_hi - i_lo) bytes
   rounded up to whole words, zeroed. Returns the number of spikes. */
int64_t ev_layer0_steps(const layer_t* L, const uint16_t* sums, int64_t stride, int64_t t_lo, int64_t t_hi,
                        int64_t b, uint64_t* bits, int64_t words, int64_t i_lo, int64_t i_hi, uint8_t* fire) {
    const int64_t n0 = layer_n(L), m = i_hi - i_lo;
    const int32_t w0 = (int32_t)L->pool_w, kc = (int32_t)L->keep_c, kv = (int32_t)L->keep_v, th = (int32_t)L->theta;
    int32_t* restrict u = L->u + b * n0 + i_lo;
    int32_t* restrict v = L->v + b * n0 + i_lo;
    const int32_t* restrict bias = L->bias + i_lo;
    const int64_t wlo = i_lo / 64, whi = (i_hi + 63) / 64;
    int64_t count = 0;
    for (int64_t t = t_lo; t < t_hi; ++t) {
        const uint16_t* restrict s = sums + (t - t_lo) * stride;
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
#ifdef SNN_AVX2  /* the 0/1 bytes' low bit moved to the top, 32 at a time (not pext: microcoded on AMD Zen 1-2) */
            for (int q = 0; q < 2; ++q)
                word |= (uint64_t)(uint32_t)_mm256_movemask_epi8(_mm256_slli_epi16(
                    _mm256_loadu_si256((const __m256i*)(fire + 64 * (w - wlo) + 32 * q)), 7)) << (32 * q);
#else
            for (int q = 0; q < 8; ++q) {
                uint64_t mbits; memcpy(&mbits, fire + 64 * (w - wlo) + 8 * q, 8);
                word |= ((mbits * 0x0102040810204080ULL) >> 56) << (8 * q);
            }
#endif
            row[w] = word;
            count += __builtin_popcountll(word);
        }
    }
    return count;
}

/* Whether layer 0 runs ahead of the others (ev_layer0_run): a sum pool with stride = kernel on the
   raw channel-first input whose k*k inputs of 0..255 fit the uint16 sums. */
int64_t snn_event_layer0_ahead(const layer_t* layers) {
    const layer_t* L = &layers[0];
    return L->type == 0 && L->in_cf && L->k * L->k * 255 <= 65535;
}

/* The first output row of part s of nt of layer 0's rows: a row whose first neuron starts a
   bitmap word (parts never share a word; a part may be empty). */
int64_t ev_layer0_part(const layer_t* L, int64_t s, int64_t nt) {
    const int64_t oh = L->out_h, row_n = L->out_w * L->out_c;
    if (s >= nt) return oh;
    int64_t yo = oh * s / nt;
    while (yo < oh && (yo * row_n) % 64) ++yo;
    return yo;
}
