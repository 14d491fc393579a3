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
# the native decoder writes events packed in this layout
assert EVENT_DTYPE.itemsize == 13 and [EVENT_DTYPE.fields[k][1] for k in "xytp"] == [0, 2, 4, 12]

ADDR_Y, ADDR_X, VECT_BASE_X, VECT_12, VECT_8, TIME_LOW, TIME_HIGH, EXT_TRIGGER = 0, 2, 3, 4, 5, 6, 8, 10
_BITS = np.arange(12, dtype=np.uint16)


class Evt3Decoder:
    """Decodes consecutive EVT3 buffers; state (row, time, base column) persists between calls.

    Events before the first TIME_HIGH of the stream have no defined time and are dropped, as
    are events before the first ADDR_Y (no defined row). A TIME_HIGH starts a new time with low
    bits 0 until the next TIME_LOW. The 24-bit clock is unwrapped: a TIME_HIGH that goes
    backwards counts one rollover of 2**24 us.
    """

    CHUNK = 1 << 15  # words per vectorised step (< 2**16, see ranks): temporaries stay in cache
    _UNKNOWN = -(1 << 50)  # time base before the first TIME_HIGH (any time built on it is < 0)

    def __init__(self, native: bool | None = None):
        """``native``: use the C state machine (None: when it builds; False: numpy only)."""
        from . import _native

        self.lib = _native.lib() if native is not False else None
        if native and self.lib is None:
            raise RuntimeError("the native EVT3 decoder is unavailable (no C compiler, or SNNSTUDY_NATIVE=0)")
        self.y = -1  # current row, -1 before the first ADDR_Y
        self.base_x = 0
        self.vpol = 0
        self.high = -1  # last TIME_HIGH payload, -1 before the first
        self.epoch = 0  # 2**24 us rollovers seen
        self.hbase = self._UNKNOWN  # (epoch << 24) | (high << 12)
        self.t = self._UNKNOWN  # current full time
        self.words = 0  # words decoded so far (the stream position of the next word)

    def decode(self, buf, with_index: bool = False):
        """CD events (EVENT_DTYPE, t in sensor microseconds) and external triggers of one buffer.

        ``with_index`` also returns each CD event's word position in the whole stream.
        """
        b = buf if isinstance(buf, bytes | bytearray | memoryview) else np.ascontiguousarray(buf, np.uint8)
        w = np.frombuffer(b, "<u2", len(b) // 2)
        if self.lib is not None:
            ev, trig, idx = self._decode_native(w)
            return (ev, trig, idx) if with_index else (ev, trig)
        parts = [self._decode(w[i : i + self.CHUNK]) for i in range(0, len(w), self.CHUNK)] or [self._decode(w)]
        if len(parts) == 1:
            ev, trig, idx = parts[0]
        else:
            ev, trig, idx = (np.concatenate([p[k] for p in parts]) for k in range(3))
        return (ev, trig, idx) if with_index else (ev, trig)

    def _decode_native(self, w: np.ndarray):
        typ = w >> 12
        cap = int(np.count_nonzero(typ == ADDR_X) + 12 * np.count_nonzero(typ == VECT_12)
                  + 8 * np.count_nonzero(typ == VECT_8))
        tcap = int(np.count_nonzero(typ == EXT_TRIGGER))
        ev, idx = np.empty(cap, EVENT_DTYPE), np.empty(cap, np.int64)
        tt, tp, tid = np.empty(tcap, np.int64), np.empty(tcap, np.uint8), np.empty(tcap, np.uint8)
        st = np.array([self.y, self.base_x, self.vpol, self.high, self.epoch, self.hbase, self.t], np.int64)
        k = np.zeros(1, np.int64)
        w = np.ascontiguousarray(w)
        m = self.lib.evt3_decode(w.ctypes.data, len(w), st.ctypes.data, self.words, ev.ctypes.data,
                                 idx.ctypes.data, cap, tt.ctypes.data, tp.ctypes.data, tid.ctypes.data,
                                 tcap, k.ctypes.data)
        self.y, self.base_x, self.vpol, self.high, self.epoch, self.hbase, self.t = (int(v) for v in st)
        self.words += len(w)
        k = int(k[0])
        trig = np.empty(k, TRIGGER_DTYPE)
        trig["t"], trig["p"], trig["id"] = tt[:k], tp[:k], tid[:k]
        return ev[:m], trig, idx[:m]

    def _decode(self, w: np.ndarray):
        """The numpy path, one chunk: CD events, triggers and CD word positions; the state moves on.

        The C decoder must give the same, bit for bit (the tests compare them): keep the two in step.
        """
        n = len(w)
        at = self.words
        self.words += n
        if n == 0:
            return np.zeros(0, EVENT_DTYPE), np.zeros(0, TRIGGER_DTYPE), np.zeros(0, np.int64)
        typ = w >> 12
        is_t, tv = self._times(w, typ)
        is_y, yv = self._rows(w, typ)
        # running counts of time words (low 16 bits) and row words (high 16 bits) in one pass:
        # numpy's cumsum is a scalar loop, so one is cheaper than two (CHUNK < 2**16)
        ranks = is_y.astype(np.int32)
        ranks <<= 16
        ranks += is_t

        np.cumsum(ranks, out=ranks)

        def state(i):  # (time, row) in force at word positions i
            r = ranks[i]
            return tv[r & 0xFFFF], yv[r >> 16]

        # --- single CD events (ADDR_X), the bulk of most streams
        xi = np.flatnonzero(typ == ADDR_X)
        (tx, yx), wx = state(xi), w[xi]
        ok = (tx >= 0) & (yx >= 0)
        if not ok.all():
            xi, tx, yx, wx = xi[ok], tx[ok], yx[ok], wx[ok]
        is_bv = (typ >= VECT_BASE_X) & (typ <= VECT_8)
        if is_bv.any():
            ev, idx = self._with_vectors(w, typ, is_bv, state, xi, tx, yx, wx)
        else:
            ev = np.empty(len(xi), EVENT_DTYPE)
            ev["x"], ev["y"], ev["t"], ev["p"] = wx & 0x7FF, yx, tx, (wx >> 11) & 1
            idx = xi.astype(np.int64)
        idx += at
        # --- external triggers
        ti = np.flatnonzero(typ == EXT_TRIGGER)
        tt, wt = state(ti)[0], w[ti]
        okt = tt >= 0
        trig = np.empty(np.count_nonzero(okt), TRIGGER_DTYPE)
        trig["t"], trig["p"], trig["id"] = tt[okt], wt[okt] & 1, (wt[okt] >> 8) & 0xF
        return ev, trig, idx

    def _times(self, w: np.ndarray, typ: np.ndarray):
        """Which words are TIME_LOW / TIME_HIGH, and ``tv``: ``tv[r]`` is the full time after the
        r-th of them (``tv[0]``: the time carried in). Moves the time state to the chunk's end."""
        is_t = (typ == TIME_LOW) | (typ == TIME_HIGH)
        tw = w[np.flatnonzero(is_t)]
        th = tw >= (TIME_HIGH << 12)  # the time words are 0x6... or 0x8...
        tp = (tw & 0xFFF).astype(np.int64)
        hpos = np.flatnonzero(th)
        highs = tp[hpos]
        hbase = np.empty(len(highs) + 1, np.int64)
        hbase[0] = self.hbase
        if len(highs):
            prev = np.empty_like(highs)
            prev[0], prev[1:] = self.high, highs[:-1]
            epochs = self.epoch + np.cumsum((highs < prev) & (prev >= 0))
            hbase[1:] = (epochs << 24) | (highs << 12)
            self.high, self.epoch, self.hbase = int(highs[-1]), int(epochs[-1]), int(hbase[-1])
        tv = np.empty(len(tw) + 1, np.int64)  # tv[r]: time after the r-th time word (0: carried)
        tv[0] = self.t
        tv[1:] = hbase[np.cumsum(th)] + tp  # a TIME_LOW adds its low bits to the last TIME_HIGH
        tv[1 + hpos] = hbase[1:]  # a TIME_HIGH itself: low bits 0
        self.t = int(tv[-1])
        return is_t, tv

    def _rows(self, w: np.ndarray, typ: np.ndarray):
        """Which words are ADDR_Y, and ``yv``: ``yv[r]`` is the row after the r-th of them
        (``yv[0]``: the row carried in). Moves the row state to the chunk's end."""
        is_y = typ == ADDR_Y
        yv = np.empty(np.count_nonzero(is_y) + 1, np.int32)
        yv[0] = self.y
        yv[1:] = w[np.flatnonzero(is_y)] & 0x7FF
        self.y = int(yv[-1])
        return is_y, yv

    def _with_vectors(self, w, typ, is_bv, state, xi, tx, yx, wx):
        """The vector events (12 / 8 bit masks from a running base column) merged in stream order
        with the single ones (``xi``, ``tx``, ``yx``, ``wx``): the events and their word positions.
        Moves the base column and vector polarity to the chunk's end."""
        bv = np.flatnonzero(is_bv)
        st, wb = typ[bv], w[bv]
        isb = st == VECT_BASE_X
        inc = np.where(st == VECT_12, 12, np.where(st == VECT_8, 8, 0))
        cum = np.cumsum(inc)
        seg = np.cumsum(isb)  # 0: the base carried from the previous buffer
        segbase = np.concatenate(([self.base_x], wb[isb] & 0x7FF)).astype(np.int64)
        segpol = np.concatenate(([self.vpol], (wb[isb] >> 11) & 1)).astype(np.uint8)
        segcum = np.concatenate(([0], cum[isb]))
        col0 = segbase[seg] + (cum - inc) - segcum[seg]
        last = seg[-1]
        self.base_x = int(segbase[last] + cum[-1] - segcum[last])
        self.vpol = int(segpol[last])
        vm = ~isb
        vi, col0, vpol = bv[vm], col0[vm], segpol[seg[vm]]
        tv_, yv_ = state(vi)
        mask = np.where(st[vm] == VECT_12, wb[vm] & 0xFFF, wb[vm] & 0xFF)
        mask[(tv_ < 0) | (yv_ < 0)] = 0
        rows, bits = np.nonzero((mask[:, None] >> _BITS) & 1)
        vwi = vi[rows]
        nx, nv = len(xi), len(vwi)
        px = np.arange(nx) + np.searchsorted(vwi, xi)  # merge in stream order
        pv = np.arange(nv) + np.searchsorted(xi, vwi)
        ev = np.empty(nx + nv, EVENT_DTYPE)
        for name, a, b, dt in (("x", wx & 0x7FF, col0[rows] + bits, np.uint16), ("y", yx, yv_[rows], np.uint16),
                               ("t", tx, tv_[rows], np.int64), ("p", (wx >> 11) & 1, vpol[rows], np.uint8)):
            col = np.empty(nx + nv, dt)  # scatter into a plain array, then one strided copy
            col[px], col[pv] = a, b
            ev[name] = col
        idx = np.empty(nx + nv, np.int64)
        idx[px], idx[pv] = xi, vwi
        return ev, idx


def encode_evt3(events: np.ndarray, triggers: np.ndarray | None = None, compact: bool = False) -> bytes:
    """An EVT3 stream of ``events`` (sorted by time), for tests, exports and benchmarks.

    The plain form writes TIME_HIGH, TIME_LOW, ADDR_Y, ADDR_X for every event (and merges
    ``triggers`` in by time). ``compact`` writes what a sensor does: time and row words only
    when they change, and VECT_BASE_X + VECT_12 words for runs of events that share time, row
    and polarity within one 12-column block (so the stream must be sorted by (t, y, p, x) for
    vectors to form).
    """
    if compact:
        if triggers is not None and len(triggers):
            raise ValueError("encode_evt3: compact streams carry no triggers")
        return _encode_compact(events)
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


def _encode_compact(events: np.ndarray) -> bytes:
    n = len(events)
    if n == 0:
        return b""
    t = events["t"].astype(np.int64)
    x, y, p = (events[k].astype(np.int64) for k in ("x", "y", "p"))
    blk = x // 12
    # a group: consecutive events with equal (t, y, p, x // 12) and increasing x
    new = np.ones(n, bool)
    new[1:] = (t[1:] != t[:-1]) | (y[1:] != y[:-1]) | (p[1:] != p[:-1]) | (blk[1:] != blk[:-1]) | (x[1:] <= x[:-1])
    g = np.flatnonzero(new)
    size = np.diff(np.r_[g, n])
    gt, gy, gp, gx = t[g], y[g], p[g], x[g]
    first = np.zeros(len(g), bool)
    first[0] = True
    new_high = first.copy()
    new_high[1:] = (gt[1:] >> 12) != (gt[:-1] >> 12)
    new_low = first.copy()
    new_low[1:] = gt[1:] != gt[:-1]
    new_low |= new_high & ((gt & 0xFFF) != 0)
    new_y = first.copy()
    new_y[1:] = gy[1:] != gy[:-1]
    vec = size > 1
    nw = new_high.astype(np.int64) + new_low + new_y + 1 + vec
    start = np.r_[0, np.cumsum(nw)[:-1]]
    out = np.empty(int(nw.sum()), np.uint16)
    pos = start.copy()
    for flag, word in (
        (new_high, (TIME_HIGH << 12) | ((gt >> 12) & 0xFFF)),
        (new_low, (TIME_LOW << 12) | (gt & 0xFFF)),
        (new_y, (ADDR_Y << 12) | (gy & 0x7FF)),
    ):
        out[pos[flag]] = word[flag]
        pos += flag
    single = ~vec
    out[pos[single]] = ((ADDR_X << 12) | (gp << 11) | gx)[single]
    base = blk[g] * 12
    out[pos[vec]] = ((VECT_BASE_X << 12) | (gp << 11) | base)[vec]
    member = np.repeat(np.arange(len(g)), size)
    mask = np.zeros(len(g), np.int64)
    np.bitwise_or.at(mask, member, 1 << (x - base[member]))
    out[pos[vec] + 1] = ((VECT_12 << 12) | mask)[vec]
    return out.astype("<u2").tobytes()
