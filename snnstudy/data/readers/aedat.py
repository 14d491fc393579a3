"""AEDAT 2.0 (jAER) and 3.1 (cAER/DV) event files, decoded in bulk with numpy; AEDAT 4 (DV)
through :mod:`.aedat4`.

The version is always sniffed from the first header line; the layouts share nothing but
the ``#`` header convention. Decoded events are checked for plausibility (coordinates on the
sensor, time steps back within :data:`.integrity.MAX_BACKSTEP_US`): a file that fails is
corrupt, and the error gives the byte offset of the first bad event.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..types import EVENT_DTYPE
from .common import AedatInfo, MappedFile
from .errors import DataFormatError
from .evt3 import TRIGGER_DTYPE
from .integrity import MAX_BACKSTEP_US, first_violation

PACKET_HEADER = np.dtype(
    [
        ("type", "<i2"),
        ("source", "<i2"),
        ("size", "<i4"),
        ("ts_offset", "<i4"),
        ("ts_overflow", "<i4"),
        ("capacity", "<i4"),
        ("number", "<i4"),
        ("valid", "<i4"),
    ]
)
POLARITY_EVENT = 1
# Sensor sizes of the cameras a 3.1 ``#Source`` line may name, as (width, height).
KNOWN_SENSORS = {"DVS128": (128, 128), "DAVIS240": (240, 180), "DAVIS346": (346, 260), "DVXPLORER": (640, 480)}


def _read_header(path: Path, buf: bytes) -> tuple[list[str], int]:
    """Header lines (without line ends) and the offset of the first binary byte."""
    lines, pos = [], 0
    while pos < len(buf) and buf[pos : pos + 1] == b"#":
        end = buf.find(b"\n", pos)
        if end < 0:
            raise DataFormatError(path, "header line without a line end (truncated header?)")
        lines.append(buf[pos:end].rstrip(b"\r").decode("latin-1"))
        pos = end + 1
        if lines[-1].startswith("#!END-HEADER"):
            break
    return lines, pos


def sniff_version(path: str | Path) -> str:
    """'2.0', '3.1', ... from the ``#!AER-DAT`` magic; raises if the file has none."""
    path = Path(path)
    with open(path, "rb") as f:
        first = f.readline(64)
    if not first.startswith(b"#!AER-DAT"):
        raise DataFormatError(path, f"not an AEDAT file (magic {first[:12]!r}, expected b'#!AER-DAT')")
    return first[9:].strip().decode("latin-1")


def read_aedat(path: str | Path, **kw) -> tuple[np.ndarray, AedatInfo]:
    """Events of an AEDAT 2.0 or 3.x file, whichever the magic says."""
    version = sniff_version(path)
    if version.startswith("4."):
        from .aedat4 import read_aedat4

        kw.pop("honour_valid", None)
        return read_aedat4(path, **kw)
    if version.startswith("3."):
        return read_aedat31(path, **kw)
    if version.startswith("2."):
        kw.pop("honour_valid", None)
        return read_aedat2(path, **kw)
    raise DataFormatError(path, f"AEDAT version {version!r} is not supported (2.0, 3.1 and 4.0 are)")


def read_aedat31(
    path: str | Path, sensor_size: tuple[int, int] | None = None, honour_valid: bool = False,
    max_backstep_us: int = MAX_BACKSTEP_US,
) -> tuple[np.ndarray, AedatInfo]:
    """Polarity events of an AEDAT 3.1 file.

    Other packet types (special, frame, IMU) are skipped by their declared size. The valid bit
    is ignored by default because common writers leave it 0; ``honour_valid`` drops invalid
    events. Coordinates are checked against ``sensor_size`` (width, height), or the size of the
    camera named in the ``#Source`` line; times may step back by ``max_backstep_us`` at most.
    """
    path = Path(path)
    with open(path, "rb") as f, MappedFile(f) as buf:
        return _read_aedat31(path, buf, sensor_size, honour_valid, max_backstep_us)


def _read_aedat31(path: Path, buf, sensor_size, honour_valid, max_backstep_us) -> tuple[np.ndarray, AedatInfo]:
    if not buf[:10].startswith(b"#!AER-DAT3"):
        raise DataFormatError(path, f"not an AEDAT 3.x file (magic {buf[:12]!r})")
    header, pos = _read_header(path, buf)
    if not header or not header[-1].startswith("#!END-HEADER"):
        raise DataFormatError(path, "AEDAT 3.1 header has no #!END-HEADER line")
    sensor_size, size_from = _sensor_size_31(header, sensor_size)
    info = AedatInfo(version="3.1", header=header, width=0, height=0, size_from=size_from)
    chunks, overflows, starts = _polarity_packets(path, buf, pos, info)
    ev, valid, suspect = _decode_polarity(chunks, overflows, honour_valid, max_backstep_us, sensor_size)
    kept = None
    if valid is not None:
        kept = np.flatnonzero(valid)
        ev = ev[valid]
    counts = np.array([num for _, num in overflows], np.int64)
    first = np.cumsum(counts) - counts  # index of each chunk's first event

    def offset(i: int) -> int:
        j = int(kept[i]) if kept is not None else i
        c = int(np.searchsorted(first, j, side="right")) - 1
        return starts[c] + 8 * (j - int(first[c]))

    if suspect:
        _check(path, ev, sensor_size, max_backstep_us, offset)
    if sensor_size is not None:
        info.width, info.height = (int(v) for v in sensor_size)
    else:
        _set_size(path, ev, info, None)
    return ev, info


