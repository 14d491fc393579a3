"""The one sample store: entries written as they come, checksums checked on load, damage rebuilt."""

import multiprocessing as mp
import warnings

import h5py
import numpy as np
import pytest

from snnstudy.data.store import SampleStore, Skipped, StoreWarning
from snnstudy.data.types import EVENT_DTYPE


def _sample(seed, n_events=8000, frames=8):
    rng = np.random.default_rng(seed)
    ev = np.zeros(n_events, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"] = rng.integers(0, 128, n_events), rng.integers(0, 128, n_events), rng.integers(0, 2, n_events)
    ev["t"] = np.sort(rng.integers(0, 10**6, n_events))
    depth = rng.integers(0, 4000, (frames, 60, 80)).astype(np.uint16)
    return {"duration_us": 10**6, "seed": seed}, {"events": ev, "depth": depth,
                                                 "depth_t_us": np.arange(frames, dtype=np.int64) * 33_333}


class Producer:
    """Produces entries by name (seed = its number) and counts what it was asked for."""

    def __init__(self, skip=(), hold=()):
        self.asked: list[list[str]] = []
        self.skip, self.hold = set(skip), set(hold)

    def __call__(self, todo):
        self.asked.append(list(todo))
        for name in todo:
            if name in self.hold:  # e.g. a transient read error: nothing stored
                continue
            yield name, (Skipped(f"{name}: broken") if name in self.skip else [_sample(int(name))])


NAMES = [f"{i:03d}" for i in range(6)]


def _fill(path, producer, identity=None):
    store = SampleStore(path, identity or {"what": "test"})
    return store, store.fill(NAMES, producer)


def _same(store, entries):
    for name in NAMES:
        if entries[name].skip:
            continue
        ((attrs, arrays),) = store.arrays(entries[name])
        want_attrs, want = _sample(int(name))
        assert attrs == want_attrs
        for key, arr in want.items():
            assert arrays[key].dtype == arr.dtype and np.array_equal(arrays[key], arr), (name, key)


def _dataset_offset(path, name, key):
    with h5py.File(path, "r") as f:
        ds = f[f"{name}/0/{key}"]
        return ds.id.get_offset(), ds.nbytes


def test_round_trip_is_memory_mapped_and_copy_on_write(tmp_path):
    path = tmp_path / "s.h5"
    store, entries = _fill(path, Producer(skip={"002"}))
    _same(store, entries)
    assert entries["002"].skip == "002: broken"
    ((_, arrays),) = store.arrays(entries["000"])
    assert isinstance(arrays["events"], np.memmap) and isinstance(arrays["depth"], np.memmap)
    arrays["depth"][:] = 0  # copy-on-write: the file keeps its data
    again, entries = _fill(path, Producer())
    _same(again, entries)


def test_only_missing_entries_are_produced(tmp_path):
    path = tmp_path / "s.h5"
    first = Producer(hold={"004"})
    _, entries = _fill(path, first)
    assert "004" not in entries and first.asked == [NAMES]
    second = Producer()
    store, entries = _fill(path, second)
    assert second.asked == [["004"]]  # the rest, skips included, come from the file
    _same(store, entries)
    third = Producer()
    _fill(path, third)
    assert third.asked == []


def test_empty_arrays_round_trip(tmp_path):
    store = SampleStore(tmp_path / "e.h5", {})
    empty = {"events": np.zeros(0, EVENT_DTYPE), "depth": np.zeros((0, 3, 4), np.uint16)}
    entries = store.fill(["a"], lambda todo: iter([("a", [({"n": 0}, empty)])]))
    ((attrs, arrays),) = store.arrays(entries["a"])
    assert arrays["events"].dtype == EVENT_DTYPE and arrays["events"].shape == (0,)
    assert arrays["depth"].shape == (0, 3, 4)


@pytest.mark.parametrize("key", ["events", "depth"])
def test_64k_overwritten_in_a_dataset_is_caught_and_only_that_entry_rebuilt(tmp_path, key):
    path = tmp_path / "s.h5"
    _fill(path, Producer())
    offset, nbytes = _dataset_offset(path, "003", key)
    assert nbytes >= 65536
    with open(path, "r+b") as f:
        f.seek(offset + (nbytes - 65536) // 2)
        f.write(np.random.default_rng(1).bytes(65536))
    again = Producer()
    with pytest.warns(StoreWarning, match="entry 003 is damaged.*fails its checksum"):
        store, entries = _fill(path, again)
    assert again.asked == [["003"]]
    _same(store, entries)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # rebuilt: no warning the next time
        _fill(path, Producer())


@pytest.mark.parametrize("where", [0.0, 0.25, 0.5, 0.75, 1.0])
def test_64k_overwritten_anywhere_never_returns_wrong_data(tmp_path, where):
    path = tmp_path / "s.h5"
    _fill(path, Producer())
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.seek(int((size - 65536) * where))
        f.write(np.random.default_rng(2).bytes(65536))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        store, entries = _fill(path, Producer())
    assert any(issubclass(w.category, StoreWarning) for w in caught)
    _same(store, entries)


def test_unreadable_file_and_other_identity_are_rebuilt_whole(tmp_path):
    path = tmp_path / "s.h5"
    path.write_bytes(b"not an hdf5 file")
    p = Producer()
    with pytest.warns(StoreWarning, match="unreadable"):
        store, entries = _fill(path, p)
    assert p.asked == [NAMES]
    _same(store, entries)
    p = Producer()
    with pytest.warns(StoreWarning, match="another version or config"):
        _fill(path, p, identity={"what": "other"})
    assert p.asked == [NAMES]


def test_an_entry_cut_short_is_rebuilt(tmp_path):
    path = tmp_path / "s.h5"
    _fill(path, Producer())
    with h5py.File(path, "a") as f:
        f["001"].attrs["complete"] = False  # as a write killed before its last step leaves it
    p = Producer()
    with pytest.warns(StoreWarning, match="entry 001 is damaged.*written only in part"):
        store, entries = _fill(path, p)
    assert p.asked == [["001"]]
    _same(store, entries)


def _slow_fill(path, marker_dir, i):
    import time

    def produce(todo):
        (marker_dir / f"produced-{i}").write_text(",".join(todo))
        for name in todo:
            time.sleep(0.2)  # long enough for the other process to start meanwhile
            yield name, [_sample(int(name))]

    store = SampleStore(path, {"what": "test"})
    entries = store.fill(NAMES, produce)
    _same(store, entries)


def test_two_processes_at_once_build_it_once(tmp_path):
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_slow_fill, args=(tmp_path / "s.h5", tmp_path, i)) for i in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    assert len(list(tmp_path.glob("produced-*"))) == 1
