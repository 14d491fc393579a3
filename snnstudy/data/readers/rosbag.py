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
"""

from __future__ import annotations

import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..types import EVENT_DTYPE
from .errors import DataFormatError
from .evt3 import TRIGGER_DTYPE, Evt3Decoder

# Message definitions of the event-camera types (field layouts from the drivers' public .msg files).
MSG_DEFS = {
    "prophesee_event_msgs/msg/Event": "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
    "prophesee_event_msgs/msg/EventArray": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nprophesee_event_msgs/Event[] events\n"
    ),
    "dvs_msgs/msg/Event": "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
    "dvs_msgs/msg/EventArray": "std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n",
    "prophesee_event_msgs/msg/PropheseeEvent": "uint16 x\nuint16 y\nbool p\nint64 t\n",
    "prophesee_event_msgs/msg/PropheseeEventBuffer": (
        "std_msgs/Header header\nprophesee_event_msgs/PropheseeEvent[] events\n"
    ),
    "event_camera_msgs/msg/EventPacket": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
        "string encoding\nbool is_bigendian\nuint8[] events\n"
    ),
    "event_array_msgs/msg/EventArray": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
        "string encoding\nbool is_bigendian\nuint8[] events\n"
    ),
}
EVENT_TYPES = tuple(MSG_DEFS)
PACKET_TYPES = ("event_camera_msgs/msg/EventPacket", "event_array_msgs/msg/EventArray")
IMAGE_TYPE = "sensor_msgs/msg/Image"


def typestore_with_event_msgs(ros2: bool):
    """A rosbags typestore that knows the standard messages plus the event-camera ones."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    types = {}
    for name, text in MSG_DEFS.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


@dataclass
class BagData:
    """Both streams of one bag on one clock (us since ``t0_ns``, the earliest stamp)."""

    path: str
    format: str
    topics: dict[str, str]
    t0_ns: int = 0
    event_topic: str | None = None
    events: np.ndarray | None = None
    triggers: np.ndarray | None = None
    width: int = 0
    height: int = 0
    depth_topic: str | None = None
    depth: np.ndarray | None = None
    depth_t_us: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def duration_us(self) -> int:
        ends = []
        if self.events is not None and len(self.events):
            ends.append(int(self.events["t"][-1]))
        if self.depth_t_us is not None and len(self.depth_t_us):
            ends.append(int(self.depth_t_us[-1]))
        return max(ends) + 1 if ends else 0


MCAP_MAGIC, SQLITE_MAGIC = b"\x89MCAP", b"SQLite format 3\0"
STORAGE_SUFFIX = {"mcap": ".mcap", "sqlite3": ".db3"}
# Clocks of a bag may disagree by transport delay and jitter, never by seconds: a message whose
# header stamp is this far from its bag time (after the usual offset), or whose events are this
# far outside its neighbours' stamps, is corrupt.
MESSAGE_TIME_TOLERANCE_US = 1_000_000


def storage_of(path: Path) -> str | None:
    """'mcap' or 'sqlite3' for a ROS2 storage file, by its magic, else its suffix; None if neither."""
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "sqlite3"
    return {v: k for k, v in STORAGE_SUFFIX.items()}.get(path.suffix)


def bag_format(path: Path) -> str:
    """'rosbag1' or 'rosbag2' by layout; rosbag2 is a directory (metadata.yaml) or a lone .db3/.mcap
    (or a file with MCAP / SQLite magic)."""
    if path.is_dir() or path.suffix in (".db3", ".mcap"):
        return "rosbag2"
    with open(path, "rb") as f:
        magic = f.read(16)
    if magic.startswith(MCAP_MAGIC) or magic.startswith(SQLITE_MAGIC):
        return "rosbag2"
    if magic[:13] != b"#ROSBAG V2.0\n":
        raise DataFormatError(path, f"not a ROS1 bag (magic {magic[:13]!r}, expected b'#ROSBAG V2.0\\n')")
    return "rosbag1"


