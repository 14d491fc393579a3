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
