"""AEDAT 4, Prophesee RAW (EVT 2.0 / 3.0) and ROS2 bags without a storage id, against the
formats' own tools and independent decoders, and read_event_file's dispatch."""

import shutil
import struct

import numpy as np
import pytest

from snnstudy.data.readers import DataFormatError, read_event_file, sniff
from snnstudy.data.readers.aedat4 import DV_TRIGGER_DTYPE, read_aedat4
from snnstudy.data.readers.evt3 import TRIGGER_DTYPE, Evt3Decoder, encode_evt3
from snnstudy.data.readers.prophesee import Evt2Decoder, encode_evt2, read_raw
from snnstudy.data.readers.rosbag import read_bag
from snnstudy.data.types import EVENT_DTYPE
from snnstudy.data.writers import write_raw, write_rosbag


def _events(n, w=640, h=480, t_max=2_000_000, t0=0, seed=0):
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"] = rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(0, 2, n)
    ev["t"] = t0 + np.sort(rng.integers(0, t_max, n))
    return ev


def _triggers(n, t_max, seed=1, ids=1):
    rng = np.random.default_rng(seed)
    tr = np.zeros(n, TRIGGER_DTYPE)
    tr["t"], tr["p"], tr["id"] = np.sort(rng.integers(0, t_max, n)), rng.integers(0, 2, n), rng.integers(0, ids, n)
    return tr


# ---------------------------------------------------------------- AEDAT 4 (dv-processing writes)

T0 = 1_700_000_000_000_000  # DV's clock: microseconds since the epoch


@pytest.fixture(scope="module")
def dv():
    return pytest.importorskip("dv_processing", reason="dv-processing writes the AEDAT 4 test files")


@pytest.mark.parametrize("compression", ["LZ4", "ZSTD", "NONE"])
def test_aedat4_events_triggers_frames_as_written(tmp_path, dv, compression):
    from snnstudy.data.writers import write_aedat4

    ev = _events(25_000, 346, 260, t0=T0)
    trig = np.array([(T0 + 5, 1), (T0 + 900, 2), (T0 + 1_500_000, 6)], DV_TRIGGER_DTYPE)
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 256, (3, 260, 346)).astype(np.uint8)
    ft = T0 + np.array([0, 33_333, 66_666])
    p = write_aedat4(tmp_path / "rec.aedat4", ev, (346, 260), trig, frames, ft, camera="DAVIS346_x",
                     compression=compression, packet_events=4096)
    got, info = read_aedat4(p, frames=True)
    assert np.array_equal(got, ev)
    assert (info.width, info.height, info.camera, info.compression) == (346, 260, "DAVIS346_x", compression)
    assert np.array_equal(info.triggers, trig)
    assert info.frame_count == 3 and np.array_equal(info.frames, frames) and np.array_equal(info.frame_t_us, ft)
    assert {s.name: s.type for s in info.streams}["events"] == "EVTS" and not info.truncated
    assert len(next(s for s in info.streams if s.name == "events").offsets) == 7  # 25000 / 4096 packets
    # an independent decoder (the Rust `aedat` package) sees the same file
    aedat = pytest.importorskip("aedat")
    ref = {"events": [], "triggers": [], "frame": []}
    for pkt in aedat.Decoder(p):
        for k in ref:
            if k in pkt:
                ref[k].append(pkt[k])
    r = np.concatenate(ref["events"])
    assert len(r) == len(got) and np.array_equal(r["t"].astype(np.int64), got["t"])
    assert np.array_equal(r["x"], got["x"]) and np.array_equal(r["y"], got["y"])
    assert np.array_equal(r["on"].astype(np.uint8), got["p"])
    rt = np.concatenate(ref["triggers"])
    assert np.array_equal(rt["t"].astype(np.int64), trig["t"]) and np.array_equal(rt["source"], trig["type"])
    assert [f["t"] for f in ref["frame"]] == ft.tolist()


def test_aedat4_through_read_aedat_and_read_event_file(tmp_path, dv):
    from snnstudy.data.readers.aedat import read_aedat
    from snnstudy.data.writers import write_aedat4

    ev = _events(3000, t0=T0)
    p = write_aedat4(tmp_path / "x.aedat4", ev, (640, 480))
    assert sniff(p) == "aedat4.0"
    assert np.array_equal(read_aedat(p)[0], ev)
    got, meta = read_event_file(p)
    assert np.array_equal(got, ev) and (meta.format, meta.width, meta.height) == ("aedat4.0", 640, 480)
    assert meta.triggers.dtype == DV_TRIGGER_DTYPE and len(meta.triggers) == 0 and meta.frames is None
    with pytest.raises(DataFormatError, match=r"x\.aedat4: corrupt data .*outside the 320x240 sensor"):
        read_event_file(p, sensor_size=(320, 240))


