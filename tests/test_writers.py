"""Writers round-trip through the readers: AEDAT 3.1 + labels, UTD MAT, ROS1/ROS2 bags."""

from pathlib import Path

import numpy as np
import pytest

from snnstudy.data.readers import dvs_gesture as dg
from snnstudy.data.readers.aedat import read_aedat
from snnstudy.data.readers.evt3 import encode_evt3
from snnstudy.data.readers.rosbag import (
    _event_array_raw,
    event_array_bytes,
    read_bag,
    typestore_with_event_msgs,
)
from snnstudy.data.readers.utd import read_depth_mat
from snnstudy.data.types import EVENT_DTYPE
from snnstudy.data.writers import write_aedat31, write_labels_csv, write_rosbag, write_utd_mat

T0 = 1_700_000_000_000_000_000


def _events(n, w=128, h=128, t_max=500_000, seed=0):
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"] = rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(0, 2, n)
    ev["t"] = np.sort(rng.integers(0, t_max, n))
    return ev


def _depth(f=6, h=12, w=16, seed=0):
    return np.random.default_rng(seed).integers(0, 4000, (f, h, w)).astype(np.uint16)


def test_aedat31_and_labels_roundtrip(tmp_path):
    ev = _events(20_000)
    write_aedat31(tmp_path / "user01_lab.aedat", ev, packet_events=1000)
    write_labels_csv(tmp_path / "user01_lab_labels.csv", [(3, 1000, 200_000), (3, 100_000, 400_000)])
    got, info = read_aedat(tmp_path / "user01_lab.aedat", sensor_size=(128, 128))
    assert np.array_equal(got, ev) and info.packets == 20
    rows = dg.read_labels(tmp_path / "user01_lab_labels.csv")
    assert rows.tolist() == [[3, 1000, 200_000], [3, 100_000, 400_000]]


@pytest.mark.parametrize("version", ["v5", "v7.3"])
def test_utd_mat_roundtrip(tmp_path, version):
    vol = _depth()
    p = write_utd_mat(tmp_path / "a3_s2_t1_depth.mat", vol, version=version)
    assert np.array_equal(read_depth_mat(p), vol)
    if version == "v5":
        import scipy.io

        assert scipy.io.loadmat(p)["d_depth"].shape == (12, 16, 6)  # UTD's (H, W, F)


@pytest.mark.parametrize("n", [0, 1, 2, 7])
def test_event_array_fast_paths_match_rosbags(n):
    """Our bulk (de)serialisation of EventArray equals rosbags' per-field one, ROS1 and CDR."""
    ev = _events(n)
    ns = T0 + ev["t"] * 1000 + 123
    for cdr in (False, True):
        ts = typestore_with_event_msgs(cdr)
        raw = event_array_bytes(ev, ns, T0 + 5, 640, 480, cdr=cdr, frame_id="cam")
        name = "prophesee_event_msgs/msg/EventArray"
        msg = ts.deserialize_cdr(raw, name) if cdr else ts.deserialize_ros1(raw, name)
        assert (msg.width, msg.height, len(msg.events)) == (640, 480, n)
        assert [(e.x, e.y, e.ts.sec * 10**9 + e.ts.nanosec, int(e.polarity)) for e in msg.events] == [
            (int(a["x"]), int(a["y"]), int(b), int(a["p"])) for a, b in zip(ev, ns, strict=True)
        ]
        again = ts.serialize_cdr(msg, name) if cdr else ts.serialize_ros1(msg, name)
        assert bytes(again) == raw
        got, got_ns, w, h = _event_array_raw(raw, cdr)
        assert np.array_equal(got[["x", "y", "p"]], ev[["x", "y", "p"]]) and np.array_equal(got_ns, ns)


