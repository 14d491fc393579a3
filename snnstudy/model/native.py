"""Fused CPU kernels: C compiled on first use with the system's C compiler, loaded via ctypes.

Why C and not a torch extension: it needs no torch headers (compiles in about a second), no
compiler at install time, and no new dependency. Where no compiler is found, or
``SNNSTUDY_NATIVE=0``, ``lib()`` returns None and callers fall back to their pure-torch paths,
which compute the same values (tests check both).

The kernels take raw pointers to contiguous tensors:

* ``*_voltage_fwd`` / ``*_scan_bwd``: the neuron time recurrences of the dense path, one call
  per layer instead of several torch ops per time step; memory is (N, T, M) time-major, samples
  run in parallel (OpenMP).
* ``snn_event_run``: the event-driven exact-mode network (see ``snnstudy.model.event``).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

_SOURCE = r"""
#include <stdint.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* ---- dense-path recurrences, time-major (N, T, M) ------------------------------------- */
#define DEFINE_FLOAT_KERNELS(T_, SUF)                                                          \
void float_voltage_fwd_##SUF(const T_* u, T_* v, T_* s, int64_t n, int64_t steps, int64_t m, \
                             double a, double theta, int delay) {                              \
    _Pragma("omp parallel for schedule(static)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        T_* state = (T_*)calloc(m, sizeof(T_));                                                \
        const T_ aa = (T_)a, th = (T_)theta;                                                    \
        const T_* ub = u + b * steps * m; T_* vb = v + b * steps * m; T_* sb = s + b * steps * m; \
        if (delay) memset(sb, 0, m * sizeof(T_));                                               \
        for (int64_t t = 0; t < steps; ++t) {                                                  \
            const T_* ut = ub + t * m; T_* vt = vb + t * m;                                     \
            T_* st = delay ? (t + 1 < steps ? sb + (t + 1) * m : NULL) : sb + t * m;            \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                T_ x = aa * state[i] + ut[i];                                                  \
                vt[i] = x;                                                                     \
                int fire = x >= th;                                                            \
                state[i] = fire ? (T_)0 : x;                                                   \
                if (st) st[i] = (T_)fire;                                                      \
            }                                                                                  \
        }                                                                                      \
        free(state);                                                                           \
    }                                                                                          \
}                                                                                              \
/* g_u[t] = a g_u[t+1] + sur(v[t]) g_s[t(+1)], sur = c exp(-|v - theta| / tau) */              \
void float_voltage_bwd_##SUF(const T_* v, const T_* gs, T_* gu, int64_t n, int64_t steps,      \
                             int64_t m, double a, double theta, double tau, double c, int delay) { \
    _Pragma("omp parallel for schedule(static)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        T_* acc = (T_*)calloc(m, sizeof(T_));                                                  \
        const T_ aa = (T_)a, th = (T_)theta, itau = (T_)(1.0 / tau), cc = (T_)c;                \
        const T_* vb = v + b * steps * m; const T_* gb = gs + b * steps * m; T_* ob = gu + b * steps * m; \
        for (int64_t t = steps - 1; t >= 0; --t) {                                             \
            const T_* vt = vb + t * m; T_* ot = ob + t * m;                                     \
            const T_* gt = delay ? (t + 1 < steps ? gb + (t + 1) * m : NULL) : gb + t * m;      \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                T_ g = gt ? cc * (T_)exp(-(double)(fabs((double)(vt[i] - th)) * itau)) * gt[i] : (T_)0; \
                acc[i] = aa * acc[i] + g;                                                      \
                ot[i] = acc[i];                                                                \
            }                                                                                  \
        }                                                                                      \
        free(acc);                                                                             \
    }                                                                                          \
}                                                                                              \
/* y[t] = a y[t -/+ 1] + x[t]; forward (reverse = 0) or reverse scan; out may alias x */       \
void scan_##SUF(const T_* x, T_* y, int64_t n, int64_t steps, int64_t m, double a, int reverse) { \
    _Pragma("omp parallel for schedule(static)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        const T_ aa = (T_)a;                                                                   \
        const T_* xb = x + b * steps * m; T_* yb = y + b * steps * m;                          \
        for (int64_t k = 0; k < steps; ++k) {                                                  \
            int64_t t = reverse ? steps - 1 - k : k;                                           \
            const T_* xt = xb + t * m; T_* yt = yb + t * m;                                     \
            if (k == 0) { for (int64_t i = 0; i < m; ++i) yt[i] = xt[i]; continue; }           \
            const T_* yp = yb + (reverse ? t + 1 : t - 1) * m;                                  \
            for (int64_t i = 0; i < m; ++i) yt[i] = aa * yp[i] + xt[i];                        \
        }                                                                                      \
    }                                                                                          \
}                                                                                              \
/* exact current: U[t] = rstz(U[t-1] keep) + trunc(4096 z[t]); out = U / 4096 */               \
void exact_current_fwd_##SUF(const T_* z, T_* out, int64_t n, int64_t steps, int64_t m, int64_t keep) { \
    _Pragma("omp parallel for schedule(static)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        int64_t* st = (int64_t*)calloc(m, sizeof(int64_t));                                    \
        const T_* zb = z + b * steps * m; T_* ob = out + b * steps * m;                        \
        for (int64_t t = 0; t < steps; ++t)                                                    \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                int64_t zi = (int64_t)(zb[t * m + i] * (T_)4096);                              \
                int64_t u = (st[i] * keep) / 4096 + zi;                                        \
                st[i] = u;                                                                     \
                ob[t * m + i] = (T_)u / (T_)4096;                                              \
            }                                                                                  \
        free(st);                                                                              \
    }                                                                                          \
}                                                                                              \
/* exact voltage with hard reset: V = rstz(Vs keep) + trunc(4096 u); spike iff V > theta */    \
void exact_voltage_fwd_##SUF(const T_* u, T_* v, T_* s, int64_t n, int64_t steps, int64_t m,   \
                             int64_t keep, int64_t theta, int delay) {                          \
    _Pragma("omp parallel for schedule(static)")                                              \
    for (int64_t b = 0; b < n; ++b) {                                                          \
        int64_t* st = (int64_t*)calloc(m, sizeof(int64_t));                                    \
        const T_* ub = u + b * steps * m; T_* vb = v + b * steps * m; T_* sb = s + b * steps * m; \
        if (delay) memset(sb, 0, m * sizeof(T_));                                               \
        for (int64_t t = 0; t < steps; ++t) {                                                  \
            T_* sp = delay ? (t + 1 < steps ? sb + (t + 1) * m : NULL) : sb + t * m;            \
            for (int64_t i = 0; i < m; ++i) {                                                  \
                int64_t x = (st[i] * keep) / 4096 + (int64_t)(ub[t * m + i] * (T_)4096);       \
                vb[t * m + i] = (T_)x / (T_)4096;                                              \
                int fire = x > theta;                                                          \
                st[i] = fire ? 0 : x;                                                          \
                if (sp) sp[i] = (T_)fire;                                                      \
            }                                                                                  \
        }                                                                                      \
        free(st);                                                                              \
    }                                                                                          \
}

