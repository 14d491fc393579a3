"""AEDAT 4 recordings (iniVation DV: DVXplorer, DAVIS), read through iniVation's dv-processing.

An AEDAT 4 file is ``#!AER-DAT4.0\\r\\n``, a little-endian uint32 length and that many bytes of
``IOHeader`` FlatBuffer (compression, the byte position of the packet table, and an XML
``infoNode`` naming each stream), then packets: ``int32 stream id, int32 size`` and ``size``
bytes of (possibly LZ4 / ZSTD compressed) FlatBuffer. dv-processing decodes the packets; we
walk the packet headers ourselves, which is cheap, to name the byte offset of a bad packet,
to tell a truncated file from a corrupt one, and to count frames without decoding them.

dv-processing returns whatever a damaged packet decompresses to, so the decoded events are
checked like every other format's (:mod:`.integrity`).
"""

from __future__ import annotations

import struct
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..types import EVENT_DTYPE
from .common import AedatInfo, MappedFile
from .errors import DataFormatError
from .integrity import MAX_BACKSTEP_US, first_violation

MAGIC = b"#!AER-DAT4.0\r\n"
COMPRESSION = {0: "NONE", 1: "LZ4", 2: "LZ4_HIGH", 3: "ZSTD", 4: "ZSTD_HIGH"}
# DV's trigger types: 0 timestamp reset, 1/2 external signal rising/falling edge, 3 pulse,
# 4/5 generator rising/falling, 6/7 APS frame start/end, 8/9 APS exposure start/end
DV_TRIGGER_DTYPE = np.dtype([("t", "<i8"), ("type", "u1")])


@dataclass
class Stream:
    id: int
    name: str  # DV's output name: events, frames, imu, triggers, ...
    type: str  # DV's type identifier: EVTS, FRME, IMUS, TRIG, POSE, ...
    size: tuple[int, int] | None = None  # (width, height) of event and frame streams
    offsets: list[int] = field(default_factory=list)  # byte offset of each packet


@dataclass
class Aedat4Info(AedatInfo):
    """An AEDAT 4 file's streams; ``triggers`` has DV_TRIGGER_DTYPE, ``frames`` is filled when
    asked for (``read_aedat4(frames=True)``): a (F, H, W[, C]) array as stored (BGR for colour),
    or a list when the frame size changes."""

    compression: str = "NONE"
    camera: str = ""
    streams: list[Stream] = field(default_factory=list)
    event_stream: str | None = None
    frame_count: int = 0
    frames: np.ndarray | list | None = None
    frame_t_us: np.ndarray | None = None


def _table(buf, at: int):
    """Field reader of the FlatBuffer table at ``at``: field(index, fmt) -> value or None."""
    vt = at - struct.unpack_from("<i", buf, at)[0]
    vt_size = struct.unpack_from("<H", buf, vt)[0]

    def get(index: int):
        slot = 4 + 2 * index
        if slot + 2 > vt_size:
            return None
        off = struct.unpack_from("<H", buf, vt + slot)[0]
        return at + off if off else None

    return get


def _io_header(path: Path, buf) -> tuple[dict, int]:
    """(compression, data table position, info XML) and the offset of the first packet."""
    if bytes(buf[: len(MAGIC)]) != MAGIC:
        raise DataFormatError(path, f"not an AEDAT 4.0 file (magic {bytes(buf[:14])!r})")
    if len(buf) < len(MAGIC) + 4:
        raise DataFormatError(path, "AEDAT 4 file ends inside its header (truncated)")
    n = struct.unpack_from("<I", buf, len(MAGIC))[0]
    start = len(MAGIC) + 4
    end = start + n
    if end > len(buf) or n < 8:
        raise DataFormatError(path, f"AEDAT 4 IO header of {n} bytes does not fit the {len(buf)}-byte file "
                                    "(truncated or corrupt)")
    h = bytes(buf[start:end])
    try:
        get = _table(h, struct.unpack_from("<I", h, 0)[0])
        comp = get(0)
        table = get(1)
        info = get(2)
        out = {
            "compression": struct.unpack_from("<i", h, comp)[0] if comp is not None else 0,
            "data_table": struct.unpack_from("<q", h, table)[0] if table is not None else -1,
            "info": "",
        }
        if info is not None:
            s = info + struct.unpack_from("<I", h, info)[0]
            ln = struct.unpack_from("<I", h, s)[0]
            out["info"] = h[s + 4 : s + 4 + ln].decode("utf-8")
    except (struct.error, UnicodeDecodeError) as exc:
        raise DataFormatError(path, f"garbled AEDAT 4 IO header at byte {start}: {exc}") from None
    if out["compression"] not in COMPRESSION:
        raise DataFormatError(path, f"garbled AEDAT 4 IO header: compression code {out['compression']}")
    return out, end


