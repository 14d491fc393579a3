"""Vectorised, stateful decoder for Prophesee's EVT 3.0 16-bit word stream.

EVT3 is a state machine: a word sets the current row, time or base column and later words
emit events relative to that state, which carries over from one ROS message to the next. We
decode a whole message at once with forward-filled state arrays instead of a Python loop.

Word types (bits 15..12), payload in bits 11..0:
``0x0 ADDR_Y`` (y in 10..0), ``0x2 ADDR_X`` (polarity in 11, x in 10..0: one CD event),
``0x3 VECT_BASE_X`` (polarity 11, x 10..0), ``0x4 VECT_12`` / ``0x5 VECT_8`` (bit masks of
events at base_x + i; base_x then advances by 12 / 8), ``0x6 TIME_LOW`` and ``0x8 TIME_HIGH``
(low / high 12 bits of a 24-bit microsecond clock), ``0xA EXT_TRIGGER`` (value in bit 0, channel
id in 11..8). Other types (continued, others) carry no events here.
"""

from __future__ import annotations

import numpy as np

from ..types import EVENT_DTYPE

TRIGGER_DTYPE = np.dtype([("t", "<i8"), ("p", "u1"), ("id", "u1")])

ADDR_Y, ADDR_X, VECT_BASE_X, VECT_12, VECT_8, TIME_LOW, TIME_HIGH, EXT_TRIGGER = 0, 2, 3, 4, 5, 6, 8, 10
_BITS = np.arange(12, dtype=np.uint16)


