/* An event list as the event engine's input (event.h): a camera's or a reader's (x, y, t, p)
   records binned into steps on the fly, with no dense tensor. Steps of dt_us from t0_us (step s
   covers [t0 + s dt, t0 + (s + 1) dt)); coordinates scaled x W' / W like the encoder; channel 1
   for p > 0; "binary" keeps one event per input and step, otherwise counts saturate at 255 (the
   dense input's uint8). */
#include <omp.h>

#include "event.h"

static inline const uint8_t* record(const ev_list_t* e, int64_t j) { return e->base + j * e->stride; }
static inline int64_t rec_t(const ev_list_t* e, int64_t j) {
    int64_t t; memcpy(&t, record(e, j) + e->off_t, 8); return t;
}
static inline uint16_t rec_u16(const ev_list_t* e, int64_t j, int64_t off) {
    uint16_t v; memcpy(&v, record(e, j) + off, 2); return v;
}

/* Whether the records are sorted by t and inside the sensor: 0, or the fault of the first bad
   one (-1 out of time order, -2 outside the sensor; a record's order is checked first). Each
   thread scans a part and the earliest fault wins. */
static int64_t check_list(const ev_list_t* ev, int64_t nthreads) {
    const ev_list_t e = *ev;
    int64_t first = e.n, code = 0;
    const int64_t nt = nthreads < 1 ? 1 : nthreads;
    _Pragma("omp parallel num_threads(nt)")
    {
        const int64_t p = omp_get_thread_num(), np = omp_get_num_threads();
        const int64_t lo = e.n * p / np, hi = e.n * (p + 1) / np;
        int64_t t_prev = lo > 0 ? rec_t(&e, lo - 1) : INT64_MIN, j = lo, c = 0;
        for (; j < hi; ++j) {
            const int64_t t = rec_t(&e, j);
            if (t < t_prev) { c = -1; break; }
            t_prev = t;
            if (rec_u16(&e, j, e.off_x) >= e.sensor_w || rec_u16(&e, j, e.off_y) >= e.sensor_h) { c = -2; break; }
        }
        _Pragma("omp critical")
        if (c && j < first) { first = j; code = c; }
    }
    return code;
}

/* the first record with t >= t_us (the records sorted by t) */
static int64_t lower_bound(const ev_list_t* e, int64_t t_us) {
    int64_t lo = 0, hi = e->n;
    while (lo < hi) {
        const int64_t mid = lo + (hi - lo) / 2;
        if (rec_t(e, mid) < t_us) lo = mid + 1; else hi = mid;
    }
    return lo;
}

/* By lookup (no division per event): each sensor column's and row's input column and row (xr,
   yr), and those of the layer-0 pool window holding it (xo, yo; -1 past the last window) */
static int32_t* scale_tables(const ev_list_t* e, const layer_t* L0) {
    const int64_t sw = e->sensor_w, sh = e->sensor_h, W = L0->in_w, H = L0->in_h;
    const int64_t k = L0->type == 0 ? L0->k : 1;
    int32_t* xr = (int32_t*)malloc(2 * (sw + sh) * sizeof(int32_t));
    int32_t *yr = xr + sw, *xo = yr + sh, *yo = xo + sw;
    for (int64_t x = 0; x < sw; ++x) { xr[x] = (int32_t)(x * W / sw); xo[x] = xr[x] / k < L0->out_w ? (int32_t)(xr[x] / k) : -1; }
    for (int64_t y = 0; y < sh; ++y) { yr[y] = (int32_t)(y * H / sh); yo[y] = yr[y] / k < L0->out_h ? (int32_t)(yr[y] / k) : -1; }
    return xr;
}

/* The events of steps [0, steps) as (local step, raw input id (c H + y) W + x of the engine's
   channel-first input, count), steps ascending, for a layer 0 that steps like the others. The
   inputs that have a record in the current step are a bitmap (in L1, where an array of each
   input's last step would not be), cleared when the step moves on; at: each one's record. */
static int64_t map_events(const ev_list_t* ev, const layer_t* L0, int64_t steps, int32_t* restrict st,
                          int32_t* restrict id, uint8_t* restrict cnt) {
    const ev_list_t e = *ev;  /* a local copy: the byte stores below may alias *ev for the compiler */
    const int64_t H = L0->in_h, W = L0->in_w, n_in = L0->in_c * H * W, words = (n_in + 63) / 64;
    uint64_t* restrict seen = (uint64_t*)calloc(words, sizeof(uint64_t));
    int32_t* restrict at = (int32_t*)malloc(n_in * sizeof(int32_t));
    int32_t* restrict xr = scale_tables(&e, L0);
    const int32_t* restrict yr = xr + e.sensor_w;
    int64_t ne = 0, s = 0, next = e.t0_us + e.dt_us;  /* step s covers [next - dt, next) */
    for (int64_t j = lower_bound(&e, e.t0_us); j < e.n; ++j) {
        const int64_t t = rec_t(&e, j);
        if (t >= next) {
            while (t >= next && s < steps) { ++s; next += e.dt_us; }
            if (s >= steps) break;
            memset(seen, 0, words * sizeof(uint64_t));
        }
        const int64_t c = record(&e, j)[e.off_p] > 0;
        const int64_t i = (c * H + yr[rec_u16(&e, j, e.off_y)]) * W + xr[rec_u16(&e, j, e.off_x)];
        const uint64_t bit = (uint64_t)1 << (i & 63);
        if (seen[i >> 6] & bit) {
            if (!e.binary && cnt[at[i]] < 255) cnt[at[i]]++;
            continue;
        }
        seen[i >> 6] |= bit;
        at[i] = (int32_t)ne;
        st[ne] = (int32_t)s; id[ne] = (int32_t)i; cnt[ne++] = 1;
    }
    free(seen); free(at); free(xr);
    return ne;
}

