/* The event-driven exact-mode network of snnstudy.model.event.

   Integer lava-exact CUBA numerics (int32 states in 1/4096, lava's own width). Only active
   inputs touch their fan-out (scatter of int8 weight rows); every neuron of a layer is updated
   each step. All blocks emit with lava's 1-step delay, so within one step the layers are
   independent: layer l at step t reads layer l-1's spike list of step t-1, kept in a ring of
   `ring` slots indexed by the global step. States and rings persist across calls (streaming);
   the caller zeroes them to reset.
   A first layer that is a sum pool on the raw input runs ahead: for all of the call's steps, before
   the others (ev_layer0_run from the dense input, ev_layer0_list from an event list), its spikes
   kept as a bitmap that layer 1 reads.
   Batch >= threads: samples run in parallel. Fewer samples than threads: the layers are split
   into contiguous stages, one thread each, pipelined through the rings (a stage waits only when
   its input is not produced yet or its output ring is full: no per-step barrier).

   This header is internal to the engine's files (event_layers.c: one layer's step,
   event_layer0.c: layer 0 run ahead, event_run.c: the run over samples and stages,
   event_list.c: event-list input; event_avx2.c: the avx2 level's kernels): shared helpers and types, and the functions one file calls
   in another, hidden (not exported from the library; its ctypes interface is kernels.h). */
#ifndef SNNSTUDY_EVENT_H
#define SNNSTUDY_EVENT_H

#include <stdlib.h>
#include <string.h>

#include "kernels.h"

#ifdef SNN_AVX2
#include <immintrin.h>
#endif
#ifdef SNN_AVX512
#define AVX512 __attribute__((target("avx512f,avx512bw,avx512vl")))
#endif
#define SNN_INTERNAL __attribute__((visibility("hidden")))

static inline int64_t layer_n(const layer_t* L) { return L->out_h * L->out_w * L->out_c; }
static inline int32_t* spk_slot(const layer_t* L, int64_t b, int64_t slot) {
    return L->spk + (b * L->ring + slot) * layer_n(L);
}

/* rstz(x * keep) = sign(x) (|x| keep >> 12) in int32 without a 64-bit product: with
   |x| = 4096 h + l, |x| keep >> 12 = h keep + (l keep >> 12) exactly, and neither term overflows
   (h < 2^19, keep <= 4096). Pure 32-bit lanes, so it vectorizes at full width. */
static inline int32_t rstz32(int32_t x, int32_t keep) {
    const int32_t a = x < 0 ? -x : x;
    const int32_t r = (a >> 12) * keep + (((a & 4095) * keep) >> 12);
    return x < 0 ? -r : r;
}

/* the ids of the bits set in one bitmap row (ascending) */
static inline int64_t bits_to_ids(const uint64_t* row, int64_t words, int32_t* ids) {
    int64_t ns = 0;
    for (int64_t w = 0; w < words; ++w)
        for (uint64_t m = row[w]; m; m &= m - 1) ids[ns++] = (int32_t)(64 * w + __builtin_ctzll(m));
    return ns;
}

/* a[0:n] += w[0:n] in int16 lanes (a conv tap row into int16 accumulators) */
static inline void ev_add_i16(int16_t* restrict a, const int16_t* restrict w, int64_t n) {
    for (int64_t o = 0; o < n; ++o) a[o] = (int16_t)(a[o] + w[o]);
}

/* one neuron's update (the portable arithmetic; the vector paths' tails): whether it fired */
static inline int ev_update_one(const layer_t* L, void* acc_, int32_t* u, int32_t* v, int64_t i) {
    int32_t A;
    if (L->acc16) { A = ((int16_t*)acc_)[i]; ((int16_t*)acc_)[i] = 0; }
    else { A = ((int32_t*)acc_)[i]; ((int32_t*)acc_)[i] = 0; }
    const int32_t kc = (int32_t)L->keep_c;
    const int32_t U = A * 128 + (kc != 0 ? rstz32(u[i], kc) : 0);
    if (kc != 0) u[i] = U;
    const int32_t V = U - L->bias[i] + rstz32(v[i], (int32_t)L->keep_v);
    const int s = V > (int32_t)L->theta;
    v[i] = s ? 0 : V;
    return s;
}