class Evt3Decoder:
    """Decodes consecutive EVT3 buffers; state (row, time, base column) persists between calls.

    Events before the first TIME_HIGH of the stream have no defined time and are dropped, as
    are events before the first ADDR_Y (no defined row). The 24-bit clock is unwrapped: a
    TIME_HIGH that goes backwards counts one rollover of 2**24 us.
    """

    def __init__(self):
        self.y = -1
        self.base_x = 0
        self.vpol = 0
        self.high = -1  # last TIME_HIGH payload, -1 before the first
        self.low = 0
        self.epoch = 0
        self.words = 0
        self._ar = np.zeros(0, np.int32)

    CHUNK = 1 << 18  # words per vectorised step: keeps temporaries in cache

    def decode(self, buf) -> tuple[np.ndarray, np.ndarray]:
        """CD events (EVENT_DTYPE, t in sensor microseconds) and external triggers of one buffer."""
        b = np.asarray(buf, np.uint8) if not isinstance(buf, bytes | bytearray | memoryview) else buf
        w = np.frombuffer(b, "<u2", len(b) // 2)
        self.words += len(w)
        if len(w) <= self.CHUNK:
            return self._decode(w)
        parts = [self._decode(w[i : i + self.CHUNK]) for i in range(0, len(w), self.CHUNK)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def _decode(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(w)
        if n == 0:
            return np.zeros(0, EVENT_DTYPE), np.zeros(0, TRIGGER_DTYPE)
        if len(self._ar) < n:
            self._ar = np.arange(n, dtype=np.int32)
        ar = self._ar[:n]
        typ = w >> 12
        pay = (w & 0xFFF).astype(np.int32)

        def last(mask):  # index of the last word of a kind at or before each word, -1 if none
            return np.maximum.accumulate(np.where(mask, ar, -1))

        # Forward-filled state via ranks: rank[i] = how many state words of a kind are at or
        # before word i, so state at i is values[rank[i]] with values[0] the carried state.
        is_high = typ == TIME_HIGH
        is_low = typ == TIME_LOW
        is_y = typ == ADDR_Y
        hpos, lpos, ypos = np.flatnonzero(is_high), np.flatnonzero(is_low), np.flatnonzero(is_y)
        rh = np.cumsum(is_high, dtype=np.int32)
        rl = np.cumsum(is_low, dtype=np.int32)
        ry = np.cumsum(is_y, dtype=np.int32)
        highs = pay[hpos].astype(np.int64)
        prev = np.concatenate([[self.high], highs[:-1]])
        epochs = self.epoch + np.cumsum((highs < prev) & (prev >= 0))
        # time base after each TIME_HIGH (index 0: carried), and the low bits of each TIME_LOW
        hbase = np.concatenate([[(self.epoch << 24) | (max(self.high, 0) << 12)], (epochs << 24) | (highs << 12)])
        hknown = np.concatenate([[self.high >= 0], np.ones(len(hpos), bool)])
        hposx = np.concatenate([[-1], hpos])
        lows = np.concatenate([[self.low], pay[lpos]])
        lposx = np.concatenate([[-1], lpos])
        yvals = np.concatenate([[self.y], pay[ypos] & 0x7FF])

        def time_at(i):
            h, lo = rh[i], rl[i]
            # the low bits count only if that TIME_LOW follows the governing TIME_HIGH
            low = np.where(lposx[lo] > hposx[h], lows[lo], np.where(h > 0, 0, lows[lo]))
            return hbase[h] + low, hknown[h]

        def y_at(i):
            return yvals[ry[i]]

        is_base = typ == VECT_BASE_X
        is_x = typ == ADDR_X
        is_v = (typ == VECT_12) | (typ == VECT_8)
        ib = last(is_base) if is_v.any() else None

        # --- single CD events (ADDR_X), the bulk of most streams
        xi = np.flatnonzero(is_x)
        tx, okx = time_at(xi)
        yx = y_at(xi)
        okx &= yx >= 0
        parts = []
        px = pay[xi]
        parts.append((xi[okx], px[okx] & 0x7FF, yx[okx], tx[okx], px[okx] >> 11))
        # --- vector events: 12 / 8 bit masks from a running base column
        if ib is not None:
            inc = np.where(typ == VECT_12, 12, np.where(typ == VECT_8, 8, 0)).astype(np.int32)
            cum = np.cumsum(inc)
            vi = np.flatnonzero(is_v)
            bi = ib[vi]
            bic = np.maximum(bi, 0)
            col0 = np.where(bi >= 0, (pay[bic] & 0x7FF) + (cum[vi] - inc[vi]) - cum[bic],
                            self.base_x + cum[vi] - inc[vi])
            vp = np.where(bi >= 0, pay[bic] >> 11, self.vpol)
            tv, okv = time_at(vi)
            yv = y_at(vi)
            okv &= yv >= 0
            mask = np.where(typ[vi] == VECT_12, pay[vi], pay[vi] & 0xFF)
            mask[~okv] = 0
            rows, bits = np.nonzero((mask[:, None] >> _BITS) & 1)
            parts.append((vi[rows], col0[rows] + bits, yv[rows], tv[rows], vp[rows]))
            last_b = ib[-1]
            if last_b >= 0:
                self.base_x = int((pay[last_b] & 0x7FF) + cum[-1] - cum[last_b])
                self.vpol = int(pay[last_b] >> 11)
            else:
                self.base_x = int(self.base_x + cum[-1])
        elif is_base.any():
            lb = int(np.flatnonzero(is_base)[-1])
            self.base_x, self.vpol = int(pay[lb] & 0x7FF), int(pay[lb] >> 11)

        if len(parts) == 1:
            _, xs, ys, ts, ps = parts[0]
        else:
            order = np.argsort(np.concatenate([p[0] for p in parts]), kind="stable")
            xs, ys, ts, ps = (np.concatenate([p[k] for p in parts])[order] for k in range(1, 5))
        ev = np.empty(len(xs), EVENT_DTYPE)
        ev["x"], ev["y"], ev["t"], ev["p"] = xs, ys, ts, ps

        ti = np.flatnonzero(typ == EXT_TRIGGER)
        tt, okt = time_at(ti)
        ti, tt = ti[okt], tt[okt]
        trig = np.empty(len(ti), TRIGGER_DTYPE)
        trig["t"], trig["p"], trig["id"] = tt, pay[ti] & 1, pay[ti] >> 8

        # --- carry state to the next buffer
        end = np.array([n - 1])
        self.y = int(y_at(end)[0])
        t_end, _ = time_at(end)
        if len(highs):
            self.high, self.epoch = int(highs[-1]), int(epochs[-1])
        self.low = int(t_end[0] & 0xFFF)  # carried low bits (0 right after a TIME_HIGH)
        return ev, trig


def encode_evt3(events: np.ndarray, triggers: np.ndarray | None = None) -> bytes:
    """A plain EVT3 stream (TIME_HIGH/TIME_LOW/ADDR_Y/ADDR_X words) for tests and benchmarks.

    Events must be sorted by time. Vector words are not produced; the decoder handles them.
    """
    t = events["t"].astype(np.int64)
    n = len(events)
    hi, lo = (t >> 12) & 0xFFF, t & 0xFFF
    words = np.empty((n, 4), np.uint16)
    words[:, 0] = (TIME_HIGH << 12) | hi
    words[:, 1] = (TIME_LOW << 12) | lo
    words[:, 2] = (ADDR_Y << 12) | (events["y"].astype(np.uint16) & 0x7FF)
    words[:, 3] = (ADDR_X << 12) | (events["p"].astype(np.uint16) << 11) | (events["x"].astype(np.uint16) & 0x7FF)
    out = words.ravel()
    if triggers is not None and len(triggers):
        tt = triggers["t"].astype(np.int64)
        tw = np.empty((len(tt), 3), np.uint16)
        tw[:, 0] = (TIME_HIGH << 12) | ((tt >> 12) & 0xFFF)
        tw[:, 1] = (TIME_LOW << 12) | (tt & 0xFFF)
        tw[:, 2] = (EXT_TRIGGER << 12) | (triggers["id"].astype(np.uint16) << 8) | triggers["p"].astype(np.uint16)
        # merge by time, keeping each group of words together
        keys = np.concatenate([t, tt])
        order = np.argsort(keys, kind="stable")
        groups = [words[i] if i < n else tw[i - n] for i in order]
        out = np.concatenate(groups) if groups else out
    return out.astype("<u2").tobytes()