@pytest.mark.parametrize(
    "version, name, storage, msgtype",
    [
        (1, "b.bag", "sqlite3", "prophesee_event_msgs/msg/EventArray"),
        (1, "d.bag", "sqlite3", "dvs_msgs/msg/EventArray"),
        (2, "b2", "sqlite3", "prophesee_event_msgs/msg/EventArray"),
        (2, "b3", "mcap", "dvs_msgs/msg/EventArray"),
    ],
)
def test_rosbag_roundtrip(tmp_path, version, name, storage, msgtype):
    ev = _events(30_000, 346, 260, t_max=900_000)
    ev["t"] += 20_000  # events start after the first depth frame
    depth, dt = _depth(f=28), np.arange(28) * 33_333
    p = write_rosbag(tmp_path / name, version, ev, (346, 260), depth, dt, t0_ns=T0, storage=storage,
                     event_msgtype=msgtype)
    bag = read_bag(p, need=("event", "depth"))
    assert bag.format == f"rosbag{version}"
    assert bag.topics[bag.event_topic] == msgtype and bag.depth_topic == "/camera/depth/image_rect_raw"
    assert bag.t0_ns == T0 and (bag.width, bag.height) == (346, 260)
    assert np.array_equal(bag.events, ev)  # one clock: us since the first message
    assert np.array_equal(bag.depth, depth) and np.array_equal(bag.depth_t_us, dt)


