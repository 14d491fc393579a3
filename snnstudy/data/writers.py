"""Writers for the real datasets' layouts, so every reader can be tested on files we generate
and the synthetic dataset can be exported as DVS-Gesture, UTD-MHAD or a ROS bag release.
Prophesee RAW is written byte-exactly here; AEDAT 4 by iniVation's dv-processing (``write_aedat4``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .readers.aedat import PACKET_HEADER, POLARITY_EVENT
from .readers.evt3 import encode_evt3
from .readers.prophesee import encode_evt2
from .readers.rosbag import IMAGE_TYPE, event_array_bytes, typestore_with_event_msgs

EVENT_ARRAY = "prophesee_event_msgs/msg/EventArray"
#: Message types whose payload is EVT 3.0 bytes (event_camera_msgs, and its old name)
EVT3_PACKETS = ("event_camera_msgs/msg/EventPacket", "event_array_msgs/msg/EventArray")


def write_aedat31(
    path: str | Path,
    events: np.ndarray,
    source: str = "DVS128",
    packet_events: int = 4096,
    line_end: str = "\r\n",
    valid: bool = False,
    extra_packets: Sequence[tuple[int, bytes]] = (),
) -> Path:
    """An AEDAT 3.1 file of polarity packets (cAER layout).

    Time beyond 31 bits goes into each packet's ``eventTSOverflow``; packets never straddle an
    overflow. ``extra_packets`` are ``(event type, payload)`` packets of other types written
    first, for testing that readers skip them. ``valid`` sets the valid bit (the DVS-Gesture
    release leaves it 0).
    """
    path = Path(path)
    t = events["t"].astype(np.int64)
    if len(t) and (t.min() < 0 or np.any(np.diff(t) < 0)):
        raise ValueError(f"{path}: events must have sorted, non-negative timestamps")
    data = (
        (events["x"].astype(np.uint32) << 17)
        | (events["y"].astype(np.uint32) << 2)
        | ((events["p"] > 0).astype(np.uint32) << 1)
        | np.uint32(bool(valid))
    )
    lines = ["#!AER-DAT3.1", "#Format: RAW", f"#Source 1: {source}", "#Start-Time: 1970-01-01 00:00:00 (TZ+0000)",
             "#!END-HEADER"]
    with open(path, "wb") as f:
        f.write("".join(ln + line_end for ln in lines).encode())
        for etype, payload in extra_packets:
            size = 8
            n = len(payload) // size
            f.write(_packet_header(etype, size, 0, n))
            f.write(payload[: n * size])
        over = t >> 31
        bounds = np.flatnonzero(np.diff(over)) + 1
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(t)], strict=True):
            for a in range(lo, hi, packet_events):
                b = min(a + packet_events, hi)
                f.write(_packet_header(POLARITY_EVENT, 8, int(over[a]), b - a))
                rec = np.empty((b - a, 2), "<u4")
                rec[:, 0] = data[a:b]
                rec[:, 1] = (t[a:b] & 0x7FFFFFFF).astype(np.uint32)
                f.write(rec.tobytes())
    return path


def write_aedat2(path: str | Path, events: np.ndarray, special_t: np.ndarray | None = None,
                 line_end: str = "\r\n") -> Path:
    """A jAER AEDAT 2.0 DVS128 file: big-endian (address, timestamp) pairs in jAER's orientation
    (x mirrored, y from the bottom, address bit 0 = 1 for OFF), the inverse of ``read_aedat2``.
    ``special_t`` adds special (bit 15) events at those times. Times wrap at 2**32 as jAER's do."""
    path = Path(path)
    addr = ((127 - events["y"].astype(np.uint32)) << 8) | ((127 - events["x"].astype(np.uint32)) << 1) | \
        (1 - (events["p"] > 0).astype(np.uint32))
    t = events["t"].astype(np.int64)
    if special_t is not None and len(special_t):
        addr = np.concatenate([addr, np.full(len(special_t), 0x8000, np.uint32)])
        t = np.concatenate([t, np.asarray(special_t, np.int64)])
        order = np.argsort(t, kind="stable")
        addr, t = addr[order], t[order]
    rec = np.empty((len(t), 2), ">u4")
    rec[:, 0], rec[:, 1] = addr, (t & 0xFFFFFFFF).astype(np.uint32)
    lines = ["#!AER-DAT2.0", "# This is a raw AE data file - do not edit",
             "# Data format is int32 address, int32 timestamp (8 bytes total), repeated for each event",
             "# Timestamps tick is 1 us", "# AEChip: ch.unizh.ini.jaer.chip.retina.DVS128"]
    path.write_bytes("".join(ln + line_end for ln in lines).encode() + rec.tobytes())
    return path