def _packet_table_field(buf: bytes) -> int:
    """Byte offset of the IOHeader's dataTablePosition (an int64 pointing at the file's end)."""
    n = struct.unpack_from("<I", buf, 14)[0]
    for at in range(18, 18 + n - 7):
        v = struct.unpack_from("<q", buf, at)[0]
        if 18 + n < v <= len(buf) and buf[v : v + 4] == b"\x04\x22\x4d\x18":  # an LZ4 frame there
            return at
    raise AssertionError("no packet table position in the header")


def test_aedat4_interrupted_recording_reads_complete_packets(tmp_path, dv):
    """A recording cut off mid-packet (no packet table written) reads up to the last whole
    packet with a warning; with a packet table promised but missing it is an error."""
    from snnstudy.data.writers import write_aedat4

    ev = _events(10_000, t0=T0)
    p = write_aedat4(tmp_path / "r.aedat4", ev, (640, 480), packet_events=2500)
    buf = bytearray(p.read_bytes())
    at = _packet_table_field(bytes(buf))
    table = struct.unpack_from("<q", buf, at)[0]
    cut = tmp_path / "cut.aedat4"
    cut.write_bytes(bytes(buf[: table - 100]))
    with pytest.raises(DataFormatError, match=r"cut\.aedat4: AEDAT 4 file truncated"):
        read_aedat4(cut)
    struct.pack_into("<q", buf, at, -1)  # as DV leaves it when the recording stops abruptly
    cut.write_bytes(bytes(buf[: table - 100]))
    with pytest.warns(UserWarning, match="truncated"):
        got, info = read_aedat4(cut)
    assert info.truncated and np.array_equal(got, ev[:7500])


def test_aedat4_corrupt_packet_is_caught_with_its_offset(tmp_path, dv):
    from snnstudy.data.writers import write_aedat4

    ev = _events(20_000, t0=T0)
    p = write_aedat4(tmp_path / "c.aedat4", ev, (640, 480), compression="NONE", packet_events=5000)
    _, info = read_aedat4(p)
    offsets = next(s for s in info.streams if s.name == "events").offsets
    buf = bytearray(p.read_bytes())
    where = offsets[2] + 40_000  # inside the third packet's events
    buf[where : where + 2000] = np.random.default_rng(0).integers(0, 256, 2000, dtype=np.uint8).tobytes()
    bad = tmp_path / "bad.aedat4"
    bad.write_bytes(bytes(buf))
    with pytest.raises(DataFormatError, match=rf"bad\.aedat4: corrupt data in the events packet at byte {offsets[2]} "):
        read_aedat4(bad)


def _with_packet(path, out, at, payload):
    """``path`` with its packet at byte ``at`` replaced by ``payload`` (the packet table's position
    in the IO header moved with it), written to ``out``."""
    from snnstudy.data.readers import aedat4

    buf = bytearray(path.read_bytes())
    sid, size = struct.unpack_from("<ii", buf, at)
    start = len(aedat4.MAGIC) + 4
    head = bytes(buf[start : start + struct.unpack_from("<I", buf, start - 4)[0]])
    table_at = start + aedat4._table(head, struct.unpack_from("<I", head, 0)[0])(1)
    struct.pack_into("<q", buf, table_at, struct.unpack_from("<q", buf, table_at)[0] + len(payload) - size)
    out.write_bytes(bytes(buf[:at]) + struct.pack("<ii", sid, len(payload)) + payload + bytes(buf[at + 8 + size :]))
    return out