def test_rosbag_evt3_packet_ros2_and_old_name(tmp_path):
    """EventPacket (and its old name) with EVT3 bytes: sensor time mapped to the ROS clock."""
    from rosbags.rosbag2 import Writer

    ts = typestore_with_event_msgs(True)
    ev = _events(4000, 640, 480, t_max=400_000)
    ev["t"] += 7_000_000  # sensor clock != ROS clock
    for msgtype, stem in (("event_camera_msgs/msg/EventPacket", "p"), ("event_array_msgs/msg/EventArray", "o")):
        cls, hdr, tm = ts.types[msgtype], ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
        with Writer(tmp_path / stem, version=9) as w:
            conn = w.add_connection("/event_camera/events", msgtype, typestore=ts)
            for k, a in enumerate(range(0, len(ev), 500)):
                chunk = ev[a : a + 500]
                stamp = T0 + int(chunk["t"][-1] - 7_000_000) * 1000
                msg = cls(header=hdr(stamp=tm(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="c"),
                          height=480, width=640, seq=k, time_base=0, encoding="evt3", is_bigendian=False,
                          events=np.frombuffer(encode_evt3(chunk), np.uint8))
                w.write(conn, stamp, ts.serialize_cdr(msg, msgtype))
        bag = read_bag(tmp_path / stem)
        assert bag.topics == {"/event_camera/events": msgtype}
        assert np.array_equal(bag.events[["x", "y", "p"]], ev[["x", "y", "p"]])
        assert np.array_equal(bag.events["t"], ev["t"] - ev["t"][0])
        assert bag.t0_ns == T0 + int(ev["t"][0] - 7_000_000) * 1000


def test_rosbag_prophesee_event_buffer_pre2019(tmp_path):
    from rosbags.rosbag1 import Writer

    ts = typestore_with_event_msgs(False)
    name = "prophesee_event_msgs/msg/PropheseeEventBuffer"
    E, B = ts.types["prophesee_event_msgs/msg/PropheseeEvent"], ts.types[name]
    hdr, tm = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    ev = _events(300, 304, 240, t_max=50_000)
    ev["t"] += 1_000_000
    with Writer(tmp_path / "old.bag") as w:
        conn = w.add_connection("/prophesee/camera/cd_events_buffer", name, typestore=ts)
        for a in range(0, 300, 100):
            chunk = ev[a : a + 100]
            stamp = T0 + int(chunk["t"][-1]) * 1000
            msg = B(header=hdr(seq=a, stamp=tm(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="c"),
                    events=[E(x=int(e["x"]), y=int(e["y"]), p=bool(e["p"]), t=int(e["t"])) for e in chunk])
            w.write(conn, stamp, ts.serialize_ros1(msg, name))
    bag = read_bag(tmp_path / "old.bag")
    assert np.array_equal(bag.events[["x", "y", "p"]], ev[["x", "y", "p"]])
    assert np.array_equal(bag.events["t"], ev["t"] - ev["t"][0])
    assert bag.t0_ns == T0 + int(ev["t"][0]) * 1000


def test_rosbag_32fc1_depth_topic_autodetect(tmp_path):
    from rosbags.rosbag1 import Writer

    ts = typestore_with_event_msgs(False)
    img, hdr, tm = ts.types["sensor_msgs/msg/Image"], ts.types["std_msgs/msg/Header"], ts.types[
        "builtin_interfaces/msg/Time"]
    m = np.array([[0.5, 1.25], [np.nan, 3.0]], "<f4")
    with Writer(tmp_path / "f.bag") as w:
        color = w.add_connection("/camera/color/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        conn = w.add_connection("/camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image",
                                typestore=ts)
        for i in range(3):
            stamp = T0 + i * 33_000_000
            msg = img(header=hdr(seq=i, stamp=tm(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="d"),
                      height=2, width=2, encoding="32FC1", is_bigendian=0, step=8, data=m.view(np.uint8).ravel())
            w.write(conn, stamp, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
            w.write(color, stamp, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
    bag = read_bag(tmp_path / "f.bag")
    assert bag.depth_topic == "/camera/aligned_depth_to_color/image_raw" and bag.event_topic is None
    assert bag.depth.dtype == np.uint16 and bag.depth[2].tolist() == [[500, 1250], [0, 3000]]
    assert bag.depth_t_us.tolist() == [0, 33_000, 66_000]


def test_writer_rejects_unsorted(tmp_path):
    ev = _events(10)[::-1].copy()
    with pytest.raises(ValueError, match="sorted"):
        write_aedat31(tmp_path / "x.aedat", ev)
    with pytest.raises(ValueError, match="version must be 1 or 2"):
        write_rosbag(tmp_path / "x.bag", 3, ev, (128, 128))
    assert not Path(tmp_path / "x.bag").exists()


def test_prophesee_event_buffer_fast_path_matches_rosbags():
    from snnstudy.data.readers.rosbag import _event_buffer_raw_ros1

    ts = typestore_with_event_msgs(False)
    name = "prophesee_event_msgs/msg/PropheseeEventBuffer"
    E, B = ts.types["prophesee_event_msgs/msg/PropheseeEvent"], ts.types[name]
    hdr, tm = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    ev = _events(50, 304, 240)
    msg = B(header=hdr(seq=3, stamp=tm(sec=12, nanosec=345), frame_id="cam"),
            events=[E(x=int(e["x"]), y=int(e["y"]), p=bool(e["p"]), t=int(e["t"])) for e in ev])
    got, ns, stamp = _event_buffer_raw_ros1(bytes(ts.serialize_ros1(msg, name)))
    assert np.array_equal(got[["x", "y", "p"]], ev[["x", "y", "p"]]) and np.array_equal(ns, ev["t"] * 1000)
    assert stamp == 12 * 10**9 + 345
    assert _event_buffer_raw_ros1(b"\0" * 10) is None


@pytest.mark.parametrize("version", [1, 2])
def test_write_rosbag_writes_evt3_packets(tmp_path, version):
    """``event_msgtype=event_camera_msgs/msg/EventPacket`` writes EVT 3.0 payloads (it once wrote
    EventArray bytes under that type, which no reader could read)."""
    ev = _events(3000, 640, 480, t_max=300_000)
    path = write_rosbag(tmp_path / f"p{version}{'' if version == 2 else '.bag'}", version, ev, (640, 480),
                        event_msgtype="event_camera_msgs/msg/EventPacket", event_topic="/event_camera/events")
    bag = read_bag(path)
    assert bag.topics == {"/event_camera/events": "event_camera_msgs/msg/EventPacket"}
    assert np.array_equal(bag.events[["x", "y", "p"]], ev[["x", "y", "p"]])
    assert np.array_equal(bag.events["t"], ev["t"] - ev["t"][0])
