"""Sources as plugins: the registry, config schemas, renamed keys, the validation split, bad
files (content faults cached, transient ones retried), empty splits, damaged caches."""

import dataclasses
import errno
import logging
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from snnstudy import CONF_DIR
from snnstudy.data import EmptySplitError, load_dataset, synthetic
from snnstudy.data import sources as src
from snnstudy.data.__main__ import export_recordings, main
from snnstudy.data.readers.errors import DataFormatError
from snnstudy.data.sources import dvs_gesture as dvs_source
from snnstudy.data.store import StoreWarning
from snnstudy.data.types import EVENT_DTYPE, Recording
from snnstudy.errors import ConfigError

BUILT_IN = ["dvs_gesture", "multi", "rosbag", "synthetic", "utd_kinect2", "utd_mhad"]
CLASSES = ["right_hand_wave", "hand_clapping", "push"]
TINY_SYN = {"name": "synthetic", "n_subjects": 3, "test_subjects": [2], "val_subjects": [1], "trials": 1,
            "classes": ["right_hand_wave", "push"], "duration_ms": 300, "render_hz": 200, "workers": 1}


def _yaml(name):
    return OmegaConf.to_container(OmegaConf.load(CONF_DIR / "data" / f"{name}.yaml"), resolve=True)


def _events_release(tmp_path, subjects=3, trials=2):
    """A DVS-Gesture-layout release of random events: users 1..subjects, the last one test."""
    rng = np.random.default_rng(0)
    recs = []
    for s in range(subjects):
        for t in range(trials):
            for c in range(len(CLASSES)):
                ev = np.zeros(6000, EVENT_DTYPE)
                ev["x"], ev["y"] = rng.integers(0, 128, 6000), rng.integers(0, 128, 6000)
                ev["p"], ev["t"] = rng.integers(0, 2, 6000), np.sort(rng.integers(0, 400_000, 6000))
                recs.append(Recording(c, s, t, 400_000, events=ev, event_size=(128, 128)))
    res = export_recordings("dvs_gesture", tmp_path / "out", recs, CLASSES, test_subjects=[subjects])
    root = next(o.split("=", 1)[1] for o in res["overrides"] if o.startswith("data.root="))
    return {**_yaml("dvs_gesture"), "root": root, "classes": CLASSES, "val_subjects": []}


def _lists(d: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def _copy(split):
    return [(r.subject, r.label, r.trial, np.array(r.events)) for r in split.train + split.val + split.test]


# ---------------------------------------------------------------- registry and schemas


def test_every_built_in_source_is_found_by_name():
    for name in BUILT_IN:
        cls = src.find(name)
        assert cls.name == name and issubclass(cls, src.Source) and set(cls.modalities) <= {"event", "depth"}
    with pytest.raises(ConfigError, match=r"data\.name='nope': unknown source 'nope'; choose one of \[.*utd_mhad"):
        src.find("nope")


@pytest.mark.parametrize("name", [n for n in BUILT_IN if n != "multi"])
def test_each_yaml_validates_and_matches_its_schema_defaults(name):
    raw = _yaml(name)
    cls = src.find(name)
    got = _lists(dataclasses.asdict(cls.validate(raw)))
    defaults = _lists(dataclasses.asdict(cls.Config()))
    for key, value in got.items():
        if key != "root":
            assert value == defaults[key], key
    assert set(raw) - set(cls.renamed) == set(got) - {"module"}, "yaml and schema keys differ"


@pytest.mark.parametrize("key, value, match", [
    ("fps", "abc", r"data\.fps='abc': expected float"),
    ("val_subjects", ["x"], r"data\.val_subjects=\['x'\]: expected list\[int\]"),
    ("colour", 3, r"data\.colour=3: unknown key 'colour' for data.name=utd_mhad"),
    ("on_error", "maybe", r"data\.on_error='maybe': choose one of \['skip', 'fail'\]"),
    ("crop", [1, 2], r"data\.crop=\[1, 2\]"),
    ("resize", [128], r"data\.resize=\[128\]"),
    ("clip_ms", -5, r"data\.clip_ms=-5"),
])
def test_bad_keys_are_config_errors_naming_the_key(tmp_path, key, value, match):
    cfg = {**_yaml("utd_mhad"), "root": str(tmp_path / "absent"), key: value}
    with pytest.raises(ConfigError, match=match):
        load_dataset(cfg, tmp_path)  # before the (absent) root is looked at


def test_a_bad_key_inside_a_combined_source_names_its_place(tmp_path):
    multi = {"name": "multi", "vocabulary": "core", "sources": [{"name": "utd_mhad", "fps": "fast"}]}
    with pytest.raises(ConfigError, match=r"data\.sources\.0\.fps='fast'"):
        load_dataset(multi, tmp_path)
    with pytest.raises(ConfigError, match=r"data\.val_subjects=\[1\].*per source"):
        load_dataset({**multi, "val_subjects": [1]}, tmp_path)


# ---------------------------------------------------------------- renamed keys


def test_window_ms_still_works_as_clip_ms_with_a_warning(tmp_path, caplog):
    cfg = _events_release(tmp_path)
    with caplog.at_level(logging.WARNING, logger="snnstudy.data.sources"):
        old = load_dataset({**cfg, "window_ms": 100}, tmp_path / "c", progress=False)
    assert any("data.window_ms" in r.message and "data.clip_ms" in r.message for r in caplog.records)
    new = load_dataset({**cfg, "clip_ms": 100}, tmp_path / "c", progress=False)
    assert all(r.events["t"].max() < 100_000 for r in old.train)
    assert [len(r.events) for r in old.train] == [len(r.events) for r in new.train]


def test_synthetic_sensor_sizes_renamed_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="snnstudy.data.sources"):
        old = src.configure({**_yaml("synthetic"), "event_size": [64, 48], "depth_size": [80, 60]})
    assert old.cfg.generator().event_sensor_size == (64, 48) and old.cfg.generator().depth_sensor_size == (80, 60)
    assert sum("deprecated" in r.message for r in caplog.records) == 2
    assert src.configure(_yaml("synthetic")).cfg.generator() == synthetic.SyntheticConfig()