def test_aedat4_packet_inflating_beyond_the_files_budget_is_refused_before_dv_decodes_it(tmp_path, dv, monkeypatch):
    """dv-processing inflates a packet whole: 100 MiB of zeros are a 3 KB ZSTD frame. Packets are
    inflated first within 1000 times the file's size (64 MiB for any file), as bag chunks are."""
    from snnstudy.data.writers import write_aedat4

    try:
        from compression import zstd
    except ImportError:  # before Python 3.14
        from backports import zstd
    p = write_aedat4(tmp_path / "z.aedat4", _events(5000, t0=T0), (640, 480), compression="ZSTD",
                     packet_events=2500)
    at = next(s for s in read_aedat4(p)[1].streams if s.name == "events").offsets[1]
    bomb = _with_packet(p, tmp_path / "bomb.aedat4", at, zstd.compress(bytes(100 * 2**20)))
    assert bomb.stat().st_size < 100_000
    monkeypatch.setattr(dv.io, "MonoCameraRecording", lambda *a: pytest.fail("dv-processing read the bomb"))
    with pytest.raises(DataFormatError, match=rf"^{bomb}: ZSTD the events packet at byte {at} decompresses to more "
                                              rf"than the \d+ bytes left of the {64 * 2**20} that a file of \d+ bytes may "):
        read_aedat4(bomb)
    cut = _with_packet(p, tmp_path / "cut.aedat4", at, zstd.compress(bytes(5000))[:-4])
    with pytest.raises(DataFormatError, match=rf"^{cut}: ZSTD the events packet at byte {at} ends inside its zstd "
                                              r"stream \(truncated\)"):
        read_aedat4(cut)


@pytest.mark.parametrize("content, match", [
    (b"#!AER-DAT4.0\r\n" + b"\x07" * 3000, "IO header of .* does not fit"),
    (b"#!AER-DAT4.0\r\n", "ends inside its header"),
    (b"#!AER-DAT3.1\r\n", "not an AEDAT 4.0 file"),
    (b"#!AER-DAT4.0\r\n" + struct.pack("<I", 64) + b"\xff" * 64, "garbled AEDAT 4 IO header"),
])
def test_aedat4_garbage(tmp_path, content, match):
    p = tmp_path / "g.aedat4"
    p.write_bytes(content)
    with pytest.raises(DataFormatError, match=rf"g\.aedat4: .*{match}"):
        read_aedat4(p)


def _aedat4_with_info(path, xml: bytes):
    """An AEDAT 4 file of no packets whose IO header (a FlatBuffer) holds only the info XML."""
    vtable = struct.pack("<5H", 10, 12, 0, 0, 8)  # its size, the table's, then fields 0-2 at offsets 0, 0, 8
    table = struct.pack("<iII", 16 - 4, 0, 4)  # back to the vtable at 4; field 2: the string 4 bytes on
    h = struct.pack("<I", 16) + vtable + b"\0\0" + table + struct.pack("<I", len(xml)) + xml
    path.write_bytes(b"#!AER-DAT4.0\r\n" + struct.pack("<I", len(h)) + h)
    return path


def test_aedat4_stream_size_without_a_value(tmp_path):
    xml = (b'<dv><node name="outInfo"><node name="0"><attr key="typeIdentifier">EVTS</attr>'
           b'<node name="info"><attr key="sizeX"/><attr key="sizeY">480</attr></node></node></node></dv>')
    p = _aedat4_with_info(tmp_path / "n.aedat4", xml)
    with pytest.raises(DataFormatError, match=r"n\.aedat4: AEDAT 4 stream description has a bad stream id or "
                                              r"size: '0' \{'sizeX': '', 'sizeY': '480'\}"):
        read_aedat4(p)


# ---------------------------------------------------------------- Prophesee RAW: words per the spec


def test_evt2_words_are_the_published_layout():
    """Metavision's EVT 2.0 page: type in bits 31..28, CD: time low 6 bits 27..22, x 21..11,
    y 10..0; TIME_HIGH: time bits 33..6 in 27..0; EXT_TRIGGER: id 12..8, value bit 0."""
    ev = np.zeros(2, EVENT_DTYPE)
    ev[0] = (5, 7, 70, 1)  # ON at t = 70 = 1 * 64 + 6
    ev[1] = (2047, 0, 200, 0)  # OFF at t = 200 = 3 * 64 + 8
    trig = np.array([(71, 1, 3)], TRIGGER_DTYPE)
    words = np.frombuffer(encode_evt2(ev, trig), "<u4").tolist()
    assert words == [0x80000001, 0x11802807, 0xA1C00301, 0x80000003, 0x023FF800]
    cd, tr = Evt2Decoder().decode(encode_evt2(ev, trig))
    assert np.array_equal(cd, ev) and np.array_equal(tr, trig)