def _storage_by_content(path):
    """rosbags' storage reader for one file of a bag whose metadata names no storage."""
    from rosbags.rosbag2.errors import ReaderError
    from rosbags.rosbag2.storage_mcap import McapReader
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

    kind = storage_of(Path(path))
    if kind is None:
        raise ReaderError(f"{path}: the metadata names no storage, and the file is neither MCAP nor SQLite")
    return McapReader(path) if kind == "mcap" else Sqlite3Reader(path)


def _directory_reader():
    """rosbags' rosbag2 directory reader that also accepts an empty storage identifier."""
    from rosbags.rosbag2.reader import DirectoryReader

    class InferredStorageReader(DirectoryReader):
        STORAGE_PLUGINS = {**DirectoryReader.STORAGE_PLUGINS, "": _storage_by_content, None: _storage_by_content}

    return InferredStorageReader


def transient(exc: BaseException) -> bool:
    """An OS-level fault (permission, missing mount, I/O) rather than bad bag content; a
    decompressor's OSError without an errno (bz2 "Invalid data stream") is content."""
    return isinstance(exc, OSError) and exc.errno is not None


def storage_files(folder: Path) -> list[Path]:
    """The ``.mcap`` / ``.db3`` files of a ROS2 bag folder, in name order."""
    return sorted(p for p in folder.iterdir() if p.suffix in (".mcap", ".db3") and p.is_file())


@contextmanager
def _open(path: Path):
    """An open AnyReader on the bag, and its format."""
    from rosbags.highlevel import AnyReader

    fmt = bag_format(path)
    with tempfile.TemporaryDirectory(prefix="snnstudy-bag-") as tmp:
        targets = [path]
        with_metadata = path.is_dir() and (path / "metadata.yaml").exists()
        if path.is_dir() and not with_metadata:  # a bag folder whose metadata.yaml is lost
            targets = storage_files(path)
            if not targets:
                raise DataFormatError(path, "a folder with neither metadata.yaml nor .mcap / .db3 files")
        elif fmt == "rosbag2" and path.is_file() and path.suffix not in (".db3", ".mcap"):
            # rosbags picks a lone file's storage by its suffix: give it one through a link
            targets = [Path(tmp) / (path.stem + STORAGE_SUFFIX[storage_of(path)])]
            targets[0].symlink_to(path.resolve())
        try:
            reader = AnyReader(targets, default_typestore=typestore_with_event_msgs(fmt == "rosbag2"))
            if with_metadata:
                reader.readers[0].storage = _directory_reader()(path)
            with _idl_with_includes():
                reader.open()
        except Exception as exc:  # rosbags raises its own error types for corrupt bags
            if transient(exc):
                raise
            raise DataFormatError(path, f"cannot open bag: {exc}") from exc
        try:
            yield reader, fmt
        finally:
            reader.close()


@contextmanager
def _idl_with_includes():
    """ROS 2 recorders store a connection's types as IDL (``ros2idl``): one IDL per type, each
    with ``#include`` lines naming the others, which rosbags' IDL parser does not take. While a
    bag opens, its IDL is read without those lines (the included types are the schema's other
    IDLs, or else the standard and event-camera types we know)."""
    import rosbags.highlevel.anyreader as anyreader

    parse = anyreader.get_types_from_idl
    known = typestore_with_event_msgs(True).fielddefs

    def without_includes(text: str):
        kept = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
        return {**known, **parse(kept)}

    anyreader.get_types_from_idl = without_includes
    try:
        yield
    finally:
        anyreader.get_types_from_idl = parse


def list_topics(path: str | Path) -> dict[str, str]:
    with _open(Path(path)) as (reader, _):
        return {c.topic: c.msgtype for c in reader.connections}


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


def _stamp_ns(msg, recv_ns):
    st = getattr(getattr(msg, "header", None), "stamp", None)
    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec) if st is not None else 0
    return ns if ns > 0 else recv_ns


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


