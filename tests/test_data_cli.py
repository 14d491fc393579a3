"""The data CLI (inspect / index / export / bench) and the real sources behind load_dataset."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from snnstudy.data import EmptySplitError, load_dataset
from snnstudy.data import sources as src
from snnstudy.data.__main__ import export_recordings, main
from snnstudy.data.sources import dvs_gesture as dvs_source
from snnstudy.data.types import EVENT_DTYPE, Recording

DATA = Path(__file__).parent / "data"
SHARED = Path(os.environ.get("SNNSTUDY_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared")) / "data"
BAG = SHARED / "rosbag1_evt3" / "test_events_1.bag"
CLASSES = ["right_hand_wave", "hand_clapping", "push"]


def _run(capsys, *args):
    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return rc, (json.loads(cap.out) if rc == 0 else None), cap.err


def _recs(subjects=3, trials=2, depth=True, events=True, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for s in range(subjects):
        for t in range(trials):
            for c in range(len(CLASSES)):
                n = 500 + 50 * c
                ev = None
                if events:
                    ev = np.zeros(n, EVENT_DTYPE)
                    ev["x"], ev["y"] = rng.integers(0, 128, n), rng.integers(0, 128, n)
                    ev["p"], ev["t"] = rng.integers(0, 2, n), np.sort(rng.integers(0, 400_000, n))
                d = rng.integers(0, 4000, (12, 12, 16)).astype(np.uint16) if depth else None
                dt = (np.arange(12) * 33_333).astype(np.int64) if depth else None
                out.append(Recording(c, s, t, 400_000, events=ev, event_size=(128, 128) if events else None,
                                     depth=d, depth_t_us=dt, fps=30.0 if depth else None))
    return out


def _cfg(overrides, **extra):
    """A data config as Hydra would compose it from export's suggested overrides."""
    name = next(o.split("=", 1)[1] for o in overrides if o.startswith("data="))
    cfg = OmegaConf.load(src.CONF_DIR / "data" / f"{name}.yaml")
    cfg.merge_with_dotlist([o[5:] for o in overrides if o.startswith("data.")])
    cfg = OmegaConf.to_container(cfg, resolve=True)
    cfg.update(extra)
    return cfg


def _key(r):
    return (r.subject, r.trial, r.label)


# ---------------------------------------------------------------- inspect


def test_inspect_aedat2_real(capsys):
    rc, out, _ = _run(capsys, "inspect", DATA / "aedat2_dvs128" / "alex_walking_again.aedat")
    assert rc == 0 and out["format"] == "aedat2.0"
    assert out["events"] == 19_182 and out["on"] + out["off"] == 19_182 and out["triggers"] == 0
    assert round((out["t_last_us"] - out["t_first_us"]) / 1e6, 3) == 6.887
    assert (out["width"], out["height"]) == (128, 128)


def test_inspect_utd_real(capsys):
    rc, out, _ = _run(capsys, "inspect", DATA / "utd_mhad" / "a20_s4_t3_depth.mat")
    assert rc == 0 and out["format"] == "mat_v5"
    assert out["frames"] == 41 and out["shape"] == [41, 240, 320] and out["stored_shape"] == [240, 320, 41]
    assert out["dtype"] == "uint16" and out["min"] == 0 and 1000 < out["max"] < 8000


@pytest.mark.skipif(not BAG.exists(), reason="shared bag not available")
def test_inspect_bag_real(capsys):
    rc, out, _ = _run(capsys, "inspect", BAG)
    assert rc == 0 and out["format"] == "rosbag1"
    assert out["topics"] == {"/event_camera/events": "event_camera_msgs/msg/EventPacket"}
    assert (out["events"], out["on"], out["off"], out["triggers"]) == (343_474, 125_183, 218_291, 4_157)
    assert (out["width"], out["height"]) == (640, 480)


def _ev(n, w, h, t_max, t0=0, seed=0):
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"] = rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(0, 2, n)
    ev["t"] = t0 + np.sort(rng.integers(0, t_max, n))
    return ev