def test_old_names_still_compose_from_the_command_line():
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["data=utd_mhad", "data.window_ms=250"])
        syn = compose("config", overrides=["data.event_size=[64,64]"])
    assert src.configure(OmegaConf.to_container(cfg.data)).cfg.clip_ms == 250
    assert src.configure(OmegaConf.to_container(syn.data)).cfg.event_sensor_size == [64, 64]


# ---------------------------------------------------------------- validation split


def test_shipped_validation_defaults():
    assert _yaml("synthetic")["val_subjects"] == [3] and _yaml("utd_mhad")["val_subjects"] == [7]
    assert _yaml("utd_kinect2")["val_subjects"] == [5] and _yaml("rosbag")["val_subjects"] == []
    assert set(_yaml("dvs_gesture")["val_subjects"]) <= set(range(1, 24))  # training users
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        smoke = compose("config", overrides=["+debug=smoke"]).data
    assert smoke.val_subjects == [1] and smoke.test_subjects == [2] and smoke.n_subjects == 3


def test_synthetic_validation_comes_from_training_subjects_only(tmp_path):
    split = load_dataset(TINY_SYN, tmp_path, progress=False)
    subjects = [{r.subject for r in part} for part in (split.train, split.val, split.test)]
    assert subjects == [{0}, {1}, {2}]
    assert len(split.val) == 2 and split.classes == ["right_hand_wave", "push"]
    assert load_dataset({**TINY_SYN, "val_subjects": []}, tmp_path, progress=False).val == []
    with pytest.raises(ConfigError, match=r"data\.val_subjects=\[2\]: subject 2 is a test subject"):
        load_dataset({**TINY_SYN, "val_subjects": [2]}, tmp_path)
    with pytest.raises(ConfigError, match=r"data\.val_subjects=\[5\]: subject 5 is not a training subject.*\[0, 1\]"):
        load_dataset({**TINY_SYN, "val_subjects": [5]}, tmp_path)
    with pytest.raises(EmptySplitError, match=r"val_subjects=\[0, 1\] takes every training subject"):
        load_dataset({**TINY_SYN, "val_subjects": [0, 1]}, tmp_path)


def test_release_validation_users_come_from_the_training_list(tmp_path, capsys):
    cfg = _events_release(tmp_path)  # users 1, 2 train (trials_to_train.txt), 3 test
    split = load_dataset({**cfg, "val_subjects": [2]}, tmp_path / "c", progress=False)
    assert {r.subject for r in split.train} == {1} and {r.subject for r in split.val} == {2}
    assert {r.subject for r in split.test} == {3}
    with pytest.raises(ConfigError, match="subject 3 is a test subject"):
        load_dataset({**cfg, "val_subjects": [3]}, tmp_path / "c")
    with pytest.raises(ConfigError, match=r"subject 21 is not a training subject; choose from \[1, 2\]"):
        load_dataset({**cfg, "val_subjects": [21]}, tmp_path / "c")
    rc = main(["index", cfg["root"], "--dataset", "dvs_gesture", "--set", "val_subjects=[2]",
               "--set", f"classes=[{','.join(CLASSES)}]"])
    out = capsys.readouterr().out
    assert rc == 0 and '"val": 6' in out and '"train": 6' in out and '"test": 6' in out