def test_evt3_words_are_the_published_layout():
    """Metavision's EVT 3.0 page: type in bits 15..12; TIME_HIGH / TIME_LOW carry the high /
    low 12 bits of a 24-bit microsecond time; ADDR_Y y in 10..0; ADDR_X polarity 11, x 10..0."""
    ev = np.zeros(1, EVENT_DTYPE)
    ev[0] = (639, 479, 0x12345, 1)
    words = np.frombuffer(encode_evt3(ev), "<u2").tolist()
    assert words == [0x8012, 0x6345, 0x01DF, 0x2A7F]


def test_raw_header_is_the_metavision_layout(tmp_path):
    p = write_raw(tmp_path / "h.raw", _events(10), (1280, 720), "evt3")
    text = p.read_bytes().split(b"% end\n", 1)[0].decode()
    assert "% format EVT3;height=720;width=1280\n" in text and "% geometry 1280x720\n" in text
    assert all(line.startswith("% ") for line in text.splitlines())


# ---------------------------------------------------------------- Prophesee RAW: round trips, references


@pytest.mark.parametrize("encoding", ["evt2", "evt3"])
@pytest.mark.parametrize("header", ["format", "evt", "bare"])
def test_raw_roundtrip(tmp_path, encoding, header):
    ev = _events(30_000, t_max=40_000_000)  # past EVT3's 24-bit (16.8 s) clock
    trig = _triggers(20, 40_000_000, ids=4)
    p = write_raw(tmp_path / "r.raw", ev, (640, 480), encoding, trig, header=header)
    assert sniff(p) == f"raw_{encoding}"
    got, info = read_raw(p)
    assert np.array_equal(got, ev) and np.array_equal(info.triggers, trig)
    assert (info.width, info.height) == (640, 480) and info.encoding == encoding
    assert info.geometry_from == ("events" if header == "bare" else "header")
    got2, meta = read_event_file(p, sensor_size=(640, 480))
    assert np.array_equal(got2, ev) and meta.format == f"raw_{encoding}" and len(meta.triggers) == 20


def test_raw_evt2_time_high_rollover_and_split_buffers():
    ev = _events(5000, t_max=3 * (1 << 34))  # the 34-bit clock rolls over twice
    buf = encode_evt2(ev)
    assert np.array_equal(Evt2Decoder().decode(buf)[0], ev)
    dec = Evt2Decoder()
    parts = [dec.decode(buf[a : a + 4 * 333])[0] for a in range(0, len(buf), 4 * 333)]
    assert np.array_equal(np.concatenate(parts), ev)
    cd, _, idx = Evt2Decoder().decode(buf, with_index=True)
    assert np.all(np.frombuffer(buf, "<u4")[idx] >> 28 <= 1)  # each index points at its CD word


@pytest.mark.parametrize("compact", [False, True])
def test_raw_evt3_agrees_with_the_evt3_package(tmp_path, compact):
    """`evt3` (PyPI, a Rust decoder that matches Metavision's C++ decoder) reads our files as we do."""
    ref = pytest.importorskip("evt3")
    ev = _events(40_000, 1280, 720, t_max=40_000_000)
    trig = None
    if compact:
        ev = np.sort(ev, order=["t", "y", "p", "x"])
    else:
        trig = _triggers(30, 40_000_000)
    p = write_raw(tmp_path / "r.raw", ev, (1280, 720), "evt3", trig, compact=compact)
    events, triggers = ref.decode_file_with_triggers(str(p))
    assert (events.sensor_width, events.sensor_height) == (1280, 720) and len(events) == len(ev)
    for ours, theirs in (("x", events.x), ("y", events.y), ("p", events.p), ("t", events.t)):
        assert np.array_equal(ev[ours], theirs.astype(ev[ours].dtype)), ours
    got, info = read_raw(p)
    assert np.array_equal(got, ev)
    if trig is not None:
        assert np.array_equal(triggers.timestamp.astype(np.int64), trig["t"])
        assert np.array_equal(triggers.value, trig["p"]) and np.array_equal(info.triggers, trig)


