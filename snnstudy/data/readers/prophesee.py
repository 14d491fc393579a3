"""Prophesee Metavision ``.raw`` recordings: an ASCII header, then EVT 2.0 or EVT 3.0 words.

The header is lines ``% keyword value`` up to an optional ``% end`` (Metavision's RAW file
format page); the encoding comes from ``% format EVT3;height=720;width=1280`` or, in older
files, ``% evt 3.0``, and the sensor size from ``% geometry 1280x720`` or the format line.
EVT 3.0 is decoded by the same :class:`~.evt3.Evt3Decoder` as the EVT3 packets of ROS bags.

EVT 2.0 (Metavision's "EVT 2.0 Format" page) is little-endian 32-bit words, type in bits
31..28: ``0x0 CD_OFF`` / ``0x1 CD_ON`` (time low 6 bits in 27..22, x in 21..11, y in 10..0),
``0x8 EVT_TIME_HIGH`` (time bits 33..6 in 27..0), ``0xA EXT_TRIGGER`` (time low 6 bits in
27..22, channel id in 12..8, value in bit 0); ``0xE OTHERS`` and ``0xF CONTINUED`` carry no
events here.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..types import EVENT_DTYPE
from .common import MappedFile
from .errors import DataFormatError
from .evt3 import TRIGGER_DTYPE, Evt3Decoder
from .integrity import MAX_BACKSTEP_US, first_violation

CD_OFF, CD_ON, TIME_HIGH, EXT_TRIGGER = 0x0, 0x1, 0x8, 0xA
ENCODINGS = {"EVT2": ("evt2", 4), "EVT3": ("evt3", 2)}  # header name -> (our name, bytes per word)
_EVT_VERSIONS = {"2.0": "EVT2", "3.0": "EVT3", "2.1": "EVT21"}
CHUNK_BYTES = 1 << 25  # decoded a chunk at a time: temporaries stay bounded for big files


@dataclass
class RawInfo:
    """What the header says, and what decoding found."""

    encoding: str  # 'evt2' | 'evt3'
    header: dict[str, str]
    width: int
    height: int
    data_offset: int
    words: int = 0
    triggers: np.ndarray = field(default_factory=lambda: np.zeros(0, TRIGGER_DTYPE))
    truncated: bool = False
    geometry_from: str = "header"  # 'header' | 'sensor_size' | 'events'


def parse_header(path: Path, buf) -> tuple[dict[str, str], int]:
    """Header keywords and the offset of the first data byte."""
    head: dict[str, str] = {}
    pos = 0
    n = len(buf)
    while pos + 1 < n and buf[pos : pos + 2] == b"% ":
        end = buf.find(b"\n", pos, min(n, pos + 65536))
        if end < 0:
            raise DataFormatError(path, f"RAW header line at byte {pos} has no line end (truncated header?)")
        line = bytes(buf[pos + 2 : end]).rstrip(b"\r").decode("latin-1").strip()
        pos = end + 1
        if line == "end":
            break
        key, _, value = line.partition(" ")
        head[key] = value.strip()
    return head, pos


def encoding_of(path: Path, head: dict[str, str]) -> str:
    """'EVT2', 'EVT3', ... from ``% format`` or ``% evt``; raises when the header names none."""
    fmt = head.get("format", "").split(";", 1)[0].strip().upper()
    if not fmt and head.get("evt"):
        fmt = _EVT_VERSIONS.get(head["evt"], "EVT " + head["evt"])
    if not fmt:
        raise DataFormatError(path, "RAW header names no encoding (no '% format ...' or '% evt ...' line)")
    return fmt


def geometry_of(path: Path, head: dict[str, str]) -> tuple[int, int] | None:
    """(width, height) from ``% geometry WxH`` and the ``% format`` line's keys; they must agree."""
    found = []
    if "geometry" in head:
        w, sep, h = head["geometry"].lower().partition("x")
        if not (sep and w.strip().isdigit() and h.strip().isdigit()):
            raise DataFormatError(path, f"RAW header: bad geometry {head['geometry']!r} (expected WIDTHxHEIGHT)")
        found.append(("geometry", (int(w), int(h))))
    keys = dict(kv.split("=", 1) for kv in head.get("format", "").split(";")[1:] if "=" in kv)
    if "width" in keys or "height" in keys:
        try:
            found.append(("format", (int(keys["width"]), int(keys["height"]))))
        except (KeyError, ValueError):
            raise DataFormatError(path, f"RAW header: bad format line {head['format']!r}") from None
    sizes = {s for _, s in found}
    if len(sizes) > 1:
        raise DataFormatError(path, f"RAW header: geometry and format disagree ({dict(found)})")
    return sizes.pop() if sizes else None