def test_a_configured_test_subject_is_refused_even_when_absent(tmp_path):
    data = Path(__file__).parent / "data" / "utd_mhad"  # subjects 1 (train) and 4 (test)
    with pytest.raises(ConfigError, match=r"data\.val_subjects=\[2\]: subject 2 is a test subject"):
        load_dataset({**_yaml("utd_mhad"), "root": str(data), "val_subjects": [2]}, tmp_path)


def test_the_smoke_preset_works_with_a_real_source(tmp_path):
    """+debug=smoke sets the embedded dataset's keys (data.n_subjects, ...) whatever data= is: a
    real source leaves out those it does not have, and takes the ones it shares."""
    cfg = _events_release(tmp_path)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        data = compose("config", overrides=["+debug=smoke", "data=dvs_gesture", f"data.root={cfg['root']}",
                                            f"data.classes=[{','.join(CLASSES)}]"]).data
    assert data.n_subjects == 3 and data.val_subjects == [1]
    split = load_dataset(data, tmp_path / "c", progress=False)
    assert {r.subject for r in split.val} == {1} and {r.subject for r in split.test} == {3}
    with pytest.raises(ConfigError, match="unknown key 'colour'"):
        load_dataset({**OmegaConf.to_container(data), "colour": 1}, tmp_path / "c")


def test_combined_sources_keep_their_own_validation(tmp_path):
    cfg = _events_release(tmp_path)
    sub = {"name": "dvs_gesture", "root": cfg["root"], "classes": CLASSES}
    multi = {"name": "multi", "vocabulary": "core", "sources": [{**sub, "val_subjects": [1]}]}
    split = load_dataset(multi, tmp_path / "c", progress=False)
    assert {r.subject for r in split.val} == {1} and {r.subject for r in split.train} == {2}
    off = load_dataset({**multi, "val_subjects": []}, tmp_path / "c", progress=False)
    assert off.val == [] and {r.subject for r in off.train} == {1, 2}
    with pytest.raises(ConfigError, match=r"data\.sources\.0\.val_subjects=\[21, 22, 23\]"):
        load_dataset({**multi, "sources": [sub]}, tmp_path / "c")  # the dataset's default users are not here


# ---------------------------------------------------------------- bad files


def test_a_transient_fault_is_reported_not_cached_and_retried(tmp_path, monkeypatch, caplog):
    cfg = _events_release(tmp_path)
    real = dvs_source.read_aedat
    calls = []

    def flaky(path, **kw):
        calls.append(Path(path).name)
        if Path(path).name == "user01_fluorescent_led.aedat":
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        if Path(path).name == "user02_fluorescent.aedat":
            raise OSError(errno.EIO, "Input/output error", str(path))
        return real(path, **kw)

    monkeypatch.setattr(dvs_source, "read_aedat", flaky)
    first = load_dataset(cfg, tmp_path / "c", progress=False)
    assert len(first.skipped) == 2
    assert all("skipped (transient, will retry)" in s for s in first.skipped)
    assert any("user01_fluorescent_led.aedat" in s and "PermissionError" in s for s in first.skipped)
    assert any("user02_fluorescent.aedat" in s and "Input/output error" in s for s in first.skipped)
    monkeypatch.setattr(dvs_source, "read_aedat", lambda path, **kw: (calls.append(Path(path).name), real(path, **kw))[1])
    calls.clear()
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="snnstudy"):
        again = load_dataset(cfg, tmp_path / "c", progress=False)
    assert again.skipped == [] and sorted(calls) == ["user01_fluorescent_led.aedat", "user02_fluorescent.aedat"]
    n_files = len(list(Path(cfg["root"]).glob("*.aedat")))
    assert "decoding 2 file(s) of dvs_gesture into" in caplog.text  # the resumed build says what it reuses
    assert f"({n_files - 2} of {n_files} already there, from an earlier build)" in caplog.text
    assert len(again.train) + len(again.test) == len(first.train) + len(first.test) + 2 * len(CLASSES)


def test_a_content_fault_is_cached_with_its_reason(tmp_path, monkeypatch):
    cfg = _events_release(tmp_path)
    bad = Path(cfg["root"]) / "user02_fluorescent_led.aedat"
    bad.write_bytes(b"#!AER-DAT3.1\r\n#!END-HEADER\r\n" + b"\x01\x00\x01\x00" + b"\xff" * 24)
    first = load_dataset(cfg, tmp_path / "c", progress=False)
    assert len(first.skipped) == 1 and "user02_fluorescent_led.aedat" in first.skipped[0]
    assert "garbled" in first.skipped[0] and "transient" not in first.skipped[0]
    monkeypatch.setattr(dvs_source, "read_aedat", lambda *a, **k: pytest.fail("decoded again"))
    assert load_dataset(cfg, tmp_path / "c", progress=False).skipped == first.skipped
    with pytest.raises(DataFormatError, match="user02_fluorescent_led.aedat: garbled"):
        load_dataset({**cfg, "on_error": "fail"}, tmp_path / "c", progress=False)