def test_raw_evt2_agrees_with_expelliarmus(tmp_path):
    """expelliarmus (PyPI) writes and reads EVT 2.0; each side reads the other's file."""
    exp = pytest.importorskip("expelliarmus")
    ev = _events(20_000, t_max=30_000_000)
    p = write_raw(tmp_path / "ours.raw", ev, (640, 480), "evt2")
    theirs = exp.Wizard(encoding="evt2", fpath=str(p)).read()
    assert all(np.array_equal(theirs[k], ev[k]) for k in "txyp")
    arr = np.zeros(len(ev), [("t", "<i8"), ("x", "<i2"), ("y", "<i2"), ("p", "u1")])
    for k in "txyp":
        arr[k] = ev[k]
    q = tmp_path / "theirs.raw"
    exp.Wizard(encoding="evt2").save(str(q), arr)
    got, info = read_raw(q)  # their header has '% evt 2.0' and no geometry
    assert np.array_equal(got, ev) and info.geometry_from == "events"


@pytest.mark.parametrize("encoding", ["evt2", "evt3"])
def test_raw_overwritten_bytes_are_caught_at_their_offset(tmp_path, encoding):
    ev = _events(50_000)
    p = write_raw(tmp_path / "o.raw", ev, (640, 480), encoding)
    buf = bytearray(p.read_bytes())
    where = len(buf) // 2
    buf[where : where + 2000] = np.random.default_rng(3).integers(0, 256, 2000, dtype=np.uint8).tobytes()
    p.write_bytes(bytes(buf))
    with pytest.raises(DataFormatError, match=r"o\.raw: corrupt data at byte \d+: ") as exc:
        read_raw(p)
    at = int(str(exc.value).split("at byte ")[1].split(":")[0])
    assert where <= at < where + 2000


def test_raw_header_faults(tmp_path):
    body = encode_evt3(_events(100))
    cases = {
        b"% evt 2.1\n% end\n": "RAW encoding EVT21 is not supported",
        b"% format EVT3;height=480;width=640\n% geometry 640x400\n% end\n": "geometry and format disagree",
        b"% geometry 640by480\n% evt 3.0\n% end\n": "bad geometry",
        b"% date 2024\n% end\n": "names no encoding",
    }
    for head, match in cases.items():
        (tmp_path / "h.raw").write_bytes(head + body)
        with pytest.raises(DataFormatError, match=rf"h\.raw: .*{match}"):
            read_raw(tmp_path / "h.raw")
    (tmp_path / "h.raw").write_bytes(b"% evt 3.0\n% geometry 640x480\n% end\n" + body)
    with pytest.raises(DataFormatError, match="geometry 640x480 differs from the configured sensor size 320x240"):
        read_raw(tmp_path / "h.raw", sensor_size=(320, 240))
    assert read_raw(tmp_path / "h.raw", sensor_size=(640, 480))[1].width == 640
    (tmp_path / "h.raw").write_bytes(b"% evt 3.0\n% end\n" + body)
    with pytest.raises(DataFormatError, match=r"outside the 100x100 sensor"):
        read_raw(tmp_path / "h.raw", sensor_size=(100, 100))


def test_raw_evt3_is_the_bag_decoder(tmp_path, monkeypatch):
    """RAW EVT3 goes through evt3.Evt3Decoder, the same decoder the bag reader uses."""
    import snnstudy.data.readers.prophesee as pr

    calls = []

    class Spy(Evt3Decoder):
        def decode(self, buf, with_index=False):
            calls.append(len(buf))
            return super().decode(buf, with_index)

    monkeypatch.setattr(pr, "Evt3Decoder", Spy)
    monkeypatch.setattr(pr, "CHUNK_BYTES", 4096)  # several chunks: state carried across them
    ev = _events(5000)
    p = write_raw(tmp_path / "s.raw", ev, (640, 480), "evt3")
    assert np.array_equal(read_raw(p)[0], ev) and len(calls) > 5


# ---------------------------------------------------------------- ROS2 bags without a storage id


def _bag2(tmp_path, storage, name="b"):
    ev = _events(4000, 64, 48, t_max=200_000)
    depth = np.random.default_rng(0).integers(0, 4000, (6, 48, 64)).astype(np.uint16)
    dt = np.arange(6) * 33_333
    return write_rosbag(tmp_path / name, 2, ev, (64, 48), depth, dt, storage=storage), ev, depth