def _streams(path: Path, xml: str) -> dict[int, Stream]:
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise DataFormatError(path, f"AEDAT 4 stream description is not valid XML: {exc}") from None
    out = {}
    for node in root.iterfind("./node[@name='outInfo']/node"):
        attrs = {a.get("key"): a.text or "" for a in node.iterfind("attr")}
        size = {a.get("key"): a.text or "" for a in node.iterfind("./node[@name='info']/attr")}
        try:
            sid = int(node.get("name", ""))
            wh = (int(size["sizeX"]), int(size["sizeY"])) if "sizeX" in size and "sizeY" in size else None
        except ValueError:
            raise DataFormatError(path, f"AEDAT 4 stream description has a bad stream id or size: "
                                        f"{node.get('name')!r} {size}") from None
        out[sid] = Stream(sid, attrs.get("originalOutputName", str(sid)), attrs.get("typeIdentifier", "?"), wh)
    if not out:
        raise DataFormatError(path, "AEDAT 4 header describes no streams")
    return out


def _walk(path: Path, buf, pos: int, end: int, streams: dict[int, Stream]) -> bool:
    """Record each packet's offset in its stream; True when the last packet is cut short."""
    while pos < end:
        if end - pos < 8:
            return True
        sid, size = struct.unpack_from("<ii", buf, pos)
        if sid not in streams or size <= 0:
            raise DataFormatError(path, f"garbled AEDAT 4 packet header at byte {pos}: stream {sid}, size {size} "
                                        f"(streams: {sorted(streams)})")
        if pos + 8 + size > end:
            return True
        streams[sid].offsets.append(pos)
        pos += 8 + size
    return False


def _bound_packets(path: Path, buf, streams: dict[int, Stream], compression: str) -> None:
    """dv-processing inflates each packet whole, however much it claims (a few KB of ZSTD make
    gigabytes): each is inflated here first, streaming, within what the bag readers allow a file
    of this size (rosbag_bounds.budget), and dropped."""
    if compression == "NONE":
        return
    from .rosbag_bounds import budget, decompress

    left = budget(len(buf))
    allowed = f"left of the {left} that a file of {len(buf)} bytes may inflate to"
    for s in streams.values():
        for pos in s.offsets:
            size = struct.unpack_from("<i", buf, pos + 4)[0]
            try:
                left -= len(decompress(compression.split("_")[0].lower(), bytes(buf[pos + 8 : pos + 8 + size]), left,
                                       f"the {s.name} packet at byte {pos}", allowed))
            except ValueError as exc:  # more than the budget left, or a cut or garbled stream
                raise DataFormatError(path, f"{compression} {exc}") from None