def _sensor_size_31(header: list[str], sensor_size):
    """(sensor size, where it came from): the one given, else the camera a ``#Source`` line
    names (the last such line), else None: the events' extent, which is only a lower bound."""
    size_from = "given (the source's config)"
    if sensor_size is None:
        for line in header:
            if line.startswith("#Source"):
                name = line.split(":", 1)[-1].strip().upper()
                sensor_size = next((s for k, s in KNOWN_SENSORS.items() if name.startswith(k)), None)
                size_from = f"header ({line.strip()})"
        if sensor_size is None:
            size_from = ("events: the largest coordinate + 1, a lower bound (the header names no known sensor; "
                         "give the size, e.g. inspect --sensor-size 128,128)")
    return sensor_size, size_from


def _polarity_packets(path: Path, buf, pos: int, info: AedatInfo):
    """Walk the packets from ``pos``: the polarity packets' words (two ``<u4`` per event), their
    (timestamp overflow, event count) and the byte offset of their first event. Other packet
    types are counted in ``info`` and skipped by their declared size; a truncated tail is read
    as far as it goes, with a warning."""
    chunks, overflows, starts = [], [], []
    n = len(buf)
    while pos < n:
        if n - pos < PACKET_HEADER.itemsize:
            # stacklevel 3: past this helper and _read_aedat31, to read_aedat31's line
            warnings.warn(f"{path}: {n - pos} trailing bytes after the last packet ignored", stacklevel=3)
            info.truncated = True
            break
        h = np.frombuffer(buf, PACKET_HEADER, 1, pos)[0]
        size, cap, num = int(h["size"]), int(h["capacity"]), int(h["number"])
        if size <= 0 or cap < 0 or num < 0 or num > cap:
            raise DataFormatError(
                path,
                f"garbled packet header at byte {pos}: size={size} capacity={cap} number={num}",
            )
        start, stop = pos + PACKET_HEADER.itemsize, pos + PACKET_HEADER.itemsize + cap * size
        info.packets += 1
        if stop > n:
            have = (n - start) // size
            warnings.warn(
                f"{path}: last packet truncated ({have} of {cap} events present); reading what is there",
                stacklevel=3,
            )
            info.truncated = True
            num = min(num, have)
        etype = int(h["type"])
        if etype == POLARITY_EVENT:
            if size != 8 or int(h["ts_offset"]) != 4:
                raise DataFormatError(
                    path, f"polarity packet at byte {pos} has event size {size}, ts offset {h['ts_offset']}"
                )
            chunks.append(np.frombuffer(buf, "<u4", 2 * num, start))
            overflows.append((int(h["ts_overflow"]), num))
            starts.append(start)
        else:
            info.skipped_packets[etype] = info.skipped_packets.get(etype, 0) + 1
        pos = stop
    return chunks, overflows, starts