class Evt2Decoder:
    """Decodes consecutive EVT 2.0 buffers; the time base persists between calls.

    Events before the first TIME_HIGH have no defined time and are dropped. A TIME_HIGH that
    falls by more than half its 28-bit range is the 34-bit clock rolling over (every ~4.8 h); a
    smaller fall is kept as a step back, for the integrity check to judge.
    """

    def __init__(self):
        self.high = -1  # last TIME_HIGH payload, -1 before the first
        self.epoch = 0  # rollovers of the 34-bit clock seen
        self.base = -1  # time base (us) of the last TIME_HIGH, unwrapped; -1 before the first
        self.words = 0

    def decode(self, buf, with_index: bool = False):
        """CD events (EVENT_DTYPE) and triggers (TRIGGER_DTYPE); ``with_index`` also returns
        each CD event's word position in the whole stream."""
        b = buf if isinstance(buf, bytes | bytearray | memoryview) else np.ascontiguousarray(buf, np.uint8)
        w = np.frombuffer(b, "<u4", len(b) // 4)
        at = self.words
        self.words += len(w)
        typ = w >> 28
        is_h = typ == TIME_HIGH
        highs = (w[is_h] & 0x0FFFFFFF).astype(np.int64)
        bases = np.empty(len(highs) + 1, np.int64)  # bases[r]: time base after the r-th TIME_HIGH
        bases[0] = self.base
        if len(highs):
            prev = np.empty_like(highs)
            prev[0], prev[1:] = self.high, highs[:-1]
            epochs = self.epoch + np.cumsum((prev >= 0) & (prev - highs > (1 << 27)))
            bases[1:] = ((epochs << 28) + highs) << 6
            self.high, self.epoch, self.base = int(highs[-1]), int(epochs[-1]), int(bases[-1])
        rank = np.cumsum(is_h)  # TIME_HIGH words at or before each word
        ci = np.flatnonzero(typ <= CD_ON)
        t = bases[rank[ci]] + ((w[ci] >> 22) & 0x3F)
        ok = bases[rank[ci]] >= 0
        ci, t, wc = ci[ok], t[ok], w[ci[ok]]
        ev = np.empty(len(ci), EVENT_DTYPE)
        ev["x"], ev["y"], ev["t"], ev["p"] = (wc >> 11) & 0x7FF, wc & 0x7FF, t, wc >> 28
        ti = np.flatnonzero(typ == EXT_TRIGGER)
        tb = bases[rank[ti]]
        ti = ti[tb >= 0]
        wt = w[ti]
        trig = np.empty(len(ti), TRIGGER_DTYPE)
        trig["t"], trig["p"], trig["id"] = bases[rank[ti]] + ((wt >> 22) & 0x3F), wt & 1, (wt >> 8) & 0x1F
        return (ev, trig, ci.astype(np.int64) + at) if with_index else (ev, trig)


def encode_evt2(events: np.ndarray, triggers: np.ndarray | None = None) -> bytes:
    """The EVT 2.0 words of ``events`` (sorted by time) and ``triggers``, merged by time, with a
    TIME_HIGH word wherever bits 33..6 of the time change (and before the first event)."""
    if triggers is None:
        triggers = np.zeros(0, TRIGGER_DTYPE)
    n, k = len(events), len(triggers)
    t = np.concatenate([events["t"], triggers["t"]]).astype(np.int64)
    if n + k == 0:
        return b""
    if t.min() < 0 or np.any(np.diff(t[:n]) < 0):
        raise ValueError("encode_evt2: events need sorted, non-negative times")
    word = np.empty(n + k, np.uint32)
    low = (t & 0x3F).astype(np.uint32) << 22
    word[:n] = ((events["p"] > 0).astype(np.uint32) << 28) | low[:n] | \
        (events["x"].astype(np.uint32) << 11) | events["y"].astype(np.uint32)
    if k:
        word[n:] = (np.uint32(EXT_TRIGGER) << 28) | low[n:] | (triggers["id"].astype(np.uint32) << 8) | \
            (triggers["p"].astype(np.uint32) & 1)
    order = np.argsort(t, kind="stable")
    t, word = t[order], word[order]
    high = t >> 6
    new = np.ones(len(t), bool)
    new[1:] = high[1:] != high[:-1]
    out = np.empty(len(t) + int(new.sum()), np.uint32)
    pos = np.arange(len(t)) + np.cumsum(new)  # each word's slot, after its TIME_HIGH if any
    out[pos[new] - 1] = (np.uint32(TIME_HIGH) << 28) | (high[new] & 0x0FFFFFFF).astype(np.uint32)
    out[pos] = word
    return out.astype("<u4").tobytes()


def read_raw(
    path: str | Path, sensor_size: tuple[int, int] | None = None, max_backstep_us: int = MAX_BACKSTEP_US,
    native: bool | None = None,
) -> tuple[np.ndarray, RawInfo]:
    """CD events (t in sensor microseconds) and triggers of a Metavision RAW file.

    The sensor size is the header's; ``sensor_size`` (width, height) is used when the header
    has none and must agree when it has one; without either it is inferred from the events.
    Coordinates must lie on the sensor and time may step back by ``max_backstep_us`` at most.
    ``native`` picks the EVT3 decoder as :class:`~.evt3.Evt3Decoder` does.
    """
    path = Path(path)
    with open(path, "rb") as f, MappedFile(f) as buf:
        head, pos = parse_header(path, buf)
        if not head:
            raise DataFormatError(path, f"not a Prophesee RAW file (no '% ' header; starts with {bytes(buf[:12])!r})")
        enc = encoding_of(path, head)
        if enc not in ENCODINGS:
            raise DataFormatError(path, f"RAW encoding {enc} is not supported (EVT2 and EVT3 are)")
        name, size = ENCODINGS[enc]
        geom = geometry_of(path, head)
        if geom and sensor_size and tuple(int(v) for v in sensor_size) != geom:
            raise DataFormatError(path, f"RAW header geometry {geom[0]}x{geom[1]} differs from the configured "
                                        f"sensor size {sensor_size[0]}x{sensor_size[1]}")
        info = RawInfo(name, head, 0, 0, pos)
        dec = Evt3Decoder(native) if name == "evt3" else Evt2Decoder()
        n = len(buf) - pos
        info.words = n // size
        if n % size:
            warnings.warn(f"{path}: {n % size} trailing bytes (a cut-off last word) ignored", stacklevel=2)
            info.truncated = True
        step = CHUNK_BYTES - CHUNK_BYTES % size
        parts = [dec.decode(buf[a : min(a + step, pos + info.words * size)], with_index=True)
                 for a in range(pos, pos + info.words * size, step)]
    ev = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, EVENT_DTYPE)
    idx = np.concatenate([p[2] for p in parts]) if parts else np.zeros(0, np.int64)
    info.triggers = np.concatenate([p[1] for p in parts]) if parts else info.triggers
    w, h = geom or (tuple(int(v) for v in sensor_size) if sensor_size else (None, None))
    info.geometry_from = "header" if geom else "sensor_size" if sensor_size else "events"
    bad = first_violation(ev, w, h, max_backstep_us)
    if bad is not None:
        i, why = bad
        raise DataFormatError(path, f"corrupt data at byte {pos + size * int(idx[i])}: {why}")
    if w is None:
        w, h = (int(ev["x"].max()) + 1, int(ev["y"].max()) + 1) if len(ev) else (0, 0)
    info.width, info.height = w, h
    return ev, info
