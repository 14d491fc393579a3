"""Event + depth ROS bags (ROS1 ``.bag``, ROS2 ``.db3`` / ``.mcap``) via rosbags.

Message types are registered from the bag's own connection definitions (rosbags' AnyReader);
the event-camera types we know are added as a fallback for ROS2 bags that store none. Events
and depth frames are put on one clock: the ROS time of the recording, in microseconds from the
first message of either stream.

ROS2 storage: a ``metadata.yaml`` with an empty ``storage_identifier`` (as some recorders
write) gets the storage of its files from their magic (``\x89MCAP``, ``SQLite format 3\0``)
or suffix; a bare ``.mcap`` / ``.db3`` file, or one with another name but that magic, and a bag
folder that lost its metadata.yaml, open without one (rosbags reads the storage files alone).

Integrity: each message's header stamp must agree with its bag (index) time, and its events
with the stamps of its neighbours, within :data:`MESSAGE_TIME_TOLERANCE_US`; events must lie
on the sensor the messages declare. Overwritten bytes inside a message fail these checks
instead of decoding to events minutes away.

The parts live in their own modules, by concept: :mod:`.rosbag_types` (message definitions,
:class:`BagData`), :mod:`.rosbag_storage` (which bag a path is, and opening it),
:mod:`.rosbag_wire` (serialised messages read in place, depth images),
:mod:`.rosbag_checks` (the integrity checks) and :mod:`.rosbag_bounds` (decompression bounded
by the bag's size). This module reads the streams and puts them on
one clock; it re-exports the others' names, which sources, writers and tests import from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..types import EVENT_DTYPE
from .errors import DataFormatError
from .evt3 import TRIGGER_DTYPE, Evt3Decoder
from .rosbag_checks import MESSAGE_TIME_TOLERANCE_US, _check_messages, _check_stamps
from .rosbag_checks import _away as _away
from .rosbag_checks import _corrupt as _corrupt
from .rosbag_storage import MCAP_MAGIC as MCAP_MAGIC
from .rosbag_storage import SQLITE_MAGIC as SQLITE_MAGIC
from .rosbag_storage import STORAGE_SUFFIX as STORAGE_SUFFIX
from .rosbag_storage import _directory_reader as _directory_reader
from .rosbag_storage import _open, transient
from .rosbag_storage import _storage_by_content as _storage_by_content
from .rosbag_storage import bag_format as bag_format
from .rosbag_storage import list_topics as list_topics
from .rosbag_storage import storage_files as storage_files
from .rosbag_storage import storage_of as storage_of
from .rosbag_types import EVENT_TYPES, IMAGE_TYPE, PACKET_TYPES, BagData
from .rosbag_types import MSG_DEFS as MSG_DEFS
from .rosbag_types import _idl_with_includes as _idl_with_includes
from .rosbag_types import typestore_with_event_msgs as typestore_with_event_msgs
from .rosbag_wire import _CDR_FIRST as _CDR_FIRST
from .rosbag_wire import _CDR_REST as _CDR_REST
from .rosbag_wire import _ROS1_EVENT as _ROS1_EVENT
from .rosbag_wire import _ROS1_OLD_EVENT as _ROS1_OLD_EVENT
from .rosbag_wire import _event_array_layout as _event_array_layout
from .rosbag_wire import _event_array_raw, _event_buffer_raw_ros1, _image_mm, _raw_stamp_ns, _stamp_ns
from .rosbag_wire import event_array_bytes as event_array_bytes


def _pick(path, topics, wanted, kinds, what, prefer):
    if wanted:
        if wanted not in topics:
            raise DataFormatError(path, f"{what} topic {wanted!r} not in bag (topics: {topics})")
        if topics[wanted] not in kinds:
            raise DataFormatError(path, f"{what} topic {wanted!r} has type {topics[wanted]}, expected one of {kinds}")
        return wanted
    cands = sorted(t for t, ty in topics.items() if ty in kinds and (what != "depth" or "depth" in t))
    if not cands:
        return None
    for word in prefer:
        best = [t for t in cands if word in t]
        if best:
            return best[0]
    return cands[0]


def read_bag(
    path: str | Path,
    event_topic: str | None = None,
    depth_topic: str | None = None,
    need: tuple[str, ...] = (),
    time_tolerance_us: int | None = MESSAGE_TIME_TOLERANCE_US,
) -> BagData:
    """Decode the event and depth topics of a bag (auto-detected unless named).

    ``need`` lists the modalities ("event", "depth") whose absence is an error.
    ``time_tolerance_us`` bounds how far message times may disagree (see the module's doc);
    None skips the time checks (for a bag whose clocks drift apart, e.g. re-recorded at
    another playback rate); coordinates are checked regardless.
    """
    path = Path(path)
    with _open(path) as (reader, fmt):
        topics = {c.topic: c.msgtype for c in reader.connections}
        out = BagData(path=str(path), format=fmt, topics=topics)
        out.event_topic = _pick(path, topics, event_topic, EVENT_TYPES, "event", ("cd_events", "events"))
        out.depth_topic = _pick(
            path, topics, depth_topic, (IMAGE_TYPE,), "depth", ("image_rect_raw", "aligned_depth", "depth")
        )
        for mod, topic in (("event", out.event_topic), ("depth", out.depth_topic)):
            if mod in need and topic is None:
                raise DataFormatError(path, f"no {mod} topic found (topics: {topics})")
        try:
            ev_ns, trig_ns, depth_ns = _read_streams(reader, path, out, time_tolerance_us)
        except DataFormatError:
            raise
        except Exception as exc:  # a damaged chunk or message deep inside the bag
            if transient(exc):
                raise
            raise DataFormatError(path, f"cannot read messages: {type(exc).__name__}: {exc}") from exc
    firsts = [a[0] for a in (ev_ns, trig_ns, depth_ns) if a is not None and len(a)]
    out.t0_ns = int(min(firsts)) if firsts else 0
    if out.events is not None:
        out.events["t"] = (ev_ns - out.t0_ns) // 1000
        out.triggers["t"] = (trig_ns - out.t0_ns) // 1000
    if out.depth is not None:
        out.depth_t_us = (depth_ns - out.t0_ns) // 1000
    return out


@dataclass
class _Gathered:
    """What one pass over the messages collects; the streams are decoded and checked after it,
    when every message's stamp is known."""

    chunks: list = field(default_factory=list)  # event arrays: each message's events
    sensor_chunks: list = field(default_factory=list)  # and their times (ns)
    stamps: list = field(default_factory=list)  # sensor-clock messages: header stamp - last event time
    sensor_clock: bool = False  # event times are sensor time, mapped to ROS time through ``stamps``
    evt3_bufs: list = field(default_factory=list)  # EVT3 packets: their bytes
    evt3_words: list = field(default_factory=list)  # and their lengths in 16-bit words
    msg_stamp: list = field(default_factory=list)  # per event message: header stamp (bag time if none)
    msg_recv: list = field(default_factory=list)  # per event message: bag time
    frames: list = field(default_factory=list)  # depth images (mm)
    frame_ns: list = field(default_factory=list)  # their header stamps
    frame_recv: list = field(default_factory=list)  # their bag times


def _read_streams(reader, path, out: BagData, tol_us: int | None = MESSAGE_TIME_TOLERANCE_US):
    """Events, triggers and depth of the chosen topics into ``out``; their times (ns, ROS clock)
    as (events, triggers, depth), each None where its topic is absent."""
    ev_conns = [c for c in reader.connections if c.topic == out.event_topic]
    dp_conns = [c for c in reader.connections if c.topic == out.depth_topic]
    got = _Gathered()
    decoder = Evt3Decoder()
    for conn, recv_ns, raw in reader.messages(connections=ev_conns + dp_conns):
        if conn.topic == out.depth_topic:
            _add_depth(reader, path, got, conn, recv_ns, raw)
            continue
        got.msg_recv.append(recv_ns)
        if conn.msgtype in PACKET_TYPES:
            _add_packet(reader, path, out, got, conn, recv_ns, raw)
        else:
            _add_event_array(reader, out, got, conn.msgtype, recv_ns, raw)
    ev_ns = trig_ns = None
    if got.evt3_bufs:
        ev_ns, trig_ns = _evt3_stream(decoder, path, out, got, tol_us)
    elif out.event_topic is not None:
        ev_ns, trig_ns = _array_stream(path, out, got, tol_us)
    depth_ns = _depth_stream(path, out, got, tol_us)
    if out.event_topic and out.events is not None and out.width == 0 and len(out.events):
        out.width, out.height = int(out.events["x"].max()) + 1, int(out.events["y"].max()) + 1
    return ev_ns, trig_ns, depth_ns


def _add_depth(reader, path, got: _Gathered, conn, recv_ns, raw):
    msg = reader.deserialize(raw, conn.msgtype)
    got.frames.append(_image_mm(path, msg))
    got.frame_ns.append(_stamp_ns(msg, recv_ns))
    got.frame_recv.append(recv_ns)


def _add_packet(reader, path, out: BagData, got: _Gathered, conn, recv_ns, raw):
    """An EVT3 packet's bytes, kept for one decoding pass over all of them (see _evt3_stream)."""
    msg = reader.deserialize(raw, conn.msgtype)
    if msg.encoding != "evt3":
        raise DataFormatError(path, f"{conn.topic}: event encoding {msg.encoding!r} not supported (evt3 is)")
    out.width, out.height = int(msg.width), int(msg.height)
    data = np.asarray(msg.events, np.uint8)
    if len(data) % 2:
        raise DataFormatError(path, f"{conn.topic}: EVT3 packet of odd length {len(data)}")
    got.evt3_bufs.append(data)
    got.evt3_words.append(len(data) // 2)
    got.msg_stamp.append(_stamp_ns(msg, recv_ns))


def _add_event_array(reader, out: BagData, got: _Gathered, mt, recv_ns, raw):
    """An event-array message's events: read in place where its layout allows, else deserialised."""
    old_buffer = mt.endswith("PropheseeEventBuffer")
    fast = None if old_buffer else _event_array_raw(raw, reader.is2)
    fast_old = _event_buffer_raw_ros1(raw) if old_buffer and not reader.is2 else None
    if fast is not None:
        ev, ns, out.width, out.height = fast
        got.msg_stamp.append(_raw_stamp_ns(raw) or recv_ns)
    elif fast_old is not None:  # PropheseeEvent t is sensor time: mapped to ROS time below
        ev, ns, stamp = fast_old
        got.sensor_clock = True
        got.msg_stamp.append(stamp if stamp > 0 else recv_ns)
        if len(ev):
            got.stamps.append(got.msg_stamp[-1] - int(ns[-1]))
    else:
        ev, ns = _deserialized_events(reader.deserialize(raw, mt), out, got, recv_ns)
    got.chunks.append(ev)
    got.sensor_chunks.append(ns)


def _deserialized_events(msg, out: BagData, got: _Gathered, recv_ns):
    """Events and their times (ns) of a message rosbags deserialised (the in-place readers
    did not take its layout)."""
    evs = msg.events
    got.msg_stamp.append(_stamp_ns(msg, recv_ns))
    if hasattr(msg, "width"):
        out.width, out.height = int(msg.width), int(msg.height)
    n = len(evs)
    ev = np.empty(n, EVENT_DTYPE)
    ev["x"] = [e.x for e in evs]
    ev["y"] = [e.y for e in evs]
    if n and hasattr(evs[0], "ts"):
        ns = np.array([e.ts.sec * 1_000_000_000 + e.ts.nanosec for e in evs], np.int64)
        ev["p"] = [e.polarity for e in evs]
    else:  # PropheseeEvent: int64 t in sensor microseconds, mapped to ROS time below
        got.sensor_clock = True
        ns = np.array([e.t for e in evs], np.int64) * 1000
        ev["p"] = [e.p for e in evs]
        if n:
            got.stamps.append(got.msg_stamp[-1] - int(ns[-1]))
    return ev, ns


def _evt3_stream(decoder, path, out: BagData, got: _Gathered, tol_us):
    """The EVT3 packets' events and triggers into ``out``; their times (ns, ROS clock)."""
    words = np.concatenate(got.evt3_bufs)
    # State carries across messages, so one pass over the concatenated stream equals
    # message-by-message decoding.
    cd, trig, idx = decoder.decode(words, with_index=True)
    offset = _sensor_offset_evt3(cd, idx, got.evt3_words, got.msg_stamp)
    out.events, out.triggers = cd, trig
    ev_ns = cd["t"] * 1000 + offset
    trig_ns = trig["t"] * 1000 + offset
    msg_of = np.searchsorted(np.cumsum(got.evt3_words), idx, side="right")
    _check_messages(path, out, cd, ev_ns, msg_of, got.msg_stamp, got.msg_recv, tol_us)
    return ev_ns, trig_ns


def _array_stream(path, out: BagData, got: _Gathered, tol_us):
    """The event arrays' events into ``out``, checked, then sorted by time; their times (ns)
    and the (empty) trigger times."""
    out.events = np.concatenate(got.chunks) if got.chunks else np.zeros(0, EVENT_DTYPE)
    ev_ns = np.concatenate(got.sensor_chunks) if got.sensor_chunks else np.zeros(0, np.int64)
    if got.sensor_clock and got.stamps:
        ev_ns = ev_ns + int(np.median(got.stamps))
    msg_of = np.repeat(np.arange(len(got.chunks)), [len(c) for c in got.chunks])
    _check_messages(path, out, out.events, ev_ns, msg_of, got.msg_stamp, got.msg_recv, tol_us)
    order = np.argsort(ev_ns, kind="stable")
    if np.any(np.diff(order) != 1):
        out.events, ev_ns = out.events[order], ev_ns[order]
    out.triggers = np.zeros(0, TRIGGER_DTYPE)
    return ev_ns, np.zeros(0, np.int64)


def _depth_stream(path, out: BagData, got: _Gathered, tol_us):
    """The depth frames into ``out``, checked and sorted by stamp; their stamps (ns), or None
    without a depth topic."""
    if got.frames:
        shapes = {f.shape for f in got.frames}
        if len(shapes) > 1:
            raise DataFormatError(path, f"{out.depth_topic}: depth frames change size {sorted(shapes)}")
        _check_stamps(path, out.depth_topic, got.frame_ns, got.frame_recv, tol_us)
        order = np.argsort(got.frame_ns, kind="stable")
        out.depth = np.stack([got.frames[i] for i in order])
        return np.asarray(got.frame_ns, np.int64)[order]
    if out.depth_topic is not None:
        out.depth = np.zeros((0, 0, 0), np.uint16)
        return np.zeros(0, np.int64)
    return None


def _sensor_offset_evt3(cd: np.ndarray, idx: np.ndarray, counts: list[int], stamps: list[int]) -> int:
    """ROS ns minus sensor ns, from the header stamp and the last CD event of each packet.

    Drivers stamp a packet when it is handed over, i.e. after its last event; the median over
    packets removes jitter. ``idx`` is each event's word position in the concatenated stream.
    """
    ends = np.cumsum(np.asarray(counts, np.int64))
    starts = ends - np.asarray(counts, np.int64)
    last = np.searchsorted(idx, ends, side="left") - 1  # last event before each packet's end
    has = (last >= 0) & (idx[np.maximum(last, 0)] >= starts) if len(idx) else np.zeros(len(ends), bool)
    if not has.any():
        return 0
    diffs = np.asarray(stamps, np.int64)[has] - cd["t"][last[has]] * 1000
    return int(np.median(diffs))