/* What binning layer 0's records reads (ev_layer0_list): per sensor column and row, the raw
   input's offset and the pool neuron's (pool_x + pool_y + channel; a column or row past the last
   window gives an offset outside [0, n)) */
typedef struct {
    const int32_t *raw_x, *raw_y;
    const int64_t *pool_x, *pool_y;
    int64_t raw_c, n;                /* raw offset of channel 1; layer 0's neurons */
    uint64_t* seen;                  /* inputs with a record in the current step (bitmap) */
    int64_t seen_words;
    uint8_t* cin;                    /* each seen input's count (count mode), or NULL */
} bins_t;

/* The records of steps [*s, s_end) from *j on (the cursor *j, *s, *next: the first record, its
   step and the step's end), summed into sums[(step - row0) n + neuron]; the record layout
   passed in, so that the packed EVENT_DTYPE gets a copy with constant offsets. A record outside
   every window (its offset out of range: no branch on it) is summed into one of the part's 64
   spare slots from `spare` on and not marked seen. */
static inline __attribute__((always_inline)) void bin_records(
        const uint8_t* base, int64_t n, int64_t stride, int64_t ox, int64_t oy, int64_t ot, int64_t op,
        int64_t dt, int64_t row0, int64_t s_end, const bins_t* B, uint16_t* restrict sums, int64_t spare,
        int64_t* j_, int64_t* s_, int64_t* next_) {
    int64_t j = *j_, s = *s_, next = *next_;
    const int64_t m = B->n;
    uint64_t* restrict seen = B->seen;
    uint8_t* restrict cin = B->cin;
    for (; j < n; ++j) {
        const uint8_t* r = base + j * stride;
        int64_t t; uint16_t x, y;
        memcpy(&t, r + ot, 8);
        if (t >= next) {
            while (t >= next && s < s_end) { ++s; next += dt; }
            memset(seen, 0, B->seen_words * sizeof(uint64_t));
        }
        if (s >= s_end) break;  /* a later part's record */
        memcpy(&x, r + ox, 2); memcpy(&y, r + oy, 2);
        const int64_t c = r[op] > 0, pid = B->pool_y[y] + B->pool_x[x] + c, i = c * B->raw_c + B->raw_y[y] + B->raw_x[x];
        const int keep = (uint64_t)pid < (uint64_t)m;
        const uint64_t bit = (uint64_t)keep << (i & 63), dup = seen[i >> 6] & bit;
        seen[i >> 6] |= bit;
        uint16_t* sum = sums + (keep ? (s - row0) * m + pid : spare + (j & 63));
        if (!cin) { *sum = (uint16_t)(*sum + !dup); continue; }
        if (dup) {
            const int add = cin[i] < 255;
            cin[i] = (uint8_t)(cin[i] + add);
            *sum = (uint16_t)(*sum + add);
        } else {
            cin[i] = keep ? 1 : cin[i];
            ++*sum;
        }
    }
    *j_ = j; *s_ = s; *next_ = next;
}

/* The tables of bins_t; free with free_bins */
static bins_t make_bins(const ev_list_t* e, const layer_t* L) {
    const int64_t H = L->in_h, W = L->in_w, n_in = L->in_c * H * W, C = L->out_c, ow = L->out_w;
    const int64_t far = (int64_t)1 << 40, seen_words = (n_in + 63) / 64;
    int32_t* xr = scale_tables(e, L);
    const int32_t *yr = xr + e->sensor_w, *xo = yr + e->sensor_h, *yo = xo + e->sensor_w;
    int32_t* raw_y = (int32_t*)malloc(e->sensor_h * sizeof(int32_t));
    int64_t* pool = (int64_t*)malloc((e->sensor_w + e->sensor_h) * sizeof(int64_t));
    for (int64_t y = 0; y < e->sensor_h; ++y) {
        raw_y[y] = (int32_t)(yr[y] * W);
        pool[e->sensor_w + y] = yo[y] >= 0 ? yo[y] * ow * C : -far;
    }
    for (int64_t x = 0; x < e->sensor_w; ++x) pool[x] = xo[x] >= 0 ? xo[x] * C : -far;
    const bins_t B = {xr, raw_y, pool, pool + e->sensor_w, H * W, layer_n(L),
                      (uint64_t*)calloc(seen_words, sizeof(uint64_t)), seen_words,
                      e->binary ? NULL : (uint8_t*)malloc(n_in)};
    return B;
}

