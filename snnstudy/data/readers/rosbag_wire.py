"""Event and depth messages as bytes: the serialised layouts we read in place (ROS1 and CDR)
instead of through rosbags' per-event objects, their writer, and depth Images to millimetres.

Every fast path checks that the declared count fills the message exactly and returns None
otherwise, so the caller falls back to rosbags' full deserialisation.
"""

from __future__ import annotations

import numpy as np

from ..types import EVENT_DTYPE
from .errors import DataFormatError


def _stamp_ns(msg, recv_ns):
    st = getattr(getattr(msg, "header", None), "stamp", None)
    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec) if st is not None else 0
    return ns if ns > 0 else recv_ns


def _raw_stamp_ns(raw) -> int:
    """The header stamp of a serialised message, read in place: ROS1 (seq, sec, nsec) and CDR
    (4-byte encapsulation, sec, nanosec) both put it at bytes 4..12."""
    b = memoryview(raw)
    if len(b) < 12:
        return 0
    return int.from_bytes(b[4:8], "little") * 1_000_000_000 + int.from_bytes(b[8:12], "little")


_ROS1_EVENT = np.dtype([("x", "<u2"), ("y", "<u2"), ("s", "<u4"), ("ns", "<u4"), ("p", "u1")])
# CDR aligns each field to its size relative to the payload: the first Event of an array is
# 14 bytes (13 + 1 padding), every further one 16 (2 padding bytes before the 4-byte stamp).
_CDR_FIRST = np.dtype({"names": ["x", "y", "s", "ns", "p"], "formats": ["<u2", "<u2", "<i4", "<u4", "u1"],
                       "offsets": [0, 2, 4, 8, 12], "itemsize": 14})
_CDR_REST = np.dtype({"names": ["x", "y", "s", "ns", "p"], "formats": ["<u2", "<u2", "<i4", "<u4", "u1"],
                      "offsets": [0, 2, 6, 10, 14], "itemsize": 16})


def _event_array_layout(raw, cdr: bool):
    """(events offset, count, height, width) of a serialised (dvs|prophesee) EventArray, or None."""
    buf = memoryview(raw)
    base = 4 if cdr else 0  # CDR payloads start with a 4-byte encapsulation header
    hdr = 8 if cdr else 12  # ROS1 Header has a uint32 seq before the stamp
    if len(buf) < base + hdr + 4:
        return None
    flen = int.from_bytes(buf[base + hdr : base + hdr + 4], "little")
    off = base + hdr + 4 + flen
    if cdr:
        off = base + ((off - base + 3) & ~3)
    if off + 12 > len(buf):
        return None
    height = int.from_bytes(buf[off : off + 4], "little")
    width = int.from_bytes(buf[off + 4 : off + 8], "little")
    n = int.from_bytes(buf[off + 8 : off + 12], "little")
    off += 12
    size = (13 * n) if not cdr else (0 if n == 0 else 13 if n == 1 else 16 * n - 3)
    if off + size != len(buf):
        return None
    return off, n, height, width


def _event_array_raw(raw, cdr: bool):
    """Fast path: events (x, y, stamp ns, p) and (width, height) of a serialised EventArray."""
    lay = _event_array_layout(raw, cdr)
    if lay is None:
        return None
    off, n, height, width = lay
    ev = np.empty(n, EVENT_DTYPE)
    ns = np.empty(n, np.int64)
    if not cdr:
        a = np.frombuffer(raw, _ROS1_EVENT, n, off)
        parts = [(slice(0, n), a)]
    else:
        # the last element lacks its trailing padding byte: pad a copy by one
        body = bytes(memoryview(raw)[off:]) + b"\0"
        parts = [(slice(0, min(n, 1)), np.frombuffer(body, _CDR_FIRST, min(n, 1)))]
        if n > 1:
            parts.append((slice(1, n), np.frombuffer(body, _CDR_REST, n - 1, 14)))
    for sl, a in parts:
        ev["x"][sl], ev["y"][sl], ev["p"][sl] = a["x"], a["y"], a["p"]
        ns[sl] = a["s"].astype(np.int64) * 1_000_000_000 + a["ns"]
    return ev, ns, width, height


