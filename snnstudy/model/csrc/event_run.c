/* The event engine's run (event.h): layer 0's input as a CSR by step (from the dense input or
   the mapped events), each layer's step, and the run over the batch: samples in parallel, or
   (fewer samples than threads) the layers as pipelined stages. */
#include <omp.h>
#include <sched.h>

#include "event.h"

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

/* layer 0's input of sample b, rows [r0, r1) of n_in: from the dense x, or (ev) the event list's
   CSR for the first part and empty ones for the others */
static void input_csr(const uint8_t* x, const ev_input_t* ev, int64_t b, int64_t n_in, int64_t steps, int64_t r0,
                      int64_t r1, int first, csr_t* out) {
    if (!ev) { build_csr(x + b * n_in * steps, steps, r0, r1, out); return; }
    events_csr(ev->st, ev->id, ev->cnt, first ? ev->n : 0, steps, out);
}

/* bits: layer 0's spike bitmap of this call (ev_layer0_run), or NULL: layer 0 then steps like the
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
            ev_scatter(L, acc_, in[p].id + a, in[p].cnt + a, e - a);
        }
    } else if (l == 1 && bits && tl > 0) {
        ev_scatter(L, acc_, ids, NULL, bits_to_ids(bits + (tl - 1) * words, words, ids));
    } else if (tg > 0) {
        const layer_t* P = &layers[l - 1];
        const int64_t prev = (tg - 1) % P->ring;
        ev_scatter(L, acc_, spk_slot(P, b, prev), NULL, P->nspk[b * P->ring + prev]);
    }
    const int64_t ns = ev_update(L, acc_, L->u + b * n, L->v + b * n, spk_slot(L, b, cur), fire);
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

void ev_run(layer_t* layers, int64_t n_layers, const uint8_t* x, const ev_input_t* ev, int64_t batch,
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
            if (ahead && ev) c0 = ev_layer0_list(L0, ev->list, steps, b, bits, words, 0, 1, NULL);
            else if (ahead) c0 = ev_layer0_run(L0, x + b * n_in * steps, steps, b, bits, words, 0, oh0);
            else input_csr(x, ev, b, n_in, steps, 0, n_in, 1, &in);
            float* ob = out + b * K * steps;
            for (int64_t tl = 0; tl < steps; ++tl) {
                const int64_t tg = t0 + tl;
                emit(last, b, tg, tl, steps, ob);
                for (int64_t l = 0; l < n_layers; ++l) layer_step(layers, l, b, tg, &in, 1, tl, fire, bits, words, ids);
            }
            if (ahead) ev_layer0_finish(L0, b, t0 + steps - 1, bits + (steps - 1) * words, words, c0);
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
    uint16_t* l0sums = ahead && ev ? (uint16_t*)malloc(EV_LIST_SUMS(n0, nstages) * sizeof(uint16_t)) : NULL;
    int32_t* ids = (int32_t*)malloc(n0 * sizeof(int32_t));  /* used by layer 1's stage only */
    for (int64_t b = 0; b < batch; ++b) {
        for (int64_t s = 0; s < nstages; ++s) done[s * 8] = 0;
        if (ahead) memset(bits, 0, steps * words * sizeof(uint64_t));
        int64_t c0 = 0;
        _Pragma("omp parallel num_threads(nstages) reduction(+:c0)")
        {
            const int64_t s = omp_get_thread_num(), nt = omp_get_num_threads();
            uint8_t* fire = (uint8_t*)malloc(nmax + 8);
            if (ahead && ev) c0 += ev_layer0_list(L0, ev->list, steps, b, bits, words, s, nt, l0sums);
            else if (ahead) c0 += ev_layer0_run(L0, x + b * n_in * steps, steps, b, bits, words,
                                                ev_layer0_part(L0, s, nt), ev_layer0_part(L0, s + 1, nt));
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
        if (ahead) ev_layer0_finish(L0, b, t0 + steps - 1, bits + (steps - 1) * words, words, c0);
    }
    free(parts); free(done); free(lo); free(hi); free(bits); free(l0sums); free(ids);
}

/* x: [B][n_in][steps] uint8 counts, time-last (the model's (N, C, H, W, T) layout); t0: global
   index of the first step; out: [B][K][steps] float, zeroed by the caller. */
void snn_event_run(layer_t* layers, int64_t n_layers, const uint8_t* x, int64_t batch, int64_t steps,
                   int64_t n_in, int64_t t0, float* out, int64_t nthreads) {
    ev_run(layers, n_layers, x, NULL, batch, steps, n_in, t0, out, nthreads);
}
