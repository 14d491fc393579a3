"""The embedded synthetic event + depth dataset: sensors, determinism, split, cache."""

import dataclasses
import warnings

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from snnstudy import CONF_DIR
from snnstudy.data import EVENT_DTYPE, load_dataset, synthetic

TINY = synthetic.SyntheticConfig(
    n_subjects=2, trials=1, classes=("right_hand_wave", "push"), duration_ms=300, render_hz=200
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    path = synthetic.generate(TINY, cache, workers=1, progress=False)
    recs, classes = synthetic.load(path)
    return path, recs, classes


def test_yaml_defaults_match_the_generator():
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("config").data)
    defaults = dataclasses.asdict(synthetic.SyntheticConfig())
    for key, value in defaults.items():
        got = cfg[key]
        assert (tuple(got) if isinstance(got, list) else got) == value, key
    assert len(cfg["classes"]) >= 10 and cfg["n_subjects"] >= 4 and cfg["trials"] >= 5


def test_recordings_cover_every_subject_class_and_trial(tiny):
    _, recs, classes = tiny
    assert classes == list(TINY.classes)
    keys = {(r.subject, r.label, r.trial) for r in recs}
    assert keys == {(s, c, t) for s in range(2) for c in range(2) for t in range(1)}


def test_event_stream_is_a_plausible_dvs_output(tiny):
    _, recs, _ = tiny
    for r in recs:
        ev = r.events
        assert ev.dtype == EVENT_DTYPE and ev.dtype.names == ("x", "y", "t", "p")
        assert r.event_size == (128, 128)
        assert ev["x"].max() < 128 and ev["y"].max() < 128
        assert np.all(np.diff(ev["t"]) >= 0)
        assert 0 <= ev["t"].min() and ev["t"].max() < r.duration_us
        assert set(np.unique(ev["p"])) == {0, 1}
        assert len(ev) > 1000  # a moving body makes events


def test_depth_frames_are_realsense_like(tiny):
    _, recs, _ = tiny
    for r in recs:
        d = r.depth
        assert d.dtype == np.uint16 and d.shape == (9, 120, 160)  # 300 ms at 30 fps
        assert r.fps == 30
        assert np.all(np.diff(r.depth_t_us) == pytest.approx(33333, abs=1))
        assert r.depth_t_us[-1] < r.duration_us  # one clock for both sensors
        zero = (d == 0).mean()
        assert 0.01 < zero < 0.5  # holes, but mostly valid
        valid = d[d > 0]
        assert valid.min() >= 200 and valid.max() <= TINY.depth_range_mm
        # Noise: a static background pixel is not constant over time.
        assert np.std(d[:, 5, 5].astype(float)) > 0 or np.std(d[:, 100, 150].astype(float)) > 0


def test_generation_is_deterministic(tmp_path):
    a = synthetic._generate_one(synthetic._jobs(TINY)[1])
    b = synthetic._generate_one(synthetic._jobs(TINY)[1])
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    other = dataclasses.replace(TINY, seed=1)
    c = synthetic._generate_one(synthetic._jobs(other)[1])
    assert len(c[0]) != len(a[0]) or not np.array_equal(c[1], a[1])


def test_subjects_differ():
    subjects = [job[1] for job in synthetic._jobs(dataclasses.replace(TINY, n_subjects=4))[::2]]
    assert len({(s.height, s.distance, s.speed, s.amplitude) for s in subjects}) == 4


def test_events_come_from_intensity_not_depth():
    """A brightness change with no motion makes events; threshold crossings are counted exactly."""
    h = w = 4
    logi = np.zeros((3, h, w), np.float32)
    logi[1, 0, 0] = 0.45  # +0.45 with C=0.2: two ON events (levels 0.2, 0.4)
    logi[2, 0, 0] = -0.05  # back down: -0.45 from the last level 0.4 -> two OFF events
    c = np.full((h, w), 0.2, np.float32)
    times = np.array([0, 10_000, 20_000])
    ev = synthetic._simulate_events(logi, times, c, c, 0, 0.0, 20_000, np.random.default_rng(0))
    assert list(ev["p"]) == [1, 1, 0, 0]
    assert set(zip(ev["x"], ev["y"], strict=True)) == {(0, 0)}
    # Linear interpolation between renders: level 0.2 of 0.45 is reached at 4444 us.
    # Timestamps are floored to the microsecond tick (float32 levels may land 1 us early).
    np.testing.assert_allclose(ev["t"], [4444, 8888, 15000, 19000], atol=1)
    # A 6 ms refractory period drops the crossings at 8888 us and 19000 us (4.4 and 4 ms after
    # the last accepted event); the reference level still moves on.
    ev = synthetic._simulate_events(logi, times, c, c, 6000, 0.0, 20_000, np.random.default_rng(0))
    assert list(ev["p"]) == [1, 0]
    np.testing.assert_allclose(ev["t"], [4444, 15000], atol=1)


def test_background_activity_noise_rate():
    logi = np.zeros((2, 32, 32), np.float32)
    c = np.full((32, 32), 0.2, np.float32)
    ev = synthetic._simulate_events(logi, np.array([0, 1_000_000]), c, c, 0, 2.0, 1_000_000,
                                    np.random.default_rng(0))
    assert abs(len(ev) - 2.0 * 32 * 32) < 4 * np.sqrt(2.0 * 32 * 32)


def test_cache_is_reused_and_keyed_by_config(tiny, monkeypatch):
    path, _, _ = tiny
    monkeypatch.setattr(synthetic, "_generate_one", lambda job: pytest.fail("regenerated"))
    assert synthetic.generate(TINY, path.parent, progress=False) == path
    assert dataclasses.replace(TINY, contrast=0.3).key() != TINY.key()


def test_corrupt_cache_is_regenerated_with_a_warning(tmp_path):
    cfg = dataclasses.replace(TINY, classes=("push",), n_subjects=2)
    path = tmp_path / f"synthetic-{cfg.key()}.h5"
    path.write_bytes(b"not an hdf5 file")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert synthetic.generate(cfg, tmp_path, workers=1, progress=False) == path
    assert any(str(path) in str(w.message) for w in caught)
    recs, _ = synthetic.load(path)
    assert len(recs) == 2


def test_unknown_gesture_is_rejected():
    with pytest.raises(ValueError, match="data.classes.*jump"):
        synthetic.SyntheticConfig(classes=("push", "jump"))


def test_split_is_by_subject(tmp_path):
    data = {"name": "synthetic", "test_subjects": [1], "val_subjects": [], "workers": 1,
            **dataclasses.asdict(dataclasses.replace(TINY, classes=("push",)))}
    split = load_dataset(data, tmp_path)
    assert {r.subject for r in split.train} == {0} and {r.subject for r in split.test} == {1}
    with pytest.raises(ValueError, match="test_subjects"):
        load_dataset({**data, "test_subjects": [0, 1]}, tmp_path)
    with pytest.raises(ValueError, match="unknown key.*colour"):
        load_dataset({**data, "colour": 3}, tmp_path)