_ROS1_OLD_EVENT = np.dtype([("x", "<u2"), ("y", "<u2"), ("p", "u1"), ("t", "<i8")])  # packed, 13 bytes


def _event_buffer_raw_ros1(raw):
    """Fast path: events, sensor ns and header stamp (ns) of a ROS1 PropheseeEventBuffer, or None."""
    buf = memoryview(raw)
    if len(buf) < 20:
        return None
    sec, nsec, flen = (int.from_bytes(buf[k : k + 4], "little") for k in (4, 8, 12))
    off = 16 + flen
    if off + 4 > len(buf):
        return None
    n = int.from_bytes(buf[off : off + 4], "little")
    off += 4
    if off + 13 * n != len(buf):
        return None
    a = np.frombuffer(raw, _ROS1_OLD_EVENT, n, off)
    ev = np.empty(n, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"] = a["x"], a["y"], a["p"]
    return ev, a["t"].astype(np.int64) * 1000, sec * 1_000_000_000 + nsec


def event_array_bytes(events: np.ndarray, ns: np.ndarray, stamp_ns: int, width: int, height: int,
                      cdr: bool, frame_id: str = "camera", seq: int = 0) -> bytes:
    """Serialise a (dvs|prophesee) EventArray in bulk; the layout the fast reader expects."""
    fid = frame_id.encode() + (b"\0" if cdr else b"")
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if cdr:
        head = b"\x00\x01\x00\x00" + np.array([sec, nsec, len(fid)], "<u4").tobytes() + fid
        head += b"\0" * (-(len(head) - 4) % 4)
    else:
        head = np.array([seq, sec, nsec, len(fid)], "<u4").tobytes() + fid
    n = len(events)
    head += np.array([height, width, n], "<u4").tobytes()
    s, sub = np.divmod(np.asarray(ns, np.int64), 1_000_000_000)
    if not cdr:
        a = np.empty(n, _ROS1_EVENT)
        a["x"], a["y"], a["s"], a["ns"], a["p"] = events["x"], events["y"], s, sub, events["p"] > 0
        return head + a.tobytes()
    body = bytearray(0 if n == 0 else 14 + 16 * (n - 1))
    if n:
        first = np.frombuffer(body, _CDR_FIRST, 1, 0)
        rest = np.frombuffer(body, _CDR_REST, n - 1, 14)
        for sl, a in ((slice(0, 1), first), (slice(1, n), rest)):
            a["x"], a["y"], a["s"], a["ns"] = events["x"][sl], events["y"][sl], s[sl], sub[sl]
            a["p"] = events["p"][sl] > 0
    return head + bytes(body[: (16 * n - 3) if n > 1 else 13 * n])


def _image_mm(path, msg) -> np.ndarray:
    """A depth Image as (H, W) uint16 millimetres (16UC1 as is, 32FC1 metres scaled)."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8)
    enc = msg.encoding.upper()
    if enc in ("16UC1", "MONO16"):
        item, dt = 2, np.dtype(">u2" if msg.is_bigendian else "<u2")
    elif enc == "32FC1":
        item, dt = 4, np.dtype(">f4" if msg.is_bigendian else "<f4")
    else:
        raise DataFormatError(path, f"depth image encoding {msg.encoding!r} not supported (16UC1, 32FC1)")
    if len(data) < h * step or step < w * item:
        raise DataFormatError(path, f"depth image {w}x{h} step {step} has only {len(data)} bytes")
    img = data[: h * step].reshape(h, step)[:, : w * item].copy().view(dt).reshape(h, w)
    if enc == "32FC1":
        mm = np.nan_to_num(img.astype(np.float64) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
        return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)
    return img.astype(np.uint16)