def _decode_polarity(chunks, overflows, honour_valid: bool, max_backstep_us: int, sensor_size):
    """Events of the polarity packets, their valid bits (None unless ``honour_valid``), and
    whether the cheap per-packet test finds them suspect (so :func:`_check` must search them).

    Decoded packet by packet straight into the output: each packet's words stay in cache, and
    so does the plausibility check (maxima, steps back); only a suspect file is searched again.
    """
    ev = np.empty(sum(len(c) for c in chunks) // 2, EVENT_DTYPE)
    valid = np.empty(len(ev), bool) if honour_valid else None
    at, xmax, ymax, suspect, last = 0, 0, 0, False, None
    for raw, (over, num) in zip(chunks, overflows, strict=True):
        if not num:
            continue
        data, ts = raw[0::2], raw[1::2].view("<i4")
        out = ev[at : at + num]
        x, y = data >> 17, (data >> 2) & 0x7FFF
        t = ts.astype(np.int64)
        if over:
            t += np.int64(over) << 31
        out["x"], out["y"], out["p"], out["t"] = x, y, (data >> 1) & 1, t
        if valid is not None:
            valid[at : at + num] = data & 1
        xmax, ymax = max(xmax, int(x.max())), max(ymax, int(y.max()))
        step = int(np.diff(t).min()) if num > 1 else 0
        suspect |= int(t.min()) < 0 or step < -max_backstep_us or (last is not None and t[0] < last - max_backstep_us)
        last = int(t[-1])
        at += num
    if sensor_size is not None:
        suspect |= xmax >= int(sensor_size[0]) or ymax >= int(sensor_size[1])
    return ev, valid, suspect


def _check(path, ev, sensor_size, max_backstep_us, offset) -> None:
    """Raise at the first implausible event; ``offset(i)`` is event i's byte offset."""
    w, h = (int(s) for s in sensor_size) if sensor_size is not None else (None, None)
    bad = first_violation(ev, w, h, max_backstep_us)
    if bad is None:
        return
    i, why = bad
    if "outside" in why:
        why = (f"event coordinates x={int(ev['x'][i])}, y={int(ev['y'][i])} exceed the sensor size {w}x{h} "
               f"(corrupt data, or the wrong sensor size)")
    raise DataFormatError(path, f"corrupt data at byte {offset(i)}: {why}")


def _set_size(path, ev, info, sensor_size):
    if sensor_size is not None:
        w, h = (int(s) for s in sensor_size)
        if len(ev):
            mx, my = int(ev["x"].max()), int(ev["y"].max())
            if mx >= w or my >= h:
                raise DataFormatError(
                    path, f"event coordinates up to x={mx}, y={my} exceed the sensor size {w}x{h}"
                )
    elif len(ev):
        w, h = int(ev["x"].max()) + 1, int(ev["y"].max()) + 1
    else:
        w = h = 0
    info.width, info.height = w, h


def read_aedat2(path: str | Path, sensor_size: tuple[int, int] | None = (128, 128),
                max_backstep_us: int = MAX_BACKSTEP_US) -> tuple[np.ndarray, AedatInfo]:
    """Events of a jAER AEDAT 2.0 DVS128 file, in 3.1's orientation.

    jAER stores big-endian ``(address, timestamp)`` pairs; its DVS128 extractor mirrors x and
    puts the y origin at the bottom, and marks ON events with address bit 0 = 0. We undo both so
    a scene looks the same as from a 3.1 (DVS-Gesture) file: top-left origin, p = 1 for ON.

    A DVS128 address uses bits 0-14 (polarity, x, y) and bit 15 (a special / sync event, put in
    ``info.triggers``); a set bit above 15 means the bytes are not DVS128 events (corrupt, or
    another chip's layout) and is an error, as is a step back in time of more than
    ``max_backstep_us`` that is not a 32-bit wrap.
    """
    path = Path(path)
    with open(path, "rb") as f, MappedFile(f) as buf:
        return _read_aedat2(path, buf, sensor_size, max_backstep_us)


DVS128_SPECIAL = 0x8000  # address bit 15: a special (external sync) event


def _read_aedat2(path: Path, buf, sensor_size, max_backstep_us) -> tuple[np.ndarray, AedatInfo]:
    if not buf[:10].startswith(b"#!AER-DAT2"):
        raise DataFormatError(path, f"not an AEDAT 2.0 file (magic {buf[:12]!r})")
    header, pos = _read_header(path, buf)
    info = AedatInfo(version="2.0", header=header, width=0, height=0,
                     size_from="given (the source's config)" if sensor_size else "DVS128 (AEDAT 2.0's camera)")
    rest = (len(buf) - pos) % 8
    if rest:
        warnings.warn(f"{path}: {rest} trailing bytes (a truncated last event) ignored", stacklevel=2)
        info.truncated = True
    raw = np.frombuffer(buf, ">u4", (len(buf) - pos) // 8 * 2, pos)
    addr, ts = raw[0::2], raw[1::2]
    wide = np.flatnonzero(addr >> 16)
    if len(wide):
        i = int(wide[0])
        chip = next((ln.split(":", 1)[1].strip() for ln in header if ln.startswith("# AEChip:")), "unknown")
        raise DataFormatError(path, f"corrupt data at byte {pos + 8 * i}: address 0x{int(addr[i]):08x} has bits "
                                    f"above the DVS128 layout (bits 0-15; the header names chip {chip})")
    t = ts.astype(np.int64)
    if len(t) and np.any(np.diff(t) < 0):
        # jAER timestamps are 32-bit and wrap after ~71 min; unwrap the wraps we can see.
        wraps = np.concatenate([[0], np.cumsum(np.diff(t) < -(1 << 31))])
        t += wraps.astype(np.int64) << 32
    special = (addr & DVS128_SPECIAL) != 0
    kept = np.flatnonzero(~special) if special.any() else None
    if kept is not None:
        info.triggers = np.zeros(int(special.sum()), TRIGGER_DTYPE)
        info.triggers["t"], info.triggers["p"] = t[special], 1
        addr, t = addr[kept], t[kept]
    ev = np.empty(len(addr), EVENT_DTYPE)
    w, h = sensor_size or (128, 128)
    ev["x"] = (w - 1) - ((addr >> 1) & 0x7F)
    ev["y"] = (h - 1) - ((addr >> 8) & 0x7F)
    ev["p"] = 1 - (addr & 1)
    ev["t"] = t
    _check(path, ev, (w, h), max_backstep_us, lambda i: pos + 8 * (int(kept[i]) if kept is not None else i))
    _set_size(path, ev, info, (w, h))
    return ev, info
