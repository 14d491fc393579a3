/* The C interface of snnstudy.model's kernels (the dense path: neuron.c, pool.c, conv.c, linear.c,
   spike_stats.c; the event engine: event_*.c; isa.c), loaded with ctypes by
   snnstudy/model/native.py: its argtypes and its Layer structure mirror this header. Declarations
   shared only between the C files are in dense.h, neuron_step.h and event.h. */
#ifndef SNNSTUDY_KERNELS_H
#define SNNSTUDY_KERNELS_H

#include <stdint.h>

/* The vector level this library was built for: native.py builds one library per level, with
   the whole library compiled for it (-m flags), and loads the best one the CPU has
   (SNNSTUDY_ISA forces one). 0: baseline x86-64 (SSE2) or any other CPU, 1: AVX2 + FMA
   (x86-64-v3), 2: AVX-512 F/BW/VL/DQ/CD (x86-64-v4). Hand-written intrinsics are compiled
   in only for their level, so a forced lower level never runs them. */
#ifndef SNN_ISA
#define SNN_ISA 0
#endif
#if defined(__GNUC__) && defined(__x86_64__) && SNN_ISA >= 2
#define SNN_AVX512 1
#endif
#if defined(__GNUC__) && defined(__x86_64__) && SNN_ISA >= 1
#define SNN_AVX2 1
#endif
int snn_isa(void);

/* ---- dense path (neuron.c, pool.c, conv.c, linear.c, spike_stats.c); SUF f32 for float, f64 for double */
#define SNN_DECLARE_DENSE(T_, SUF)                                                              \
void float_voltage_fwd_##SUF(const T_* u, T_* v, T_* s, int64_t n, int64_t steps, int64_t m,    \
                             double a, double theta, int delay, int64_t nthreads);               \
void float_voltage_bwd_##SUF(const T_* v, const T_* gs, T_* gu, int64_t n, int64_t steps,        \
                             int64_t m, double a, double theta, double tau, double c, int delay,  \
                             int64_t nthreads);                                                  \
void scan_##SUF(const T_* x, T_* y, int64_t n, int64_t steps, int64_t m, double a, int reverse,  \
                 int64_t nthreads);                                                              \
void exact_current_fwd_##SUF(const T_* z, T_* out, int64_t n, int64_t steps, int64_t m, int64_t keep, \
                             int64_t nthreads);                                                  \
void exact_voltage_fwd_##SUF(const T_* u, T_* v, T_* s, int64_t n, int64_t steps, int64_t m,    \
                             int64_t keep, int64_t theta, int delay, int64_t nthreads);          \
void neuron_fwd_##SUF(const T_* u, const T_* off, const T_* mask, T_* v, T_* s,                  \
        int64_t n, int64_t steps, int64_t m, int64_t S, int64_t C, int exact, double a,          \
        double theta, int64_t keep, int64_t ith, int delay, int64_t pk, int64_t H, int64_t W,    \
        double pscale, int cl, int qcur, int ocf, int64_t nthreads);                            \
void neuron_bwd_##SUF(const T_* v, const T_* gs, const T_* mask, T_* g, int64_t n,               \
        int64_t steps, int64_t m, int64_t S, int64_t C, double a, double theta, double tau,      \
        double c, int delay, int norm, const T_* inside, int64_t pk, int64_t H, int64_t W,       \
        double pscale, int cl, T_* sub_out, int gcf, int64_t nthreads);                         \
void input_pool_##SUF(const uint8_t* x, T_* out, int64_t n, int64_t C, int64_t H, int64_t W,     \
                      int64_t steps, int64_t k, double scale, int cl, int64_t nthreads);     \
void spike_conv_fwd_##SUF(const T_* x, const T_* wt, T_* y, int64_t F, int64_t C, int64_t H,     \
        int64_t W, int64_t O, int64_t k, int64_t pad, int cl, double* csum, int qsum,            \
        int64_t nthreads);                                                                      \
void spike_conv_wgrad_##SUF(const T_* x, const T_* g, T_* dwt, int64_t F, int64_t C, int64_t H,  \
        int64_t W, int64_t O, int64_t k, int64_t pad, int cl, double* xsum, const uint8_t* xq,   \
        int64_t nthreads);                                                                      \
void spike_linear_fwd_##SUF(const T_* x, const T_* wt, T_* y, int64_t F, int64_t C, int64_t O,   \
        int64_t nthreads);                                                                      \