@pytest.mark.parametrize("storage, suffix", [("sqlite3", ".db3"), ("mcap", ".mcap")])
def test_ros2_empty_storage_identifier(tmp_path, storage, suffix):
    bag, ev, depth = _bag2(tmp_path, storage)
    meta = bag / "metadata.yaml"
    text = meta.read_text()
    assert f"storage_identifier: {storage}" in text
    meta.write_text(text.replace(f"storage_identifier: {storage}", "storage_identifier: ''"))
    got = read_bag(bag)
    assert np.array_equal(got.events[["x", "y", "p"]], ev[["x", "y", "p"]]) and np.array_equal(got.depth, depth)
    # as event_camera_py's test bag: quoted empty id, version 5, no per-file list
    lines = [ln for ln in meta.read_text().splitlines()]
    meta.write_text("\n".join(ln.replace("storage_identifier: ''", 'storage_identifier: ""')
                              .replace("version: 9", "version: 5") for ln in lines) + "\n")
    assert len(read_bag(bag).events) == len(ev)


@pytest.mark.parametrize("storage, suffix", [("sqlite3", ".db3"), ("mcap", ".mcap")])
def test_ros2_bare_storage_file(tmp_path, storage, suffix):
    bag, ev, depth = _bag2(tmp_path, storage)
    (f,) = [p for p in bag.iterdir() if p.suffix == suffix]
    bare = tmp_path / f"bare{suffix}"
    shutil.copy(f, bare)
    for p in (bare, tmp_path / "renamed.bin"):  # by suffix, and by magic alone
        if p != bare:
            shutil.copy(f, p)
        assert sniff(p) == "rosbag2"
        got = read_bag(p)
        assert got.format == "rosbag2" and len(got.events) == len(ev) and np.array_equal(got.depth, depth)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_folder_without_metadata(tmp_path, storage):
    bag, ev, depth = _bag2(tmp_path, storage)
    (bag / "metadata.yaml").unlink()
    assert sniff(bag) == "rosbag2"
    got = read_bag(bag)
    assert len(got.events) == len(ev) and np.array_equal(got.depth, depth)
    for p in bag.iterdir():
        p.unlink()
    with pytest.raises(DataFormatError, match="not a rosbag2 folder"):
        sniff(bag)
    with pytest.raises(DataFormatError, match="neither metadata.yaml nor .mcap / .db3 files"):
        read_bag(bag)


def test_ros2_empty_identifier_with_an_unknown_file(tmp_path):
    bag, _, _ = _bag2(tmp_path, "sqlite3")
    (db,) = bag.glob("*.db3")
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("storage_identifier: sqlite3", "storage_identifier: ''")
                    .replace(db.name, "data.bin"))
    db.rename(bag / "data.bin")
    assert len(read_bag(bag).events) == 4000  # a SQLite file under another name: by magic
    (bag / "data.bin").write_bytes(b"\0" * 100)
    with pytest.raises(DataFormatError, match=r"cannot open bag: .*names no storage, and the file is neither"):
        read_bag(bag)


# ---------------------------------------------------------------- bags decompressed within bounds

MIB = 2**20
BOMB_MIB = 100  # what the bombs below inflate to: over the 64 MiB any small bag may decompress to


def _zstd():
    try:
        from compression import zstd
    except ImportError:  # before Python 3.14: the backport rosbags depends on
        from backports import zstd
    return zstd


def _same(got, ev) -> bool:
    """The events a bag gave back are those written (times rebased to the first message)."""
    return np.array_equal(got[["x", "y", "p"]], ev[["x", "y", "p"]])


def _peak_bytes(fn):
    """The most Python-allocated memory while ``fn()`` runs (bz2 / lz4 / zstd outputs included)."""
    import tracemalloc

    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _ros1_records(b):
    """(header field -> (offset of its value, value), data offset, data length) of each ROS1 record."""
    pos = 13  # past b"#ROSBAG V2.0\n"
    while pos < len(b):
        end = pos + 4 + int.from_bytes(b[pos : pos + 4], "little")
        fields, i = {}, pos + 4
        while i < end:
            n = int.from_bytes(b[i : i + 4], "little")
            key = b[i + 4 : i + 4 + n].split(b"=", 1)[0]
            fields[key] = (i + 5 + len(key), b[i + 5 + len(key) : i + 4 + n])
            i += 4 + n
        size = int.from_bytes(b[end : end + 4], "little")
        yield fields, end + 4, size
        pos = end + 4 + size