def _read_streams(reader, path, out: BagData, tol_us: int | None = MESSAGE_TIME_TOLERANCE_US):
    ev_conns = [c for c in reader.connections if c.topic == out.event_topic]
    dp_conns = [c for c in reader.connections if c.topic == out.depth_topic]
    chunks, sensor_chunks, stamps = [], [], []
    frames, frame_ns, frame_recv = [], [], []
    decoder = Evt3Decoder()
    sensor_clock = False
    evt3_bufs, evt3_words = [], []
    msg_stamp, msg_recv = [], []  # per event message: header stamp (bag time if none), bag time
    for conn, recv_ns, raw in reader.messages(connections=ev_conns + dp_conns):
        if conn.topic == out.depth_topic:
            msg = reader.deserialize(raw, conn.msgtype)
            frames.append(_image_mm(path, msg))
            frame_ns.append(_stamp_ns(msg, recv_ns))
            frame_recv.append(recv_ns)
            continue
        mt = conn.msgtype
        msg_recv.append(recv_ns)
        if mt in PACKET_TYPES:
            msg = reader.deserialize(raw, mt)
            if msg.encoding != "evt3":
                raise DataFormatError(path, f"{conn.topic}: event encoding {msg.encoding!r} not supported (evt3 is)")
            out.width, out.height = int(msg.width), int(msg.height)
            data = np.asarray(msg.events, np.uint8)
            if len(data) % 2:
                raise DataFormatError(path, f"{conn.topic}: EVT3 packet of odd length {len(data)}")
            evt3_bufs.append(data)
            evt3_words.append(len(data) // 2)
            msg_stamp.append(_stamp_ns(msg, recv_ns))
            continue
        old_buffer = mt.endswith("PropheseeEventBuffer")
        fast = None if old_buffer else _event_array_raw(raw, reader.is2)
        fast_old = _event_buffer_raw_ros1(raw) if old_buffer and not reader.is2 else None
        if fast is not None:
            ev, ns, out.width, out.height = fast
            msg_stamp.append(_raw_stamp_ns(raw) or recv_ns)
        elif fast_old is not None:  # PropheseeEvent t is sensor time: mapped to ROS time below
            ev, ns, stamp = fast_old
            sensor_clock = True
            msg_stamp.append(stamp if stamp > 0 else recv_ns)
            if len(ev):
                stamps.append(msg_stamp[-1] - int(ns[-1]))
        else:
            msg = reader.deserialize(raw, mt)
            evs = msg.events
            msg_stamp.append(_stamp_ns(msg, recv_ns))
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
                sensor_clock = True
                ns = np.array([e.t for e in evs], np.int64) * 1000
                ev["p"] = [e.p for e in evs]
                if n:
                    stamps.append(msg_stamp[-1] - int(ns[-1]))
        chunks.append(ev)
        sensor_chunks.append(ns)
    ev_ns = trig_ns = None
    if evt3_bufs:
        words = np.concatenate(evt3_bufs)
        # State carries across messages, so one pass over the concatenated stream equals
        # message-by-message decoding.
        cd, trig, idx = decoder.decode(words, with_index=True)
        offset = _sensor_offset_evt3(cd, idx, evt3_words, msg_stamp)
        out.events, out.triggers = cd, trig
        ev_ns = cd["t"] * 1000 + offset
        trig_ns = trig["t"] * 1000 + offset
        msg_of = np.searchsorted(np.cumsum(evt3_words), idx, side="right")
        _check_messages(path, out, cd, ev_ns, msg_of, msg_stamp, msg_recv, tol_us)
    elif out.event_topic is not None:
        out.events = np.concatenate(chunks) if chunks else np.zeros(0, EVENT_DTYPE)
        ev_ns = np.concatenate(sensor_chunks) if sensor_chunks else np.zeros(0, np.int64)
        if sensor_clock and stamps:
            ev_ns = ev_ns + int(np.median(stamps))
        msg_of = np.repeat(np.arange(len(chunks)), [len(c) for c in chunks])
        _check_messages(path, out, out.events, ev_ns, msg_of, msg_stamp, msg_recv, tol_us)
        order = np.argsort(ev_ns, kind="stable")
        if np.any(np.diff(order) != 1):
            out.events, ev_ns = out.events[order], ev_ns[order]
        out.triggers = np.zeros(0, TRIGGER_DTYPE)
        trig_ns = np.zeros(0, np.int64)
    depth_ns = None
    if frames:
        shapes = {f.shape for f in frames}
        if len(shapes) > 1:
            raise DataFormatError(path, f"{out.depth_topic}: depth frames change size {sorted(shapes)}")
        _check_stamps(path, out.depth_topic, frame_ns, frame_recv, tol_us)
        order = np.argsort(frame_ns, kind="stable")
        out.depth = np.stack([frames[i] for i in order])
        depth_ns = np.asarray(frame_ns, np.int64)[order]
    elif out.depth_topic is not None:
        out.depth = np.zeros((0, 0, 0), np.uint16)
        depth_ns = np.zeros(0, np.int64)
    if out.event_topic and out.events is not None and out.width == 0 and len(out.events):
        out.width, out.height = int(out.events["x"].max()) + 1, int(out.events["y"].max()) + 1
    return ev_ns, trig_ns, depth_ns


def _raw_stamp_ns(raw) -> int:
    """The header stamp of a serialised message, read in place: ROS1 (seq, sec, nsec) and CDR
    (4-byte encapsulation, sec, nanosec) both put it at bytes 4..12."""
    b = memoryview(raw)
    if len(b) < 12:
        return 0
    return int.from_bytes(b[4:8], "little") * 1_000_000_000 + int.from_bytes(b[8:12], "little")


def _corrupt(path, topic, k, recv, why):
    return DataFormatError(path, f"corrupt data in message {k} of {topic} (bag time {recv} ns): {why}")


def _check_stamps(path, topic, stamp_ns, recv_ns, tol_us):
    """Header stamps must follow the bag's own (index) times, up to one offset for the whole
    topic (transport delay, or a bag re-recorded later) and the tolerance."""
    if not len(stamp_ns) or tol_us is None:
        return
    d = np.asarray(stamp_ns, np.int64) - np.asarray(recv_ns, np.int64)
    off = int(np.median(d))
    bad = np.flatnonzero(np.abs(d - off) > tol_us * 1000)
    if len(bad):
        k = int(bad[0])
        raise _corrupt(path, topic, k, int(recv_ns[k]),
                       f"its header stamp {int(stamp_ns[k])} ns is {(d[k] - off) / 1e9:+.3f} s away from its bag "
                       f"time (other messages: {off / 1e9:+.3f} s)")


def _check_messages(path, out: BagData, ev, ev_ns, msg_of, stamp_ns, recv_ns, tol_us):
    """Each event message: stamp consistent with the index, events on the declared sensor and
    between its neighbours' stamps (within the tolerance)."""
    topic = out.event_topic
    _check_stamps(path, topic, stamp_ns, recv_ns, tol_us)
    if not len(ev):
        return
    if out.width and out.height:
        off_sensor = np.flatnonzero((ev["x"] >= out.width) | (ev["y"] >= out.height))
        if len(off_sensor):
            i = int(off_sensor[0])
            k = int(msg_of[i])
            raise _corrupt(path, topic, k, int(recv_ns[k]), f"event at x={int(ev['x'][i])}, y={int(ev['y'][i])} "
                                                            f"is outside the {out.width}x{out.height} sensor")
    if tol_us is None:
        return
    ref = np.asarray(stamp_ns, np.int64)
    gap0 = ref[1] - ref[0] if len(ref) > 1 else 0
    lo = np.concatenate(([ref[0] - abs(gap0)], ref[:-1]))
    hi = np.concatenate((ref[1:], [ref[-1] + abs(ref[-1] - ref[-2]) if len(ref) > 1 else ref[-1]]))
    # events are on the stamps' clock up to one offset (stamped at the packet's end, or start)
    ends = np.flatnonzero(np.diff(np.r_[msg_of, -1]))
    shift = int(np.median(ev_ns[ends] - ref[msg_of[ends]]))
    t = ev_ns - shift
    tol = tol_us * 1000
    outside = np.flatnonzero((t < lo[msg_of] - tol) | (t > hi[msg_of] + tol))
    if len(outside):
        i = int(outside[0])
        k = int(msg_of[i])
        raise _corrupt(path, topic, k, int(recv_ns[k]),
                       f"event time {int(ev_ns[i])} ns lies {_away(t[i], lo[k], hi[k])} the stamps of the messages "
                       f"around it")


def _away(t, lo, hi) -> str:
    return f"{(lo - t) / 1e9:.3f} s before" if t < lo else f"{(t - hi) / 1e9:.3f} s after"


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