DEFINE_FLOAT_KERNELS(float, f32)
DEFINE_FLOAT_KERNELS(double, f64)

/* ---- event-driven exact-mode network ---------------------------------------------------- */
typedef struct {
    int64_t type;                    /* 0 pool, 1 conv, 2 dense */
    int64_t in_c, in_h, in_w, out_c, out_h, out_w, k, pad;
    int64_t keep_c, keep_v, theta;   /* integer decays kept (4096 - D), threshold in 1/4096 */
    const int32_t* w;                /* pool: w[0]; conv: [in_c][k][k][out_c]; dense: [in][out] */
    const int64_t* bias;             /* [out_c] subtracted from U (1/4096 units) or NULL */
    int32_t* acc;                    /* [B][n] synaptic input, 1/32 units, channel-last */
    int64_t* u; int64_t* v;          /* [B][n] states (post-reset v) */
    int32_t* spk; int64_t* nspk;     /* [B][n] last step's spike list (the 1-step delay) */
    int64_t* count;                  /* [B] spikes emitted by this layer */
} layer_t;

static void scatter(const layer_t* L, int32_t* acc, const int32_t* idx, const int32_t* cnt, int64_t ne) {
    const int64_t oc = L->out_c, k = L->k;
    for (int64_t j = 0; j < ne; ++j) {
        const int64_t id = idx[j];
        const int32_t c = cnt ? cnt[j] : 1;
        if (L->type == 2) {
            const int32_t* wp = L->w + id * oc;
            for (int64_t o = 0; o < oc; ++o) acc[o] += c * wp[o];
        } else if (L->type == 0) {
            const int64_t ci = id % L->in_c, pix = id / L->in_c;
            const int64_t y = pix / L->in_w, x = pix % L->in_w, oy = y / k, ox = x / k;
            if (oy < L->out_h && ox < L->out_w) acc[(oy * L->out_w + ox) * oc + ci] += c * L->w[0];
        } else {
            const int64_t ci = id % L->in_c, pix = id / L->in_c;
            const int64_t y = pix / L->in_w, x = pix % L->in_w;
            for (int64_t ky = 0; ky < k; ++ky) {
                const int64_t oy = y + L->pad - ky;
                if (oy < 0 || oy >= L->out_h) continue;
                for (int64_t kx = 0; kx < k; ++kx) {
                    const int64_t ox = x + L->pad - kx;
                    if (ox < 0 || ox >= L->out_w) continue;
                    const int32_t* wp = L->w + ((ci * k + ky) * k + kx) * oc;
                    int32_t* ap = acc + (oy * L->out_w + ox) * oc;
                    for (int64_t o = 0; o < oc; ++o) ap[o] += c * wp[o];
                }
            }
        }
    }
}