def _packet_header(etype: int, size: int, overflow: int, n: int) -> bytes:
    h = np.zeros(1, PACKET_HEADER)
    h["type"], h["source"], h["size"], h["ts_offset"] = etype, 1, size, 4
    h["ts_overflow"], h["capacity"], h["number"], h["valid"] = overflow, n, n, n
    return h.tobytes()


def write_labels_csv(path: str | Path, rows: Sequence[tuple[int, int, int]]) -> Path:
    """A DVS-Gesture labels CSV (1-based class, start and end in microseconds), LF line ends."""
    path = Path(path)
    text = "class,startTime_usec,endTime_usec\n" + "".join(f"{int(c)},{int(s)},{int(e)}\n" for c, s, e in rows)
    path.write_text(text)
    return path


def write_utd_mat(path: str | Path, depth: np.ndarray, variable: str = "d_depth", version: str = "v5") -> Path:
    """A UTD-style depth MAT file from (F, H, W) uint16 mm: v5 as (H, W, F), or v7.3-like HDF5
    (MATLAB's transposed (F, W, H) storage) for testing the h5py path."""
    path = Path(path)
    depth = np.asarray(depth, np.uint16)
    if depth.ndim != 3:
        raise ValueError(f"{path}: depth must be (F, H, W), got shape {depth.shape}")
    if version == "v5":
        import scipy.io

        scipy.io.savemat(path, {variable: np.moveaxis(depth, 0, 2)}, format="5", do_compression=True)
    elif version == "v7.3":
        import h5py

        # MATLAB v7.3: a 512-byte user block with the MAT text header, then HDF5.
        with h5py.File(path, "w", userblock_size=512) as f:
            f.create_dataset(variable, data=np.transpose(depth, (0, 2, 1)), compression="gzip")
        with open(path, "r+b") as f:
            f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created by snnstudy HDF5 schema 1.00 .".ljust(116))
    else:
        raise ValueError(f"{path}: version must be 'v5' or 'v7.3', got {version!r}")
    return path


_IDL_BASE = {"bool": "boolean", "byte": "octet", "char": "uint8", "float32": "float", "float64": "double",
             "int8": "int8", "uint8": "uint8", "int16": "int16", "uint16": "uint16", "int32": "int32",
             "uint32": "uint32", "int64": "int64", "uint64": "uint64", "string": "string"}


def _idl_type(node) -> tuple[str, str]:
    """(IDL type, array suffix) of a rosbags field type."""
    kind, detail = node
    name = getattr(kind, "name", str(kind))
    if name == "BASE":
        return _IDL_BASE[detail[0]], ""
    if name == "NAME":
        return detail.replace("/", "::"), ""
    inner, size = detail
    t, _ = _idl_type(inner)
    return (f"sequence<{t}>", "") if name == "SEQUENCE" else (t, f"[{size}]")


def idl_schema(ts, msgtype: str) -> str:
    """``msgtype`` and every type it uses as ROS 2 recorders store them in a bag: one IDL per
    type, as rosidl_adapter generates it (comment header, ``#include`` lines, modules), each
    after a ``IDL: <type>`` separator line."""
    order, todo = [], [msgtype]
    while todo:
        t = todo.pop(0)
        if t in order:
            continue
        order.append(t)
        todo += [d[1] for _, d in ts.fielddefs[t][1] if getattr(d[0], "name", "") == "NAME"]
        todo += [d[1][0][1] for _, d in ts.fielddefs[t][1]
                 if getattr(d[0], "name", "") in ("ARRAY", "SEQUENCE") and getattr(d[1][0][0], "name", "") == "NAME"]
    parts = []
    for t in order:
        pkg, _, name = t.split("/")
        _, fields = ts.fielddefs[t]
        deps = sorted({d[1] for _, d in fields if getattr(d[0], "name", "") == "NAME"})
        lines = ["// generated from rosidl_adapter/resource/msg.idl.em", f"// with input from {t}.msg",
                 "// generated code does not contain a copyright notice", ""]
        lines += [f'#include "{d}.idl"' for d in deps] + ([""] if deps else [])
        lines += [f"module {pkg} {{", "  module msg {", f"    struct {name} {{"]
        for fname, node in fields:
            typ, suffix = _idl_type(node)
            lines += [f"      {typ} {fname}{suffix};", ""]
        lines += ["    };", "  };", "};", ""]
        parts.append("=" * 80 + f"\nIDL: {t}\n" + "\n".join(lines))
    return "".join(parts)