def _dv_error(exc: Exception) -> str:
    """dv-processing's message (a C++ location, the error and a stack trace) as one line."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    keep = [ln for ln in lines if not ln.startswith("/") and not ln[:1].isdigit() and ln != "Stacktrace:"]
    return " ".join(keep[:2]) or type(exc).__name__


def read_aedat4(
    path: str | Path, sensor_size: tuple[int, int] | None = None, frames: bool = False,
    max_backstep_us: int = MAX_BACKSTEP_US,
) -> tuple[np.ndarray, Aedat4Info]:
    """Events (EVENT_DTYPE, t in the file's microseconds since the epoch), triggers and, with
    ``frames``, the APS frames of an AEDAT 4 file.

    The event stream is the one named ``events``, else the first of type EVTS. Coordinates are
    checked against ``sensor_size`` (width, height), else the stream's declared size. A file
    whose last packet is cut short (an interrupted recording) is read up to it, with a warning.
    """
    path = Path(path)
    with open(path, "rb") as f, MappedFile(f) as buf:
        hdr, pos = _io_header(path, buf)
        streams = _streams(path, hdr["info"])
        table = hdr["data_table"]
        n = len(buf)
        if table > n:
            raise DataFormatError(path, f"AEDAT 4 file truncated: {n} bytes, but its packet table should be at "
                                        f"byte {table}")
        truncated = _walk(path, buf, pos, table if table >= 0 else n, streams)
        _bound_packets(path, buf, streams, COMPRESSION[hdr["compression"]])
    if truncated:
        warnings.warn(f"{path}: last AEDAT 4 packet truncated; reading the packets before it", stacklevel=2)
    info = Aedat4Info(version="4.0", header=[MAGIC.decode().strip()], width=0, height=0, truncated=truncated,
                      compression=COMPRESSION[hdr["compression"]], streams=list(streams.values()))
    info.packets = sum(len(s.offsets) for s in streams.values())
    ev_stream = next((s for s in streams.values() if s.type == "EVTS" and s.name == "events"),
                     next((s for s in streams.values() if s.type == "EVTS"), None))
    frame_stream = next((s for s in streams.values() if s.type == "FRME"), None)
    trig_stream = next((s for s in streams.values() if s.type == "TRIG"), None)
    for s in streams.values():
        if s not in (ev_stream, frame_stream, trig_stream) and s.offsets:
            info.skipped_packets[s.id] = len(s.offsets)
    info.frame_count = len(frame_stream.offsets) if frame_stream else 0

    try:
        import dv_processing as dv
    except ImportError as exc:
        raise ImportError(f"{path}: reading AEDAT 4 needs iniVation's dv-processing "
                          f"(pip install dv-processing): {exc}") from None
    try:
        rec = dv.io.MonoCameraRecording(str(path))
        info.camera = rec.getCameraName()
        ev, batches = _events(rec, ev_stream)
        info.triggers = _triggers(rec, trig_stream)
        if frames and frame_stream is not None:
            info.frames, info.frame_t_us = _frames(rec, frame_stream)
    except RuntimeError as exc:
        raise DataFormatError(path, f"dv-processing cannot read it: {_dv_error(exc)}") from None
    info.event_stream = ev_stream.name if ev_stream else None
    size = sensor_size or (ev_stream.size if ev_stream else None)
    w, h = (int(v) for v in size) if size else (None, None)
    bad = first_violation(ev, w, h, max_backstep_us)
    if bad is not None:
        i, why = bad
        raise DataFormatError(path, f"corrupt data in {_where(ev_stream, batches, i)}: {why}")
    if w is None and len(ev):
        w, h = int(ev["x"].max()) + 1, int(ev["y"].max()) + 1
    info.width, info.height = w or 0, h or 0
    return ev, info


def _where(stream: Stream, batches: np.ndarray, i: int) -> str:
    """Where event i is: its packet's byte offset when dv-processing's batches are the packets."""
    if len(batches) == len(stream.offsets):
        k = int(np.searchsorted(np.cumsum(batches), i, side="right"))
        return f"the {stream.name} packet at byte {stream.offsets[k]} (event {i})"
    return f"{stream.name} event {i}"


def _events(rec, stream: Stream | None) -> tuple[np.ndarray, np.ndarray]:
    """The stream's events and the size of each batch dv-processing returned."""
    if stream is None:
        return np.zeros(0, EVENT_DTYPE), np.zeros(0, np.int64)
    parts = []
    while (batch := rec.getNextEventBatch(stream.name)) is not None:
        parts.append(batch.numpy())
    ev = np.empty(sum(len(p) for p in parts), EVENT_DTYPE)
    at = 0
    for p in parts:
        out = ev[at : at + len(p)]
        out["x"], out["y"], out["t"], out["p"] = p["x"], p["y"], p["timestamp"], p["polarity"] != 0
        at += len(p)
    return ev, np.array([len(p) for p in parts], np.int64)


def _triggers(rec, stream: Stream | None) -> np.ndarray:
    rows = []
    if stream is not None:
        while (batch := rec.getNextTriggerBatch(stream.name)) is not None:
            # the trigger type is an int enum (pybind11 up to 2.0) or an Enum (2.1+): its value either way
            rows.extend((int(tr.timestamp), int(getattr(tr.type, "value", tr.type))) for tr in batch)
    return np.array(rows, DV_TRIGGER_DTYPE) if rows else np.zeros(0, DV_TRIGGER_DTYPE)


def _frames(rec, stream: Stream):
    imgs, ts = [], []
    while (fr := rec.getNextFrame(stream.name)) is not None:
        imgs.append(np.asarray(fr.image).copy())
        ts.append(int(fr.timestamp))
    t = np.array(ts, np.int64)
    if imgs and len({(i.shape, i.dtype) for i in imgs}) == 1:
        return np.stack(imgs), t
    return imgs, t