@pytest.mark.parametrize("value", ["1e30", "inf"])
def test_a_labels_file_with_huge_numbers_is_skipped_or_fails_like_any_bad_file(tmp_path, capsys, value):
    cfg = _events_release(tmp_path)
    csv = Path(cfg["root"]) / "user01_fluorescent_labels.csv"
    csv.write_text(f"class,startTime_usec,endTime_usec\n1,1000,{value}\n")
    split = load_dataset(cfg, tmp_path / "c", progress=False)
    assert len(split.skipped) == 1 and "user01_fluorescent_labels.csv" in split.skipped[0]
    with pytest.raises(DataFormatError, match="user01_fluorescent_labels.csv"):
        load_dataset({**cfg, "on_error": "fail"}, tmp_path / "c", progress=False)
    rc = main(["index", cfg["root"], "--dataset", "dvs_gesture", "--set", f"classes=[{','.join(CLASSES)}]",
               "--set", "val_subjects=[]"])
    assert rc == 0 and "user01_fluorescent_labels.csv" in capsys.readouterr().out


def test_every_file_skipped_stops_with_one_line_naming_the_count_and_the_list(tmp_path):
    cfg = _events_release(tmp_path)
    files = sorted(Path(cfg["root"]).glob("*.aedat"))
    for p in files:
        p.write_bytes(b"#!AER-DAT3.1\r\n#!END-HEADER\r\n" + b"\x01\x00\x01\x00" + b"\xff" * 24)
    with pytest.raises(EmptySplitError) as info:
        load_dataset(cfg, tmp_path / "c", progress=False)
    msg = str(info.value)
    listing = tmp_path / "c" / "skipped" / "dvs_gesture.txt"
    assert "\n" not in msg and f"{len(files)} file(s) skipped" in msg and str(listing) in msg
    assert "garbled" in msg and len(listing.read_text().splitlines()) == len(files)
    assert isinstance(info.value, ValueError)


# ---------------------------------------------------------------- damaged caches


def _entry_offset(path, entry_prefix, key):
    with h5py.File(path, "r") as f:
        name = next(n for n in f if n.startswith(entry_prefix))
        ds = f[f"{name}/0/{key}"]
        return ds.id.get_offset(), ds.nbytes


def _overwrite(path, offset, n=65536):
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(np.random.default_rng(3).bytes(n))


def test_64k_overwritten_in_the_decoded_cache_is_caught_and_rebuilt(tmp_path):
    cfg = _events_release(tmp_path, subjects=2, trials=1)
    want = _copy(load_dataset(cfg, tmp_path / "c", progress=False))
    (cache,) = (tmp_path / "c" / "decoded").glob("dvs_gesture-*.h5")
    offset, nbytes = _entry_offset(cache, "00001", "events")
    _overwrite(cache, offset + 100, min(65536, nbytes - 100))
    with pytest.warns(StoreWarning, match="00001-.*fails its checksum"):
        got = _copy(load_dataset(cfg, tmp_path / "c", progress=False))
    for a, b in zip(got, want, strict=True):
        assert a[:3] == b[:3] and np.array_equal(a[3], b[3])


def test_64k_overwritten_in_the_synthetic_cache_is_caught_and_regenerated(tmp_path):
    want = _copy(load_dataset(TINY_SYN, tmp_path, progress=False))
    (path,) = tmp_path.glob("synthetic-*.h5")
    offset, nbytes = _entry_offset(path, "00001", "depth")
    assert nbytes > 65536
    _overwrite(path, offset)
    with pytest.warns(StoreWarning, match="entry 00001 is damaged"):
        got = _copy(load_dataset(TINY_SYN, tmp_path, progress=False))
    for a, b in zip(got, want, strict=True):
        assert a[:3] == b[:3] and np.array_equal(a[3], b[3])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_dataset(TINY_SYN, tmp_path, progress=False)


def test_depth_releases_are_resized_before_caching_by_default(tmp_path):
    data = Path(__file__).parent / "data" / "utd_mhad"
    split = load_dataset({**_yaml("utd_mhad"), "root": str(data), "val_subjects": []}, tmp_path, progress=False)
    assert {r.depth.shape[1:] for r in split.train + split.test} == {(120, 160)}
    assert _yaml("utd_kinect2")["resize"] == [160, 120]
    # never up: frames already smaller than data.resize stay as they are
    tiny = load_dataset({**_yaml("utd_mhad"), "root": str(data), "val_subjects": [], "resize": [640, 480]},
                        tmp_path, progress=False)
    assert {r.depth.shape[1:] for r in tiny.train} == {(240, 320)}