def write_rosbag(
    path: str | Path,
    version: int,
    events: np.ndarray | None,
    event_size: tuple[int, int],
    depth: np.ndarray | None = None,
    depth_t_us: np.ndarray | None = None,
    t0_ns: int = 1_700_000_000_000_000_000,
    event_topic: str = "/prophesee/camera/cd_events_buffer",
    depth_topic: str = "/camera/depth/image_rect_raw",
    message_us: int = 10_000,
    storage: str = "sqlite3",
    event_msgtype: str = EVENT_ARRAY,
    schemas: str = "msg",
    compression: str | None = None,
) -> Path:
    """A ROS1 (``version=1``) or ROS2 (``version=2``) bag with Prophesee EventArray messages
    (one per ``message_us`` of events, stamped at its end) and 16UC1 depth Images.

    Times are ``t0_ns + t_us * 1000`` on the ROS clock. The message definitions are stored in
    the bag, as real recorders do: ``schemas="msg"`` as .msg text, ``"idl"`` (ROS 2) as the IDL
    current ROS 2 distributions store. ``event_msgtype`` may be ``dvs_msgs/msg/EventArray``, which
    has the same fields, or ``event_camera_msgs/msg/EventPacket`` (EVT 3.0 payloads).
    ``compression``: ROS 1 ``bz2`` or ``lz4`` chunks; ROS 2 zstd of the MCAP chunks (``storage``),
    of each message (``message``) or of each storage file (``file``).
    """
    path = Path(path)
    ros2 = version == 2
    if version not in (1, 2):
        raise ValueError(f"{path}: ROS bag version must be 1 or 2, got {version!r}")
    ts = typestore_with_event_msgs(ros2)
    if ros2:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
        if compression:
            from rosbags.rosbag2 import CompressionFormat, CompressionMode

            writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        if compression:
            writer.set_compression(Writer.CompressionFormat[compression.upper()])
    msgs = []  # (time ns, kind, payload)
    if events is not None:
        msgs += _event_messages(ts, events, event_size, t0_ns, message_us, event_msgtype, ros2)
    if depth is not None:
        msgs += _depth_messages(ts, depth, depth_t_us, t0_ns, ros2)
    msgs.sort(key=lambda m: m[0])
    with writer:
        conns = {}
        def connect(topic, msgtype):
            if schemas == "idl" and ros2:
                return writer.add_connection(topic, msgtype, msgdef=idl_schema(ts, msgtype),
                                             rihs01=ts.hash_rihs01(msgtype))
            return writer.add_connection(topic, msgtype, typestore=ts)

        if events is not None:
            conns["ev"] = connect(event_topic, event_msgtype)
        if depth is not None:
            conns["depth"] = connect(depth_topic, IMAGE_TYPE)
        for stamp, kind, raw in msgs:
            writer.write(conns[kind], stamp, raw)
    return path


def _event_messages(ts, events, event_size, t0_ns: int, message_us: int, msgtype: str, ros2: bool) -> list:
    """(stamp ns, "ev", payload): one message per ``message_us`` of events, stamped at its end."""
    msgs = []
    t = events["t"].astype(np.int64)
    ns = t0_ns + t * 1000
    bins = t // message_us
    cuts = np.flatnonzero(np.diff(bins)) + 1
    for k, (a, b) in enumerate(zip(np.r_[0, cuts], np.r_[cuts, len(t)], strict=True)):
        if b <= a:
            continue
        stamp = int(ns[b - 1])
        if msgtype in EVT3_PACKETS:
            raw = _evt3_packet(ts, msgtype, events[a:b], stamp, event_size, ros2, k)
        else:
            raw = event_array_bytes(events[a:b], ns[a:b], stamp, *event_size, cdr=ros2, seq=k)
        msgs.append((stamp, "ev", raw))
    return msgs


def _depth_messages(ts, depth, depth_t_us, t0_ns: int, ros2: bool) -> list:
    """(stamp ns, "depth", payload): one 16UC1 Image per frame."""
    msgs = []
    img_cls = ts.types[IMAGE_TYPE]
    hdr_cls, time_cls = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    f, h, w = depth.shape
    for i in range(f):
        stamp = t0_ns + int(depth_t_us[i]) * 1000
        sec, nsec = divmod(stamp, 1_000_000_000)
        hkw = {"stamp": time_cls(sec=sec, nanosec=nsec), "frame_id": "camera_depth_optical_frame"}
        if not ros2:
            hkw["seq"] = i
        msg = img_cls(
            header=hdr_cls(**hkw), height=h, width=w, encoding="16UC1", is_bigendian=0, step=2 * w,
            data=np.ascontiguousarray(depth[i], "<u2").view(np.uint8).reshape(-1),
        )
        raw = ts.serialize_cdr(msg, IMAGE_TYPE) if ros2 else ts.serialize_ros1(msg, IMAGE_TYPE)
        msgs.append((stamp, "depth", bytes(raw)))
    return msgs