def _ros1_rechunk(src, dst, kind, pad, declared_pad):
    """``src`` with ``pad`` bytes of zeros after its (only) chunk's records, the chunk's header
    declaring ``declared_pad`` of them; the bag header's index position follows the chunk's new length."""
    import bz2

    import lz4.frame

    b = bytearray(src.read_bytes())
    recs = list(_ros1_records(bytes(b)))
    head = next(f for f, _, _ in recs if f[b"op"][1] == b"\x03")
    ((fields, at, n),) = [r for r in recs if r[0][b"op"][1] == b"\x05"]
    assert fields[b"compression"][1] == kind.encode()
    plain = (bz2.decompress if kind == "bz2" else lz4.frame.decompress)(bytes(b[at : at + n]))
    if kind == "bz2":  # bz2 reads concatenated streams: 1 MiB of zeros is 40 bytes of them
        data = bz2.compress(plain) + bz2.compress(bytes(MIB)) * (pad // MIB)
    else:  # lz4 reads one frame
        data = lz4.frame.compress(plain + bytes(pad))
    struct.pack_into("<I", b, fields[b"size"][0], len(plain) + declared_pad)
    b[at - 4 : at + n] = struct.pack("<I", len(data)) + data
    off = head[b"index_pos"][0]
    struct.pack_into("<Q", b, off, struct.unpack_from("<Q", b, off)[0] + len(data) - n)
    dst.write_bytes(b)
    return dst


@pytest.mark.parametrize("kind, declared, match", [
    ("bz2", "honestly", rf"its chunks declare {BOMB_MIB}\.0 MiB decompressed, more than 1000 times the \d+ bytes"),
    ("bz2", "as before", r"the chunk at byte \d+ decompresses to more than the \d+ bytes it declares"),
    ("lz4", "as before", r"the chunk at byte \d+ decompresses to more than the \d+ bytes it declares"),
], ids=["bz2-declared", "bz2-undeclared", "lz4-undeclared"])
def test_ros1_chunk_inflating_past_its_bounds_is_refused(tmp_path, kind, declared, match):
    """A compressed chunk padded with 100 MiB of zeros (a few KB of bz2): refused at open by the size
    its header declares, or, declaring its old size, once it inflates past that; nothing is allocated."""
    ev = _events(2000, 64, 48, t_max=100_000)
    bag = write_rosbag(tmp_path / "a.bag", 1, ev, (64, 48), compression=kind)
    assert _same(read_bag(bag).events, ev)  # an intact compressed bag reads as written
    pad = BOMB_MIB * MIB
    bomb = _ros1_rechunk(bag, tmp_path / "bomb.bag", kind, pad, pad if declared == "honestly" else 0)

    def read():
        with pytest.raises(DataFormatError, match=rf"bomb\.bag: {match}"):
            read_bag(bomb)

    assert _peak_bytes(read) < 10 * MIB


def _mcap_records(b):
    """(position, op code, length) of each top-level MCAP record."""
    pos = 8  # past the magic
    while pos + 9 <= len(b):
        n = int.from_bytes(b[pos + 1 : pos + 9], "little")
        yield pos, b[pos], n
        pos += 9 + n


def _mcap_unindexed(src, dst, pad, declared_pad):
    """The MCAP file ``src`` as one without summary or indexes (rosbags decompresses its chunks as it
    opens it), its (only) chunk followed by an unknown record of ``pad`` zeros, declaring
    ``declared_pad`` of them."""
    zstd = _zstd()
    b = src.read_bytes()
    recs = list(_mcap_records(b))
    ((pos, _, n),) = [r for r in recs if r[1] == 0x06]
    body = b[pos + 9 : pos + 9 + n]
    k = int.from_bytes(body[28:32], "little")
    assert body[32 : 32 + k] == b"zstd"
    plain = zstd.decompress(body[40 + k :])
    data = zstd.compress(plain) if not pad else (zstd.compress(plain + b"\xff" + struct.pack("<Q", pad))
                                                 + zstd.compress(bytes(MIB)) * (pad // MIB))
    size = len(plain) + (9 + declared_pad if declared_pad else 0)
    chunk = body[:16] + struct.pack("<QI", size, 0) + body[28 : 32 + k] + struct.pack("<Q", len(data)) + data
    footer = b"\x02" + struct.pack("<QQQI", 20, 0, 0, 0) + b[:8]
    dst.write_bytes(b[: recs[1][0]] + b"\x06" + struct.pack("<Q", len(chunk)) + chunk + footer)
    return dst


@pytest.mark.parametrize("declared, match", [
    ("honestly", rf"the chunks of bomb\.mcap declare {BOMB_MIB}\.0 MiB decompressed, more than 1000 times"),
    ("as before", r"an MCAP zstd chunk decompresses to more than the \d+ bytes it declares"),
    ("in the summary", r"the chunks the summary of b\.mcap lists declare 100\.0 MiB decompressed"),
], ids=["declared", "undeclared", "summary"])
def test_mcap_chunk_inflating_past_its_bounds_is_refused(tmp_path, declared, match):
    """An MCAP zstd chunk inflating to 100 MiB (a few KB of zstd frames): refused before it is
    decompressed by the size its record or the summary declares, or once it inflates past that."""
    ev = _events(2000, 64, 48, t_max=100_000)
    bag = write_rosbag(tmp_path / "b", 2, ev, (64, 48), storage="mcap", compression="storage")
    assert _same(read_bag(bag).events, ev)
    (f,) = bag.glob("*.mcap")
    plain = _mcap_unindexed(f, tmp_path / "plain.mcap", 0, 0)
    assert _same(read_bag(plain).events, ev)  # the rewrite itself keeps the bag readable
    if declared == "in the summary":  # the chunk index's last field: the chunk's uncompressed size
        b = bytearray(f.read_bytes())
        ((pos, _, n),) = [r for r in _mcap_records(bytes(b)) if r[1] == 0x08]
        struct.pack_into("<Q", b, pos + 9 + n - 8, BOMB_MIB * MIB)
        f.write_bytes(b)
        bomb = bag
    else:
        pad = BOMB_MIB * MIB
        bomb = _mcap_unindexed(f, tmp_path / "bomb.mcap", pad, pad if declared == "honestly" else 0)

    def read():
        with pytest.raises(DataFormatError, match=rf"{bomb.name}: (cannot open bag: )?{match}"):
            read_bag(bomb)

    assert _peak_bytes(read) < 10 * MIB


def test_ros2_compressed_messages_are_inflated_within_the_bags_bounds(tmp_path):
    """rosbag2 'message' compression: each message is zstd; one of them inflating to 100 MiB (a few KB
    of zstd frames) is stopped at what the bag's size allows, before it is all allocated."""
    import sqlite3

    zstd = _zstd()
    ev = _events(2000, 64, 48, t_max=100_000)
    bag = write_rosbag(tmp_path / "m", 2, ev, (64, 48), compression="message")
    assert _same(read_bag(bag).events, ev)
    (db,) = bag.glob("*.db3")
    with sqlite3.connect(db) as con:
        rowid, data = con.execute("SELECT id, data FROM messages ORDER BY timestamp LIMIT 1").fetchone()
        bomb = zstd.decompress(data) + bytes(BOMB_MIB * MIB)
        con.execute("UPDATE messages SET data = ? WHERE id = ?",
                    (zstd.compress(zstd.decompress(data)) + zstd.compress(bytes(MIB)) * BOMB_MIB, rowid))
    assert len(bomb) > 64 * MIB and db.stat().st_size < 64 * MIB // 1000

    def read():
        with pytest.raises(DataFormatError, match=r"m: cannot read messages: ValueError: the message at \d+ ns "
                                                  r"decompresses to more than the \d+ bytes left of the 64 MiB"):
            read_bag(bag)

    assert _peak_bytes(read) < 80 * MIB


def test_ros2_bag_of_compressed_files_is_refused(tmp_path):
    """rosbag2 'file' compression: rosbags would inflate each whole file to disk, unbounded."""
    bag = write_rosbag(tmp_path / "z", 2, _events(500, 64, 48, t_max=100_000), (64, 48), compression="file")
    assert list(bag.glob("*.db3.zstd"))
    with pytest.raises(DataFormatError, match=r"z: cannot open bag: its storage files are compressed whole "
                                              r"\(compression_mode: file\)"):
        read_bag(bag)


# ---------------------------------------------------------------- read_event_file


def test_read_event_file_faults(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_event_file(tmp_path / "none.raw")
    (tmp_path / "l.csv").write_text("class,startTime_usec,endTime_usec\n1,0,10\n")
    with pytest.raises(DataFormatError, match=r"l\.csv: not an event file \(a labels_csv file"):
        read_event_file(tmp_path / "l.csv")
    (tmp_path / "d.dat").write_bytes(b"% Data file containing CD events.\n% Version 2\n% Height 480\n" + b"\0" * 50)
    with pytest.raises(DataFormatError, match=r"d\.dat: .*not a Prophesee RAW file"):
        read_event_file(tmp_path / "d.dat")