static void free_bins(bins_t* B) {
    free((void*)B->raw_x); free((void*)B->raw_y); free((void*)B->pool_x); free(B->seen); free(B->cin);
}

/* Layer 0 (a sum pool that runs ahead) straight from the list, a chunk of steps at a time, by
   `nparts` threads: each bins the records of its share of the chunk's steps into the shared
   sums[step][neuron] (a few dozen KiB, in L2; a step's records are one thread's, so one input's
   records of a step meet in one seen bitmap), then, past a barrier, steps the neurons of its
   rows (ev_layer0_part) through the chunk. No mapped copy of the list is made: its fresh pages
   cost more than the reading. Returns the part's spikes. */
int64_t ev_layer0_list(const layer_t* L, const ev_list_t* ev, int64_t steps, int64_t b, uint64_t* bits,
                       int64_t words, int64_t part, int64_t nparts, uint16_t* shared) {
    const ev_list_t e = *ev;
    const int64_t n0 = layer_n(L), row_n = L->out_w * L->out_c, spare = EV_LIST_CHUNK * n0 + 64 * part;
    const int64_t i_lo = ev_layer0_part(L, part, nparts) * row_n, i_hi = ev_layer0_part(L, part + 1, nparts) * row_n;
    bins_t B = make_bins(&e, L);
    uint16_t* sums = shared ? shared : (uint16_t*)malloc(EV_LIST_SUMS(n0, 1) * sizeof(uint16_t));
    uint8_t* fire = (uint8_t*)calloc((i_hi - i_lo + 63) / 64 * 64 + 64, 1);
    const int packed = e.stride == 13 && e.off_x == 0 && e.off_y == 2 && e.off_t == 4 && e.off_p == 12;
    int64_t count = 0;
    for (int64_t c_lo = 0; c_lo < steps; c_lo += EV_LIST_CHUNK) {
        const int64_t c_hi = c_lo + EV_LIST_CHUNK < steps ? c_lo + EV_LIST_CHUNK : steps;
        const int64_t b_lo = c_lo + (c_hi - c_lo) * part / nparts, b_hi = c_lo + (c_hi - c_lo) * (part + 1) / nparts;
        memset(sums + (b_lo - c_lo) * n0, 0, (b_hi - b_lo) * n0 * sizeof(uint16_t));
        if (b_hi > b_lo) {
            int64_t j = lower_bound(&e, e.t0_us + b_lo * e.dt_us), s = b_lo, next = e.t0_us + (b_lo + 1) * e.dt_us;
            memset(B.seen, 0, B.seen_words * sizeof(uint64_t));
            if (packed) bin_records(e.base, e.n, 13, 0, 2, 4, 12, e.dt_us, c_lo, b_hi, &B, sums, spare, &j, &s, &next);
            else bin_records(e.base, e.n, e.stride, e.off_x, e.off_y, e.off_t, e.off_p, e.dt_us, c_lo, b_hi, &B, sums,
                             spare, &j, &s, &next);
        }
        if (nparts > 1) { _Pragma("omp barrier") }
        if (i_hi > i_lo) count += ev_layer0_steps(L, sums + i_lo, n0, c_lo, c_hi, b, bits, words, i_lo, i_hi, fire);
        if (nparts > 1) { _Pragma("omp barrier") }  /* before the next chunk's sums overwrite these */
    }
    if (!shared) free(sums);
    free(fire); free_bins(&B);
    return count;
}

/* One sample given as an event list (ev_list_t: packed records sorted by t), binned on the fly
   into `steps` steps; the rest as snn_event_run. Returns 0, or (nothing run) -1 when the records
   are not sorted by time, -2 for one outside the sensor. */
int64_t snn_event_run_list(layer_t* layers, int64_t n_layers, const ev_list_t* list, int64_t steps, int64_t t0,
                           float* out, int64_t nthreads) {
    const int64_t fault = check_list(list, nthreads);
    if (fault) return fault;
    const layer_t* L0 = &layers[0];
    const int64_t n_in = L0->in_c * L0->in_h * L0->in_w;
    if (snn_event_layer0_ahead(layers)) {
        const ev_input_t ev = {list, NULL, NULL, NULL, 0};
        ev_run(layers, n_layers, NULL, &ev, 1, steps, n_in, t0, out, nthreads);
        return 0;
    }
    const int64_t cap = list->n ? list->n : 1;
    int32_t* st = (int32_t*)malloc(2 * cap * sizeof(int32_t));
    uint8_t* cnt = (uint8_t*)malloc(cap);
    const int64_t ne = map_events(list, L0, steps, st, st + cap, cnt);
    const ev_input_t ev = {NULL, st, st + cap, cnt, ne};
    ev_run(layers, n_layers, NULL, &ev, 1, steps, n_in, t0, out, nthreads);
    free(st); free(cnt);
    return 0;
}