def _evt3_packet(ts, msgtype: str, chunk: np.ndarray, stamp: int, size: tuple[int, int], ros2: bool,
                 seq: int) -> bytes:
    """One EventPacket-style message: the chunk's events as EVT 3.0 words on the sensor clock
    (the event times), stamped on the ROS clock."""
    cls, hdr, tm = ts.types[msgtype], ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    sec, nsec = divmod(stamp, 1_000_000_000)
    hkw = {"stamp": tm(sec=sec, nanosec=nsec), "frame_id": "camera"}
    if not ros2:
        hkw["seq"] = seq
    msg = cls(header=hdr(**hkw), height=size[1], width=size[0], seq=seq, time_base=0, encoding="evt3",
              is_bigendian=False, events=np.frombuffer(encode_evt3(chunk), np.uint8))
    return bytes(ts.serialize_cdr(msg, msgtype) if ros2 else ts.serialize_ros1(msg, msgtype))


def write_raw(
    path: str | Path,
    events: np.ndarray,
    size: tuple[int, int],
    encoding: str = "evt3",
    triggers: np.ndarray | None = None,
    header: str = "format",
    compact: bool = False,
) -> Path:
    """A Prophesee Metavision RAW file: the ASCII header an EVK writes, then EVT 2.0 or 3.0 words.

    ``header`` picks how the encoding and geometry are stated: ``format`` (current Metavision:
    ``% format EVT3;height=H;width=W`` and ``% geometry WxH``), ``evt`` (older: ``% evt 3.0`` and
    ``% geometry WxH``) or ``bare`` (``% evt 3.0`` only, no geometry). ``compact`` writes EVT3
    as a sensor does (vectors; no triggers).
    """
    path = Path(path)
    w, h = (int(v) for v in size)
    ver = {"evt2": "2.0", "evt3": "3.0"}[encoding]
    lines = ["% camera_integrator_name Prophesee", "% date 2024-01-01 00:00:00", f"% evt {ver}"]
    if header == "format":
        lines.append(f"% format {encoding.upper()};height={h};width={w}")
    if header in ("format", "evt"):
        lines.append(f"% geometry {w}x{h}")
    lines += ["% integrator_name Prophesee", "% plugin_name hal_plugin_imx636_evk4", "% end"]
    if encoding == "evt2":
        body = encode_evt2(events, triggers)
    else:
        body = encode_evt3(events, triggers, compact=compact)
    path.write_bytes("".join(ln + "\n" for ln in lines).encode() + body)
    return path


def write_aedat4(
    path: str | Path,
    events: np.ndarray,
    size: tuple[int, int],
    triggers: np.ndarray | None = None,
    frames: np.ndarray | None = None,
    frame_t_us: np.ndarray | None = None,
    camera: str = "DVXplorer_snnstudy",
    compression: str = "LZ4",
    packet_events: int = 10_000,
) -> Path:
    """An AEDAT 4 file written by iniVation's dv-processing (``pip install dv-processing``):
    events (t in microseconds), DV triggers (``aedat4.DV_TRIGGER_DTYPE``: t, type) and 8-bit
    frames. ``compression``: NONE, LZ4, LZ4_HIGH, ZSTD or ZSTD_HIGH."""
    import dv_processing as dv

    path = Path(path)
    comp = getattr(dv.CompressionType, compression)
    wh = (int(size[0]), int(size[1]))
    if frames is not None:
        cfg = dv.io.MonoCameraWriter.DAVISConfig(camera, wh, comp)
    else:
        cfg = dv.io.MonoCameraWriter.EventOnlyConfig(camera, wh, comp)
        if triggers is not None:
            cfg.addTriggerStream()
    writer = dv.io.MonoCameraWriter(str(path), cfg)
    for a in range(0, len(events), packet_events):  # one store per packet (DV's default is 10000)
        store = dv.EventStore()
        part = events[a : a + packet_events]
        for t, x, y, p in zip(*(part[k].tolist() for k in "txyp"), strict=True):
            store.push_back(t, x, y, bool(p))
        writer.writeEvents(store)
    if frames is not None:
        for img, t in zip(frames, frame_t_us, strict=True):
            writer.writeFrame(dv.Frame(int(t), np.ascontiguousarray(img, np.uint8)))
    for t, typ in ([] if triggers is None else triggers.tolist()):
        writer.writeTrigger(dv.Trigger(int(t), dv.TriggerType(int(typ))))
    del writer  # closing writes the packet table
    return path
