/* Prophesee EVT 3.0 state machine, loaded with ctypes by snnstudy/data/readers/_native.py; the
   word types and the numpy path that gives the same events are in evt3.py. */
#include <stdint.h>
#include <string.h>

/* state: y, base_x, vpol, high, epoch, hbase, t (t, hbase < 0: no TIME_HIGH yet; y < 0: no row)
   events are written packed as numpy's EVENT_DTYPE: u16 x, u16 y, i64 t, u8 p (13 bytes) */
int64_t evt3_decode(const uint16_t* w, int64_t n, int64_t* st, int64_t word0,
                    uint8_t* ev, int64_t* idx, int64_t cap,
                    int64_t* tt, uint8_t* tp, uint8_t* tid, int64_t tcap, int64_t* ntrig) {
    int64_t y = st[0], base_x = st[1], vpol = st[2], high = st[3], epoch = st[4], hbase = st[5], t = st[6];
    int64_t m = 0, k = 0;
    for (int64_t i = 0; i < n; ++i) {
        const uint16_t word = w[i];
        const int64_t pay = word & 0xFFF;
        switch (word >> 12) {
        case 0x0: y = pay & 0x7FF; break;                                   /* ADDR_Y */
        case 0x2:                                                            /* ADDR_X */
            if (t >= 0 && y >= 0 && m < cap) {
                uint8_t* e = ev + 13 * m;
                uint16_t x16 = (uint16_t)(pay & 0x7FF), y16 = (uint16_t)y;
                uint8_t p8 = (uint8_t)((pay >> 11) & 1);
                memcpy(e, &x16, 2); memcpy(e + 2, &y16, 2); memcpy(e + 4, &t, 8); e[12] = p8;
                idx[m++] = word0 + i;
            }
            break;
        case 0x3: base_x = pay & 0x7FF; vpol = (pay >> 11) & 1; break;      /* VECT_BASE_X */
        case 0x4: case 0x5: {                                                /* VECT_12, VECT_8 */
            const int nb = (word >> 12) == 0x4 ? 12 : 8;
            int64_t mask = nb == 12 ? pay : (pay & 0xFF);
            if (t >= 0 && y >= 0) {
                uint16_t y16 = (uint16_t)y;
                uint8_t p8 = (uint8_t)vpol;
                for (int b = 0; b < nb && m < cap; ++b) {
                    if (!((mask >> b) & 1)) continue;
                    uint8_t* e = ev + 13 * m;
                    uint16_t x16 = (uint16_t)(base_x + b);
                    memcpy(e, &x16, 2); memcpy(e + 2, &y16, 2); memcpy(e + 4, &t, 8); e[12] = p8;
                    idx[m++] = word0 + i;
                }
            }
            base_x += nb;
            break;
        }
        case 0x6: t = hbase + pay; break;                                   /* TIME_LOW */
        case 0x8:                                                            /* TIME_HIGH */
            if (high >= 0 && pay < high) epoch += 1;
            high = pay;
            hbase = (epoch << 24) | (pay << 12);
            t = hbase;
            break;
        case 0xA:                                                            /* EXT_TRIGGER */
            if (t >= 0 && k < tcap) {
                tt[k] = t; tp[k] = (uint8_t)(pay & 1); tid[k] = (uint8_t)((pay >> 8) & 0xF); ++k;
            }
            break;
        default: break;                                                      /* others, continued */
        }
    }
    st[0] = y; st[1] = base_x; st[2] = vpol; st[3] = high; st[4] = epoch; st[5] = hbase; st[6] = t;
    *ntrig = k;
    return m;
}