def test_inspect_aedat4_counts_agree_with_aedat(capsys, tmp_path):
    pytest.importorskip("dv_processing")
    from snnstudy.data.readers.aedat4 import DV_TRIGGER_DTYPE
    from snnstudy.data.writers import write_aedat4

    ev = _ev(12_345, 346, 260, 3_000_000, t0=1_700_000_000_000_000)
    trig = np.array([(ev["t"][10], 1), (ev["t"][20], 2), (ev["t"][30], 2)], DV_TRIGGER_DTYPE)
    frames = np.zeros((4, 260, 346), np.uint8)
    p = write_aedat4(tmp_path / "dv.aedat4", ev, (346, 260), trig, frames, ev["t"][[0, 100, 200, 300]])
    rc, out, _ = _run(capsys, "inspect", p)
    assert rc == 0 and out["format"] == "aedat4.0" and out["streams"]["events"] == "EVTS"
    on = int(ev["p"].sum())
    assert (out["events"], out["on"], out["off"], out["triggers"]) == (12_345, on, 12_345 - on, 3)
    assert (out["t_first_us"], out["t_last_us"]) == (int(ev["t"][0]), int(ev["t"][-1]))
    assert (out["width"], out["height"], out["frames"]) == (346, 260, 4)
    assert out["triggers_by_type"] == {"1": 1, "2": 2}
    aedat = pytest.importorskip("aedat")  # the reference decoder's own counts
    d = aedat.Decoder(p)
    pk = list(d)
    evs = np.concatenate([x["events"] for x in pk if "events" in x])
    assert (len(evs), int(evs["on"].sum()), int(evs["t"][0]), int(evs["t"][-1])) == \
        (out["events"], out["on"], out["t_first_us"], out["t_last_us"])
    assert sum(len(x["triggers"]) for x in pk if "triggers" in x) == out["triggers"]
    assert sum("frame" in x for x in pk) == out["frames"]
    assert d.id_to_stream()[0]["width"] == out["width"]


@pytest.mark.parametrize("encoding", ["evt2", "evt3"])
def test_inspect_raw_counts(capsys, tmp_path, encoding):
    from snnstudy.data.readers.evt3 import TRIGGER_DTYPE
    from snnstudy.data.writers import write_raw

    ev = _ev(30_000, 1280, 720, 20_000_000)
    trig = np.zeros(7, TRIGGER_DTYPE)
    trig["t"], trig["p"] = np.sort(np.random.default_rng(1).integers(0, 20_000_000, 7)), [1, 0, 1, 0, 1, 0, 1]
    p = write_raw(tmp_path / "rec.raw", ev, (1280, 720), encoding, trig)
    rc, out, _ = _run(capsys, "inspect", p)
    on = int(ev["p"].sum())
    assert rc == 0 and out["format"] == f"raw_{encoding}" and out["geometry_from"] == "header"
    assert (out["events"], out["on"], out["off"], out["triggers"]) == (30_000, on, 30_000 - on, 7)
    assert (out["t_first_us"], out["t_last_us"], out["width"], out["height"]) == \
        (int(ev["t"][0]), int(ev["t"][-1]), 1280, 720)
    assert out["triggers_by_value"] == {"0": 3, "1": 4}
    if encoding == "evt3":
        ref = pytest.importorskip("evt3")
        e, t = ref.decode_file_with_triggers(str(p))
        assert (len(e), int(e.p.sum()), int(e.t[0]), int(e.t[-1]), len(t), e.sensor_width, e.sensor_height) == \
            (out["events"], out["on"], out["t_first_us"], out["t_last_us"], out["triggers"], out["width"],
             out["height"])


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_inspect_ros2_empty_storage_id_and_bare_file(capsys, tmp_path, storage):
    import shutil

    from snnstudy.data.writers import write_rosbag

    ev = _ev(3000, 64, 48, 300_000)
    bag = write_rosbag(tmp_path / "bag", 2, ev, (64, 48), storage=storage)
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace(f"storage_identifier: {storage}", "storage_identifier: ''"))
    (f,) = [p for p in bag.iterdir() if p.name != "metadata.yaml"]
    bare = shutil.copy(f, tmp_path / f.name)
    on = int(ev["p"].sum())
    for p in (bag, bare):
        rc, out, err = _run(capsys, "inspect", p)
        assert rc == 0, err
        assert out["format"] == "rosbag2" and (out["events"], out["on"], out["off"]) == (3000, on, 3000 - on)
        assert (out["width"], out["height"], out["t_first_us"]) == (64, 48, 0)
        assert out["t_last_us"] == int(ev["t"][-1] - ev["t"][0])


