/* An event list as the event engine's input (event.h): a camera's or a reader's (x, y, t, p)
   records binned into steps on the fly, with no dense tensor. */
#include "event.h"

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
        ev_run(layers, n_layers, NULL, &ev, 1, steps, L0->in_c * L0->in_h * L0->in_w, t0, out, nthreads);
    }
    free(st); free(id); free(cnt);
    return ne;
}