/* input events of one sample in CSR by local step: ids [off[t], off[t+1]) */
typedef struct { int64_t* off; int32_t* id; uint8_t* cnt; } csr_t;

/* an event-list sample (event_list.c): the list itself, which a layer 0 that runs ahead reads, or
   its records mapped to (local step, input id, count), steps ascending, for one that does not */
typedef struct { const ev_list_t* list; const int32_t* st; const int32_t* id; const uint8_t* cnt; int64_t n; } ev_input_t;

/* event_layers.c: one layer's step, split in the scatter of its input spikes (idx[ne], with counts
   cnt or NULL for spikes) and the update of all its neurons, which writes its spike list to spk
   (fire: scratch of n + 8 bytes for the portable loop) and returns the spike count */
SNN_INTERNAL void ev_scatter(const layer_t* L, void* restrict acc, const int32_t* idx, const uint8_t* cnt,
                             int64_t ne);
SNN_INTERNAL int64_t ev_update(const layer_t* L, void* restrict acc, int32_t* restrict u, int32_t* restrict v,
                               int32_t* restrict spk, uint8_t* restrict fire);

/* event_layers.c: the portable scatter (every level's fallback); event_avx2.c: the avx2 level's
   scatter and update (the update without the fire scratch) */
SNN_INTERNAL void ev_scatter_portable(const layer_t* L, void* restrict acc, const int32_t* idx, const uint8_t* cnt,
                                      int64_t ne);
#ifdef SNN_AVX2
SNN_INTERNAL void ev_scatter_avx2(const layer_t* L, void* restrict acc, const int32_t* idx, const uint8_t* cnt,
                                  int64_t ne);
SNN_INTERNAL int64_t ev_update_avx2(const layer_t* L, void* restrict acc, int32_t* restrict u, int32_t* restrict v,
                                    int32_t* restrict spk);
#endif

/* event_layer0.c: layer 0 run ahead from the dense input (output rows [yo_lo, yo_hi)) into the
   bitmap bits[steps][words]; the steps [t_lo, t_hi) of neurons [i_lo, i_hi) given their input
   sums; after the call its last spike list into its ring; the rows of part s of nt.
   event_list.c: layer 0 run ahead from an event list, by part `part` of `nparts` threads (all of
   them in one parallel region: it synchronizes them) sharing the sums `shared` (NULL: one part,
   its own) */
SNN_INTERNAL int64_t ev_layer0_run(const layer_t* L, const uint8_t* x, int64_t steps, int64_t b, uint64_t* bits,
                                   int64_t words, int64_t yo_lo, int64_t yo_hi);
SNN_INTERNAL int64_t ev_layer0_steps(const layer_t* L, const uint16_t* sums, int64_t stride, int64_t t_lo,
                                     int64_t t_hi, int64_t b, uint64_t* bits, int64_t words, int64_t i_lo,
                                     int64_t i_hi, uint8_t* fire);
SNN_INTERNAL void ev_layer0_finish(layer_t* L, int64_t b, int64_t tg_last, const uint64_t* last_row, int64_t words,
                                   int64_t count);
SNN_INTERNAL int64_t ev_layer0_part(const layer_t* L, int64_t s, int64_t nt);
SNN_INTERNAL int64_t ev_layer0_list(const layer_t* L, const ev_list_t* ev, int64_t steps, int64_t b, uint64_t* bits,
                                    int64_t words, int64_t part, int64_t nparts, uint16_t* shared);
/* steps a chunk of ev_layer0_list bins at a time; its shared sums hold EV_LIST_SUMS(n0, nparts)
   values (the chunk's, then 64 spare slots per part) */
#define EV_LIST_CHUNK 32
#define EV_LIST_SUMS(n0, nparts) (EV_LIST_CHUNK * (n0) + 64 * (nparts))

/* event_run.c: the network over a batch, from the dense x or (ev, one sample) an event list */
SNN_INTERNAL void ev_run(layer_t* layers, int64_t n_layers, const uint8_t* x, const ev_input_t* ev, int64_t batch,
                         int64_t steps, int64_t n_in, int64_t t0, float* out, int64_t nthreads);

#endif