void spike_linear_wgrad_##SUF(const T_* x, const T_* g, T_* dwt, int64_t F, int64_t C,           \
        int64_t O, const uint8_t* xq, int64_t nthreads);                                        \
void spike_stats_##SUF(const T_* x, int64_t F, int64_t fin, double* xsum, uint8_t* packed,       \
        int64_t* flags, int64_t nthreads);                                                      \
void conv_neuron_fwd_##SUF(const T_* x, const T_* wt, int64_t n, int64_t steps, int64_t C,       \
        int64_t H, int64_t W, int64_t O, int64_t k, int64_t pad, int xcl, const T_* off,         \
        const T_* mask, T_* v, T_* s, int exact, double a, double theta, int64_t keep,           \
        int64_t ith, int delay, int64_t pk, double pscale, int qcur, int64_t nthreads);          \
void conv_neuron_bwd_wgrad_##SUF(const T_* x, const uint8_t* xq, const T_* v, const T_* gs,      \
        const T_* mask, T_* dwt, double* xsum, T_* sub_out, const T_* inside, int64_t n,         \
        int64_t steps, int64_t C, int64_t H, int64_t W, int64_t O, int64_t k, int64_t pad, int xcl, \
        double a, double theta, double tau, double c, int64_t pk, double pscale, int64_t nthreads);

SNN_DECLARE_DENSE(float, f32)
SNN_DECLARE_DENSE(double, f64)

/* ---- event-driven exact-mode network (event_*.c, see event.h) ---------------------------- */
/* One layer: its shape, lava-exact parameters, weights and the states that persist between
   calls (the caller allocates them and zeroes them to reset). */
typedef struct {
    int64_t type;                    /* 0 pool, 1 conv, 2 dense */
    int64_t in_c, in_h, in_w, out_c, out_h, out_w, k, pad;
    int64_t keep_c, keep_v, theta;   /* integer decays kept (4096 - D), threshold in 1/4096 */
    int64_t stage;                   /* pipeline stage (thread) when batch < threads */
    int64_t in_cf;                   /* input ids are channel-first (c*H*W + pix), else pix*C + c */
    int64_t ring;                    /* slots of the spike-list ring (>= 2) */
    int64_t pool_w;                  /* pool: the weight (1/32 units) */
    int64_t acc16;                   /* acc holds int16 (the caller proved |synaptic input| < 2^15) */
    const void* w;                   /* 1/32 units, int8 (int16 for a conv with acc16); conv:
                                        [in_c][ky][k-1-kx][out_c] (kx reversed, so one tap row is one
                                        contiguous run of outputs); dense: [in][out] */
    const int32_t* map;              /* input id -> pool: output neuron or -1; conv: 4 int32 (acc
                                        offset and weight offset of its first tap row, rows, row length) */
    const int32_t* bias;             /* [n] subtracted from U (1/4096 units), per neuron: one per
                                        channel, so bias[i] = bias[i % out_c] (channel-last) */
    int32_t* acc;                    /* [B][n] synaptic input, 1/32 units, channel-last (int16 if acc16) */
    int32_t* u; int32_t* v;          /* [B][n] states (v post-reset) */
    int32_t* spk;                    /* [B][ring][n] spike lists by step */
    int64_t* nspk;                   /* [B][ring] */
    int64_t* count;                  /* [B] spikes emitted by this layer */
} layer_t;


/* An event list: n packed records of x (u16), y (u16), t (i64, microseconds), p (u8) at the
   given byte offsets (snnstudy.data.types.EVENT_DTYPE; unaligned: read with memcpy), binned into
   steps of dt_us from t0_us, coordinates scaled from the sensor's size to the input's. */
typedef struct {
    const uint8_t* base;
    int64_t n, stride, off_x, off_y, off_t, off_p;
    int64_t t0_us, dt_us, sensor_w, sensor_h, binary;
} ev_list_t;

int64_t snn_event_run_list(layer_t* layers, int64_t n_layers, const ev_list_t* list, int64_t steps, int64_t t0,
                           float* out, int64_t nthreads);
int64_t snn_event_layer0_ahead(const layer_t* layers);
void snn_event_run(layer_t* layers, int64_t n_layers, const uint8_t* x, int64_t batch, int64_t steps,
                   int64_t n_in, int64_t t0, float* out, int64_t nthreads);

#endif