def test_a_ros2_bag_with_idl_schemas_inspects_with_exact_counts(capsys, tmp_path):
    """Current ROS 2 recorders store each connection's types as IDL (ros2idl), one IDL per type
    with #include lines; such an .mcap reads like one with .msg text."""
    import numpy as np

    from snnstudy.data.writers import write_rosbag

    ev = _ev(2500, 64, 48, 300_000)
    depth = np.random.default_rng(0).integers(300, 4000, (3, 48, 64)).astype(np.uint16)
    bag = write_rosbag(tmp_path / "idl", 2, ev, (64, 48), depth, np.array([0, 100_000, 200_000]),
                       storage="mcap", schemas="idl")
    (mcap,) = bag.glob("*.mcap")
    raw = mcap.read_bytes()
    assert b"ros2idl" in raw and b'#include "std_msgs/msg/Header.idl"' in raw and b"ros2msg" not in raw
    rc, out, err = _run(capsys, "inspect", bag)
    assert rc == 0, err
    on = int(ev["p"].sum())
    assert (out["events"], out["on"], out["off"]) == (2500, on, 2500 - on)
    assert out["frames"] == 3 and out["shape"] == [3, 48, 64] and (out["min"], out["max"]) == (
        int(depth.min()), int(depth.max()))


def test_inspect_aedat2_header_and_random_bytes(capsys, tmp_path):
    p = tmp_path / "noise.aedat"
    p.write_bytes(b"#!AER-DAT2.0\r\n" + np.random.default_rng(5).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    rc, _, err = _run(capsys, "inspect", p)
    assert rc == 2 and err.count("\n") == 1 and "noise.aedat" in err and "corrupt data at byte" in err


def test_inspect_unreadable_file_is_one_line(capsys, tmp_path, monkeypatch):
    """A file we may not read: one line naming it, exit 2, no traceback. Root reads any file
    whatever its mode, so the denial is simulated at open() when running as root."""
    import builtins
    import os

    p = tmp_path / "locked.aedat"
    p.write_bytes((DATA / "aedat2_dvs128" / "alex_walking_again.aedat").read_bytes())
    p.chmod(0)
    if os.geteuid() == 0:
        real_open = builtins.open

        def denied(f, *a, **k):
            if str(f) == str(p):
                raise PermissionError(13, "Permission denied", str(f))
            return real_open(f, *a, **k)

        monkeypatch.setattr(builtins, "open", denied)
    rc, _, err = _run(capsys, "inspect", p)
    assert rc == 2 and err == f"error: {p}: Permission denied\n"


def test_inspect_bad_input_names_file(capsys, tmp_path):
    p = tmp_path / "broken.aedat"
    p.write_bytes(b"#!AER-DAT3.1\r\n#!END-HEADER\r\n" + b"\x01\x00\x01\x00" + b"\xff" * 24)
    rc, _, err = _run(capsys, "inspect", p)
    assert rc == 2 and "broken.aedat" in err and "garbled packet header" in err


# ---------------------------------------------------------------- export -> real readers -> Split


def _same(split_recs, originals, field):
    got = {_key(r): getattr(r, field) for r in split_recs}
    for r in originals:
        assert np.array_equal(got[_key(r)], getattr(r, field)), _key(r)


@pytest.mark.parametrize("fmt", ["dvs_gesture", "utd_mhad", "rosbag1", "rosbag2"])
def test_export_then_load_gives_the_same_recordings(tmp_path, capsys, fmt):
    recs = _recs(depth=fmt != "dvs_gesture", events=fmt != "utd_mhad")
    res = export_recordings(fmt, tmp_path / "out", recs, CLASSES, test_subjects=[3])
    cfg = _cfg(res["overrides"])
    split = load_dataset(cfg, tmp_path / "cache", progress=False)
    assert split.classes == CLASSES and split.skipped == []
    assert len(split.train) == 12 and len(split.test) == 6
    assert {r.subject for r in split.test} == {3}
    # subjects come back 1-based; compare on the original 0-based keys
    for r in split.train + split.test:
        r.subject -= 1
        if fmt != "utd_mhad":
            r.trial = r.trial if fmt == "dvs_gesture" else r.trial % 2
    if fmt == "utd_mhad":
        for r in split.train + split.test:
            r.trial -= 1
    if fmt != "utd_mhad":
        _same(split.train + split.test, recs, "events")
        assert all(r.event_size == (128, 128) for r in split.train)
    if fmt != "dvs_gesture":
        _same(split.train + split.test, recs, "depth")
        assert split.modalities == (("depth",) if fmt == "utd_mhad" else ("event", "depth"))
    # index agrees without decoding
    root = cfg["root"]
    sets = [f"{o[5:]}" for o in res["overrides"] if o.startswith("data.") and not o.startswith("data.root")]
    args = ["index", root, "--dataset", cfg["name"]] + [a for s in sets for a in ("--set", s)]
    rc, out, _ = _run(capsys, *args)
    assert rc == 0 and out["samples"] == 18 and out["splits"] == {"train": 12, "val": 0, "test": 6}
    assert out["classes"] == CLASSES and out["subjects"] == [1, 2, 3]


def test_dvs_gesture_layout_recorded_as_aedat4(tmp_path, capsys):
    """userNN_<light>.aedat4 (DV's format) in the DVS-Gesture layout indexes and loads like the
    release's AEDAT 3.1 files, to the same recordings."""
    pytest.importorskip("dv_processing")
    from snnstudy.data.readers.aedat import read_aedat31
    from snnstudy.data.writers import write_aedat4

    recs = _recs(depth=False)
    res = export_recordings("dvs_gesture", tmp_path / "out", recs, CLASSES, test_subjects=[3])
    cfg = _cfg(res["overrides"])
    want = load_dataset(cfg, tmp_path / "cache31", progress=False)
    root = Path(cfg["root"])
    for p in root.glob("*.aedat"):
        write_aedat4(p.with_suffix(".aedat4"), read_aedat31(p)[0], (128, 128), camera="DVS128")
        p.unlink()
    for lst in root.glob("trials_to_*.txt"):
        lst.write_text(lst.read_text().replace(".aedat\n", ".aedat4\n"))
    got = load_dataset(cfg, tmp_path / "cache4", progress=False)
    assert got.skipped == [] and len(got.train) == len(want.train) == 12 and len(got.test) == 6
    for a, b in zip(got.train + got.test, want.train + want.test, strict=True):
        assert _key(a) == _key(b) and np.array_equal(a.events, b.events)
    sets = [f"{o[5:]}" for o in res["overrides"] if o.startswith("data.") and not o.startswith("data.root")]
    rc, out, _ = _run(capsys, "index", root, "--dataset", "dvs_gesture", *[a for s in sets for a in ("--set", s)])
    assert rc == 0 and out["samples"] == 18


def test_skip_and_report_or_fail(tmp_path):
    recs = _recs(depth=False)
    res = export_recordings("dvs_gesture", tmp_path / "out", recs, CLASSES, test_subjects=[3])
    cfg = _cfg(res["overrides"])
    bad = Path(cfg["root"]) / "user02_fluorescent.aedat"
    bad.write_bytes(b"#!AER-DAT3.1\r\n#!END-HEADER\r\n" + b"\x01\x00\x01\x00" + b"\xff" * 24)
    (Path(cfg["root"]) / "user01_fluorescent_led_labels.csv").write_text(
        "class,startTime_usec,endTime_usec\n1,1000,2000\n2,99000000,99100000\n")
    split = load_dataset({**cfg, "cache": False}, tmp_path / "c", progress=False)
    assert len(split.skipped) == 2
    assert any("user02_fluorescent.aedat" in s and "garbled" in s for s in split.skipped)
    assert any("user01_fluorescent_led.aedat" in s and "outside the recording" in s for s in split.skipped)
    assert len(split.train) + len(split.test) == 18 - 6
    with pytest.raises(src.DataFormatError, match="user01_fluorescent_led.aedat: label row 2"):
        load_dataset({**cfg, "cache": False, "on_error": "fail"}, tmp_path / "c", progress=False)


def test_cache_skips_decoding(tmp_path, monkeypatch):
    recs = _recs(depth=False)
    res = export_recordings("dvs_gesture", tmp_path / "out", recs, CLASSES, test_subjects=[3])
    cfg = _cfg(res["overrides"])
    first = load_dataset(cfg, tmp_path / "cache", progress=False)

    def boom(*a, **k):
        raise AssertionError("decoded again")

    monkeypatch.setattr(dvs_source, "read_aedat", boom)
    again = load_dataset({**cfg, "on_error": "fail"}, tmp_path / "cache", progress=False)  # not a preprocessing key
    assert [len(r.events) for r in again.train] == [len(r.events) for r in first.train]
    with pytest.raises(AssertionError, match="decoded again"):
        load_dataset({**cfg, "on_error": "fail", "clip_ms": 100}, tmp_path / "cache", progress=False)
    # touching a source file invalidates its cache entry
    monkeypatch.undo()
    import os

    p = Path(cfg["root"]) / "user01_fluorescent.aedat"
    before = src.cache_key(cfg, [p])
    os.utime(p, ns=(p.stat().st_atime_ns, p.stat().st_mtime_ns + 10**9))
    assert src.cache_key(cfg, [p]) != before
    assert src.cache_key({**cfg, "on_error": "fail"}, [p]) == src.cache_key(cfg, [p])
    windowed = load_dataset({**cfg, "clip_ms": 100}, tmp_path / "cache", progress=False)
    assert all(r.events["t"].max() < 100_000 for r in windowed.train if len(r.events))


def test_vocabulary_and_multi_source(tmp_path):
    recs = _recs()
    dvs = export_recordings("dvs_gesture", tmp_path / "dvs", recs, CLASSES, test_subjects=[3])
    bags = export_recordings("rosbag1", tmp_path / "bags", recs, CLASSES, test_subjects=[3])
    dcfg, bcfg = _cfg(dvs["overrides"]), _cfg(bags["overrides"])
    core = src.vocabulary("core")
    one = load_dataset({**dcfg, "vocabulary": "core"}, tmp_path / "c", progress=False)
    assert one.classes == core
    # "push" is not a DVS-Gesture class name: dropped; the other two are in core
    assert sorted({core[r.label] for r in one.train}) == ["hand_clapping", "right_hand_wave"]
    multi = {
        "name": "multi",
        "vocabulary": "core",
        "val_subjects": [],  # the toy releases have users 1-3, not the datasets' default validation users
        "sources": [
            {"name": "dvs_gesture", "root": dcfg["root"], "classes": CLASSES},
            {"name": "rosbag", "root": bcfg["root"], "classes": CLASSES, "test_subjects": [3],
             "modalities": ["event"]},
        ],
    }
    split = load_dataset(multi, tmp_path / "c", progress=False)
    assert split.modalities == ("event",) and split.classes == core
    assert all(r.depth is None for r in split.train + split.test)  # only the configured modality kept
    assert len(split.train) == 2 * 8 and len(split.test) == 2 * 4
    with pytest.raises(ValueError, match="vocabulary"):
        load_dataset({**multi, "vocabulary": None}, tmp_path / "c", progress=False)


def test_real_utd_release(tmp_path):
    cfg = OmegaConf.to_container(OmegaConf.load(src.CONF_DIR / "data" / "utd_mhad.yaml"))
    cfg = {**cfg, "root": str(DATA / "utd_mhad"), "cache": False, "val_subjects": []}  # s1 is the one training subject
    split = load_dataset(cfg, tmp_path, progress=False)
    assert len(split.train) == 2 and len(split.test) == 1  # s1 train, s4 test
    assert sorted(r.depth.shape[0] for r in split.train + split.test) == [41, 48, 67]
    assert split.classes[split.test[0].label] == "catch"  # a20
    # swipe_left, draw_x, catch are not core gestures: nothing is left to train on
    with pytest.raises(EmptySplitError, match="no training recordings.*3 utd_mhad recording.*vocabulary=core"):
        load_dataset({**cfg, "vocabulary": "core"}, tmp_path)


def test_index_real_utd_and_bad_dataset(capsys):
    rc, out, _ = _run(capsys, "index", DATA / "utd_mhad", "--dataset", "utd_mhad", "--set", "val_subjects=[1]")
    assert rc == 0 and out["samples"] == 3 and len(out["classes"]) == 27
    assert out["subjects"] == [1, 4] and out["splits"] == {"train": 0, "val": 2, "test": 1}
    assert out["per_class"]["swipe_left"] == 1 and out["skipped"] == []
    rc, _, err = _run(capsys, "index", DATA, "--dataset", "multi_event")
    assert rc == 2 and "index reads one release" in err


def test_missing_root_is_clear(tmp_path, monkeypatch):
    monkeypatch.delenv("SNNSTUDY_DVS_GESTURE_ROOT", raising=False)
    cfg = OmegaConf.to_container(OmegaConf.load(src.CONF_DIR / "data" / "dvs_gesture.yaml"), resolve=True)
    with pytest.raises(ValueError, match="must point at the dvs_gesture release"):
        load_dataset(cfg, tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_dataset({**cfg, "root": str(tmp_path / "nope")}, tmp_path)


def test_cli_export_synthetic_tiny(tmp_path, capsys):
    sets = ["n_subjects=2", "test_subjects=[1]", "val_subjects=[]", "trials=1", "classes=[right_hand_wave,push]",
            "duration_ms=200", "render_hz=100", "workers=1"]
    args = ["export", tmp_path / "out", "--format", "rosbag2", "--cache-dir", tmp_path / "cache"]
    rc, out, err = _run(capsys, *args, *[a for s in sets for a in ("--set", s)])
    assert rc == 0, err
    assert out["files"] == 2 and "data=rosbag" in out["overrides"]
    split = load_dataset(_cfg(out["overrides"]), tmp_path / "cache", progress=False)
    assert split.classes == ["right_hand_wave", "push"] and len(split.train) == 2 and len(split.test) == 2


def test_bench_reports_rates(capsys):
    args = ["bench", "--events", "200000", "--files", "3"] + (["--bag", BAG] if BAG.exists() else [])
    rc, out, _ = _run(capsys, *args)
    assert rc == 0 and out["aedat31_Mev_s"] > 0 and out["evt3_Mev_s"] > 0
    assert out["release_files"] == 3 and out["release_samples"] == 30
    assert out["index_s"] > 0 and out["cached_load_s"] < out["first_load_s"]
    if BAG.exists():
        assert out["bag_events"] == 343_474 and out["bag_evt3_Mev_s"] > 0


def test_cached_samples_are_memory_mapped_and_ordered(tmp_path):
    recs = _recs()
    res = export_recordings("rosbag2", tmp_path / "out", recs, CLASSES, test_subjects=[3])
    cfg = _cfg(res["overrides"])
    first = load_dataset(cfg, tmp_path / "cache", progress=False)
    again = load_dataset(cfg, tmp_path / "cache", progress=False)
    for a, b in zip(first.train + first.test, again.train + again.test, strict=True):
        assert (a.subject, a.label, a.trial, a.duration_us, a.fps) == (b.subject, b.label, b.trial,
                                                                       b.duration_us, b.fps)
        assert np.array_equal(a.events, b.events) and np.array_equal(a.depth, b.depth)
        assert np.array_equal(a.depth_t_us, b.depth_t_us)
    rec = again.train[0]
    assert isinstance(rec.events.base, np.memmap) or isinstance(rec.events, np.memmap)
    assert isinstance(rec.depth.base, np.memmap) or isinstance(rec.depth, np.memmap)
    rec.events["x"][:] = 0  # copy-on-write: the cache file is not changed
    third = load_dataset(cfg, tmp_path / "cache", progress=False)
    assert np.array_equal(third.train[0].events, first.train[0].events)
    # one canonical order, the embedded dataset's: subject, class, trial
    keys = [(r.subject, r.label, r.trial) for r in again.train]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)


def test_export_debug_preset_unknown(tmp_path, capsys):
    rc, _, err = _run(capsys, "export", tmp_path / "o", "--format", "utd_mhad", "--debug", "nope",
                      "--cache-dir", tmp_path)
    assert rc == 2 and "nope" in err


def test_partial_source_config_gets_its_dataset_defaults(tmp_path, capsys):
    """data=paper's per-arm entries name only the source and its root: the rest comes from
    conf/data/<name>.yaml (classes, split protocol, topics)."""
    recs = _recs()
    res = export_recordings("rosbag1", tmp_path / "bags", recs, CLASSES, test_subjects=[3])
    root = _cfg(res["overrides"])["root"]
    split = load_dataset({"name": "rosbag", "root": root, "test_subjects": [3], "vocabulary": "core"},
                         tmp_path / "c", progress=False)
    defaults = src.source_defaults("rosbag")
    assert split.classes == src.vocabulary("core") and split.modalities == ("event", "depth")
    # CSV class ids 1..3 name the default classes' first three; two of those are core gestures
    native = [defaults["classes"][i] for i in range(3)]
    want = sorted(c for c in native if c in src.vocabulary("core"))
    assert sorted({split.classes[r.label] for r in split.train}) == want
    rc, out, _ = _run(capsys, "index", root, "--dataset", "rosbag")
    assert rc == 0 and out["samples"] == 18
    with pytest.raises(ValueError, match="unknown source 'nope'"):
        load_dataset({"name": "multi", "vocabulary": "core", "sources": [{"name": "nope"}]}, tmp_path)


def test_utd_kinect2_v73_release_with_crop_and_resize(tmp_path):
    """Kinect-V2 files as MAT v7.3 (HDF5): indexed by name, read transposed, cropped and resized
    per source (valid pixels averaged, as the encoder does) before caching."""
    from snnstudy.data.resize import downsample_depth
    from snnstudy.data.writers import write_utd_mat

    rng = np.random.default_rng(5)
    vols = {}
    for a, s, t in [(1, 1, 1), (10, 2, 1), (1, 3, 2), (10, 4, 5)]:
        vol = rng.integers(0, 4000, (4, 424, 512)).astype(np.uint16)
        vol[:, :10] = 0  # holes stay holes
        vols[(a, s, t)] = vol
        write_utd_mat(tmp_path / f"a{a}_s{s}_t{t}_depth_K2.mat", vol, "depth_K2", version="v7.3")
    cfg = {"name": "utd_kinect2", "root": str(tmp_path), "cache": False, "crop": [0, 0, 512, 400],
           "resize": [128, 100], "val_subjects": []}
    split = load_dataset(cfg, tmp_path / "c", progress=False)
    assert [r.subject for r in split.train] == [1, 3] and [r.subject for r in split.test] == [2, 4]
    names = src.source_defaults("utd_kinect2")["actions"]
    assert [names[r.label] for r in split.train] == ["right_hand_high_wave"] * 2
    assert [names[r.label] for r in split.test] == ["hand_clap"] * 2
    rec = split.test[1]
    assert rec.depth.shape == (4, 100, 128) and rec.depth.dtype == np.uint16
    want = np.rint(downsample_depth(vols[(10, 4, 5)][:, :400], (128, 100))).astype(np.uint16)
    assert np.array_equal(rec.depth, want) and rec.depth[:, :2].max() == 0
    with pytest.raises(ValueError, match="data.resize"):
        load_dataset({**cfg, "resize": [128]}, tmp_path / "c", progress=False)


def test_resize_events_per_modality(tmp_path):
    recs = _recs(subjects=2, trials=1)
    res = export_recordings("rosbag1", tmp_path / "bags", recs, CLASSES, test_subjects=[2])
    cfg = _cfg(res["overrides"], resize={"event": [32, 16], "depth": None}, cache=False)
    split = load_dataset(cfg, tmp_path / "c", progress=False)
    by_key = {(r.subject - 1, r.label): r for r in split.train + split.test}
    for r in recs:
        got = by_key[(r.subject, r.label)]
        assert got.event_size == (32, 16) and np.array_equal(got.depth, r.depth)
        assert np.array_equal(got.events["x"], r.events["x"] * 32 // 128)
        assert np.array_equal(got.events["y"], r.events["y"] * 16 // 128)


def test_rosbag_one_label_per_bag_and_inspect(tmp_path, capsys):
    """labels=per_bag: the class from data.bag_labels, else the bag's folder; ROS1 files and
    ROS2 folders are found; inspect reports the bag's topics and both streams."""
    from snnstudy.data.writers import write_rosbag

    recs = _recs(subjects=2, trials=1)
    root = tmp_path / "bags"
    for r in recs:
        folder = root / CLASSES[r.label]
        folder.mkdir(parents=True, exist_ok=True)
        stem = f"user{r.subject + 1}_t{r.trial + 1}"
        if r.label == 2:  # a ROS2 folder whose class comes from bag_labels, not its folder
            write_rosbag(root / "misc" / stem, 2, r.events, r.event_size, r.depth, r.depth_t_us)
        else:
            write_rosbag(folder / f"{stem}.bag", 1, r.events, r.event_size, r.depth, r.depth_t_us)
    cfg = {"name": "rosbag", "root": str(root), "labels": "per_bag", "classes": CLASSES,
           "bag_labels": {}, "test_subjects": [2], "cache": False}
    split = load_dataset(cfg, tmp_path / "c", progress=False)
    assert len(split.skipped) == 2 and all("misc" in s and "no label" in s for s in split.skipped)
    assert sorted((r.subject, CLASSES[r.label]) for r in split.train) == [(1, "hand_clapping"),
                                                                            (1, "right_hand_wave")]
    got = {(r.subject, r.label): r for r in split.train + split.test}
    for r in recs:
        if r.label != 2:
            assert np.array_equal(got[(r.subject + 1, r.label)].events, r.events)
    cfg["bag_labels"] = {"user1_t1": "push", "user2_t1": "push"}  # applies to every bag with that stem
    split = load_dataset(cfg, tmp_path / "c", progress=False)
    assert split.skipped == [] and {CLASSES[r.label] for r in split.train} == {"push"}
    rc, out, _ = _run(capsys, "inspect", root / "misc" / "user1_t1")
    assert rc == 0 and out["format"] == "rosbag2"
    assert out["topics"] == {"/prophesee/camera/cd_events_buffer": "prophesee_event_msgs/msg/EventArray",
                             "/camera/depth/image_rect_raw": "sensor_msgs/msg/Image"}
    r = next(r for r in recs if r.subject == 0 and r.label == 2)
    assert out["events"] == len(r.events) and out["frames"] == 12 and out["shape"] == [12, 12, 16]
    assert out["dtype"] == "uint16" and out["width"] == 128


def test_source_defaults_follow_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("SNNSTUDY_UTD_MHAD_ROOT", str(tmp_path / "a"))
    assert src.source_defaults("utd_mhad")["root"] == str(tmp_path / "a")
    monkeypatch.setenv("SNNSTUDY_UTD_MHAD_ROOT", str(tmp_path / "b"))
    d = src.source_defaults("utd_mhad")
    assert d["root"] == str(tmp_path / "b")
    d["actions"].append("mutated")  # callers get their own copy
    assert "mutated" not in src.source_defaults("utd_mhad")["actions"]