static int64_t update(const layer_t* L, int32_t* acc, int64_t* u, int64_t* v, int32_t* spk) {
    const int64_t oc = L->out_c, n = L->out_h * L->out_w * oc;
    int64_t ns = 0;
    for (int64_t i = 0; i < n; ++i) {
        int64_t U = (int64_t)acc[i] * 128;
        acc[i] = 0;
        if (L->keep_c) U += (u[i] * L->keep_c) / 4096;
        u[i] = U;
        if (L->bias) U -= L->bias[i % oc];
        int64_t V = U;
        if (L->keep_v) V += (v[i] * L->keep_v) / 4096;
        if (V > L->theta) { spk[ns++] = (int32_t)i; V = 0; }
        v[i] = V;
    }
    return ns;
}

/* frames: [B][T][n_in] int32 input counts (channel-last); out: [B][K][T] float spikes (after
   the last block's 1-step delay); the first output step comes from the carried spike list. */
void snn_event_run(layer_t* layers, int64_t n_layers, const int32_t* frames, int64_t batch,
                   int64_t steps, int64_t n_in, float* out, int32_t* scratch_idx, int32_t* scratch_cnt) {
    _Pragma("omp parallel for schedule(dynamic)")
    for (int64_t b = 0; b < batch; ++b) {
        int32_t* ev = scratch_idx + b * n_in; int32_t* evc = scratch_cnt + b * n_in;
        const layer_t* last = &layers[n_layers - 1];
        const int64_t K = last->out_c * last->out_h * last->out_w;
        float* ob = out + b * K * steps;
        for (int64_t t = 0; t < steps; ++t) {
            /* the delayed output at t is the last layer's spike list from t - 1 */
            { const int64_t nl = last->out_h * last->out_w * last->out_c;
              const int32_t* sp = last->spk + b * nl;
              for (int64_t j = 0; j < last->nspk[b]; ++j) ob[(int64_t)sp[j] * steps + t] = 1.0f; }
            for (int64_t l = n_layers - 1; l >= 0; --l) {
                const layer_t* L = &layers[l];
                const int64_t n = L->out_h * L->out_w * L->out_c;
                int32_t* acc = L->acc + b * n;
                if (l == 0) {
                    const int32_t* f = frames + (b * steps + t) * n_in;
                    int64_t ne = 0;
                    for (int64_t i = 0; i < n_in; ++i) if (f[i]) { ev[ne] = (int32_t)i; evc[ne++] = f[i]; }
                    scatter(L, acc, ev, evc, ne);
                } else {
                    const layer_t* P = &layers[l - 1];
                    const int64_t np = P->out_h * P->out_w * P->out_c;
                    scatter(L, acc, P->spk + b * np, NULL, P->nspk[b]);
                }
                int64_t ns = update(L, acc, L->u + b * n, L->v + b * n, L->spk + b * n);
                L->nspk[b] = ns;
                L->count[b] += ns;
            }
        }
    }
}
"""

_LIB = None
_TRIED = False


def _cache_dir() -> Path:
    root = os.environ.get("SNNSTUDY_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "snnstudy")
    return Path(root)


def _compile(target: Path) -> None:
    cc = os.environ.get("CC", "cc")
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "snnstudy_native.c"
        src.write_text(_SOURCE)
        out = Path(tmp) / target.name
        cmd = [cc, "-O3", "-fopenmp", "-shared", "-fPIC", "-o", str(out), str(src), "-lm"]
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        os.replace(out, target)  # atomic: concurrent first uses never load a half-written file


def lib():
    """The loaded kernel library, or None (no compiler, compile error, or SNNSTUDY_NATIVE=0)."""
    global _LIB, _TRIED
    if _TRIED:
        return _LIB
    _TRIED = True
    if os.environ.get("SNNSTUDY_NATIVE", "1") == "0":
        return None
    digest = hashlib.sha256(_SOURCE.encode()).hexdigest()[:16]
    target = _cache_dir() / f"snnstudy_native_{digest}.so"
    try:
        if not target.exists():
            _compile(target)
        handle = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError):
        return None
    _declare(handle)
    _LIB = handle
    return _LIB


def _declare(h) -> None:
    p, i64, f64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double, ctypes.c_int
    for suf in ("f32", "f64"):
        getattr(h, f"float_voltage_fwd_{suf}").argtypes = [p, p, p, i64, i64, i64, f64, f64, i32]
        getattr(h, f"float_voltage_bwd_{suf}").argtypes = [p, p, p, i64, i64, i64, f64, f64, f64, f64, i32]
        getattr(h, f"scan_{suf}").argtypes = [p, p, i64, i64, i64, f64, i32]
        getattr(h, f"exact_current_fwd_{suf}").argtypes = [p, p, i64, i64, i64, i64]
        getattr(h, f"exact_voltage_fwd_{suf}").argtypes = [p, p, p, i64, i64, i64, i64, i64, i32]
    h.snn_event_run.argtypes = [p, i64, p, i64, i64, i64, p, p, p]


class Layer(ctypes.Structure):
    """Mirror of the C ``layer_t``."""

    _fields_ = [(name, ctypes.c_int64) for name in (
        "type", "in_c", "in_h", "in_w", "out_c", "out_h", "out_w", "k", "pad", "keep_c", "keep_v", "theta")] + [
        (name, ctypes.c_void_p) for name in ("w", "bias", "acc", "u", "v", "spk", "nspk", "count")]
