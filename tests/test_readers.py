"""Readers on the real sample files (exact counts) and on hand-made bad input."""

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from snnstudy.data.readers import DataFormatError, sniff
from snnstudy.data.readers import dvs_gesture as dg
from snnstudy.data.readers.aedat import read_aedat, read_aedat2, read_aedat31
from snnstudy.data.readers.evt3 import Evt3Decoder, encode_evt3
from snnstudy.data.readers.rosbag import _image_mm, read_bag
from snnstudy.data.readers.utd import parse_name, read_depth_mat
from snnstudy.data.types import EVENT_DTYPE
from snnstudy.data.writers import write_aedat31, write_utd_mat

DATA = Path(__file__).parent / "data"
# ../shared/data beside the repo (SNNSTUDY_SHARED_DIR names another shared/ folder)
SHARED = Path(os.environ.get("SNNSTUDY_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared")) / "data"
BAG = SHARED / "rosbag1_evt3" / "test_events_1.bag"
needs_bag = pytest.mark.skipif(not BAG.exists(), reason=f"{BAG} not available")


@pytest.fixture(params=[False, True], ids=["numpy", "native"])
def native(request) -> bool:
    """Both EVT3 decoders: the vectorised numpy one and the C state machine."""
    from snnstudy.data.readers import _native

    if request.param and _native.lib() is None:
        pytest.skip("no C compiler here (or SNNSTUDY_NATIVE=0): the numpy decoder is tested")
    return request.param


@pytest.fixture(params=["copy", "shared"])
def real(request) -> Path:
    """The real sample files: the copies in tests/data, and ../shared/data when it is there."""
    if request.param == "copy":
        return DATA
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} not available (the copies in tests/data are tested)")
    return SHARED


def _events(n, w=128, h=128, t_max=1_000_000, seed=0):
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"] = rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(0, 2, n)
    ev["t"] = np.sort(rng.integers(0, t_max, n))
    return ev


# ---------------------------------------------------------------- AEDAT 3.1


@pytest.mark.parametrize(
    "name, n, first",
    [("aedat1_for_testing", 12, (0, 0, 10, 1)), ("aedat2_led", 18, (0, 0, 10, 1)),
     ("aedat3_fluorescent", 5, (127, 126, 15, 1))],
)
def test_aedat31_thirdparty_counts(real, name, n, first):
    ev, info = read_aedat(real / "aedat31_thirdparty" / f"{name}.aedat")
    assert info.version == "3.1" and len(ev) == n
    assert tuple(ev[0].tolist()) == first
    assert np.all(np.diff(ev["t"]) >= 0)


def test_aedat31_slices_match_other_project(real):
    """ugurcancakal/DVSGesture's test asserts these clipped sequences (start <= t < end)."""
    d = real / "aedat31_thirdparty"
    ev, _ = read_aedat(d / "aedat1_for_testing.aedat")
    rows = dg.read_labels(d / "aedat1_for_testing_labels.csv")
    segs = dg.slice_rows(ev, rows, "x")
    got = [[(int(e["t"]) + s, int(e["x"]), int(e["y"]), int(e["p"])) for e in seg] for _, seg, s, _ in segs]
    assert got == [
        [(25, 10, 20, 0), (38, 120, 59, 1), (48, 5, 9, 0)],
        [(102865, 15, 19, 1), (102898, 28, 36, 0), (119579, 32, 44, 1)],
        [],
    ]


def test_aedat31_lf_and_crlf_headers_equal(tmp_path):
    ev = _events(3000)
    a = write_aedat31(tmp_path / "crlf.aedat", ev, line_end="\r\n")
    b = write_aedat31(tmp_path / "lf.aedat", ev, line_end="\n")
    assert b"\r\n" not in b.read_bytes()[:80]
    ea, eb = read_aedat31(a)[0], read_aedat31(b)[0]
    assert np.array_equal(ea, ev) and np.array_equal(eb, ev)


def test_aedat31_timestamp_overflow(tmp_path):
    ev = _events(1000)
    ev["t"] += (1 << 31) - 500_000  # crosses the 31-bit boundary halfway
    p = write_aedat31(tmp_path / "o.aedat", ev, packet_events=300)
    got, info = read_aedat31(p)
    assert np.array_equal(got["t"], ev["t"]) and got["t"].max() > (1 << 31)


def test_aedat31_skips_other_packets(tmp_path):
    ev = _events(100)
    special = np.array([0x12345678, 7] * 3, "<u4").tobytes()  # would decode as garbage polarity
    p = write_aedat31(tmp_path / "s.aedat", ev, extra_packets=[(0, special), (2, b"\0" * 64)])
    got, info = read_aedat31(p)
    assert np.array_equal(got, ev)
    assert info.skipped_packets == {0: 1, 2: 1}


def test_aedat31_valid_bit(tmp_path):
    ev = _events(50)
    p0 = write_aedat31(tmp_path / "v0.aedat", ev, valid=False)
    p1 = write_aedat31(tmp_path / "v1.aedat", ev, valid=True)
    assert len(read_aedat31(p0)[0]) == 50  # ignored by default
    assert len(read_aedat31(p0, honour_valid=True)[0]) == 0
    assert len(read_aedat31(p1, honour_valid=True)[0]) == 50


def test_aedat31_truncated_last_packet_warns(tmp_path):
    ev = _events(1000)
    p = write_aedat31(tmp_path / "t.aedat", ev, packet_events=400)
    p.write_bytes(p.read_bytes()[:-8 * 150 - 3])  # cut 150 events and a bit
    with pytest.warns(UserWarning, match="truncated"):
        got, info = read_aedat31(p)
    assert info.truncated and len(got) == 1000 - 151
    assert np.array_equal(got, ev[: len(got)])


def test_aedat31_coordinates_checked(tmp_path):
    ev = _events(20, w=200)
    p = write_aedat31(tmp_path / "c.aedat", ev)
    with pytest.raises(DataFormatError, match=r"c\.aedat.*exceed the sensor size 128x128"):
        read_aedat31(p, sensor_size=(128, 128))
    assert read_aedat31(p, sensor_size=(240, 180))[1].width == 240


def test_aedat31_garbled_and_wrong_magic(tmp_path):
    p = write_aedat31(tmp_path / "g.aedat", _events(100))
    buf = bytearray(p.read_bytes())
    hdr = buf.index(b"#!END-HEADER") + len(b"#!END-HEADER\r\n")
    buf[hdr + 4 : hdr + 8] = (0).to_bytes(4, "little")  # eventSize = 0
    p.write_bytes(bytes(buf))
    with pytest.raises(DataFormatError, match=r"g\.aedat: garbled packet header"):
        read_aedat(p)
    q = tmp_path / "m.aedat"
    q.write_bytes(b"RIFF....not an aedat")
    with pytest.raises(DataFormatError, match=r"m\.aedat: not an AEDAT file"):
        read_aedat(q)
    r = tmp_path / "v.aedat"
    r.write_bytes(b"#!AER-DAT9.0\r\n")
    with pytest.raises(DataFormatError, match="version '9.0' is not supported"):
        read_aedat(r)


# ---------------------------------------------------------------- AEDAT 2.0


def test_aedat2_alex_exact(real):
    p = real / "aedat2_dvs128" / "alex_walking_again.aedat"
    ev, info = read_aedat(p)  # sniffed as 2.0
    assert info.version == "2.0"
    assert len(ev) == 19_182
    assert round((int(ev["t"][-1]) - int(ev["t"][0])) / 1e6, 3) == 6.887
    assert (int(ev["t"][0]), int(ev["t"][-1])) == (41_306_606, 48_193_156)
    assert int(ev["p"].sum()) == 7_102 and len(info.header) == 84
    assert (info.width, info.height) == (128, 128)
    # orientation: raw jAER address -> 3.1 (top-left origin, x as the sensor reads it)
    buf = p.read_bytes()
    raw = np.frombuffer(buf[len(buf) - 8 * 19_182 :], ">u4")[0::2]
    assert np.array_equal(ev["x"], 127 - ((raw >> 1) & 0x7F))
    assert np.array_equal(ev["y"], 127 - ((raw >> 8) & 0x7F))
    assert np.array_equal(ev["p"], 1 - (raw & 1))


def test_aedat2_rejects_31(tmp_path):
    with pytest.raises(DataFormatError, match="not an AEDAT 2.0 file"):
        read_aedat2(DATA / "aedat31_thirdparty" / "aedat1_for_testing.aedat")


# ---------------------------------------------------------------- DVS-Gesture


def test_dvs_labels_real_file(real):
    rows = dg.read_labels(real / "dvsgesture_labels" / "user01_natural_labels.csv")
    assert rows.shape == (12, 3)
    assert rows[:, 0].tolist() == [1, 2, 3, 5, 4, 6, 7, 8, 8, 9, 10, 11]  # class 8 twice: two samples
    assert rows[0].tolist() == [1, 53_036_986, 59_508_469] and rows[-1].tolist() == [11, 171_367_247, 177_991_967]
    assert len(dg.CLASSES) == 11 and dg.CLASSES[7] == "arm_roll"


def test_dvs_overlapping_rows_sliced_independently():
    ev = _events(2000, t_max=100_000)
    rows = np.array([[1, 10_000, 60_000], [2, 40_000, 90_000], [1, 10_000, 60_000]])
    segs = dg.slice_rows(ev, rows, "f")
    t = ev["t"]
    for (c, seg, s, e), row in zip(segs, rows, strict=True):
        assert c == row[0] and len(seg) == np.count_nonzero((t >= s) & (t < e))
        assert seg["t"].min() >= 0 and seg["t"].max() < e - s
    assert np.array_equal(segs[0][1], segs[2][1])


def test_dvs_row_outside_recording():
    ev = _events(100, t_max=1_000_000)
    with pytest.raises(DataFormatError, match=r"u\.aedat: label row 2 .* outside the recording"):
        dg.slice_rows(ev, np.array([[1, 10_000, 50_000], [3, 5_000_000, 6_000_000]]), "u.aedat")


def test_dvs_bad_label_files(tmp_path):
    p = tmp_path / "x_labels.csv"
    p.write_text("klass,a,b\n1,2,3\n")
    with pytest.raises(DataFormatError, match="labels header"):
        dg.read_labels(p)
    p.write_text("class,startTime_usec,endTime_usec\n12,0,10\n")
    with pytest.raises(DataFormatError, match=r"line 2: class 12 outside 1\.\.11"):
        dg.read_labels(p)
    p.write_text("class,startTime_usec,endTime_usec\n1,zero,10\n")
    with pytest.raises(DataFormatError, match="line 2: expected 3 integers"):
        dg.read_labels(p)


@pytest.mark.parametrize("row", ["1,inf,10", "1,0,-inf", "1,0,1e30"])
def test_dvs_label_values_beyond_integers(tmp_path, row):
    p = tmp_path / "x_labels.csv"
    p.write_text(f"class,startTime_usec,endTime_usec\n{row}\n")
    with pytest.raises(DataFormatError, match=r"x_labels\.csv: line 2: "):
        dg.read_labels(p)


def test_dvs_release_layout_and_official_split(tmp_path):
    root = tmp_path / "DvsGesture"
    root.mkdir()
    for name in ("user01_natural", "user23_lab", "user24_led", "user29_fluorescent_led"):
        (root / f"{name}.aedat").write_bytes(b"")
    (root / "notes.aedat").write_bytes(b"")
    trials = dg.find_trials(tmp_path)
    assert [(t.user, t.light) for t in trials] == [(1, "natural"), (23, "lab"), (24, "led"),
                                                   (29, "fluorescent_led")]
    split = dg.official_split(tmp_path, trials)
    assert [t.user for t in split["train"]] == [1, 23] and [t.user for t in split["test"]] == [24, 29]
    (root / "trials_to_train.txt").write_text("user24_led.aedat\n")
    (root / "trials_to_test.txt").write_text("user01_natural.aedat\n")
    split = dg.official_split(tmp_path, trials)
    assert [t.user for t in split["train"]] == [24] and [t.user for t in split["test"]] == [1]


# ---------------------------------------------------------------- UTD


@pytest.mark.parametrize("name, frames", [("a1_s1_t1", 48), ("a20_s4_t3", 41), ("a8_s1_t3", 67)])
def test_utd_real_files(real, name, frames):
    vol = read_depth_mat(real / "utd_mhad" / f"{name}_depth.mat")
    assert vol.shape == (frames, 240, 320) and vol.dtype == np.uint16
    assert 0 < vol.max() < 8000 and vol.min() == 0  # millimetres, background zeroed
    import scipy.io

    raw = scipy.io.loadmat(real / "utd_mhad" / f"{name}_depth.mat")["d_depth"]
    assert raw.shape == (240, 320, frames)  # as stored: (H, W, F)
    assert np.array_equal(vol[3], raw[:, :, 3])


def test_utd_parse_name():
    assert parse_name("a20_s4_t3_depth.mat") == (20, 4, 3)
    assert parse_name("a1_s6_t5_depth_K2.mat") == (1, 6, 5)
    with pytest.raises(DataFormatError, match="does not match"):
        parse_name("swipe_s4_t3_depth.mat")


def test_utd_v73_hdf5_transposed(tmp_path):
    vol = np.random.default_rng(1).integers(0, 4000, (5, 424, 512)).astype(np.uint16)
    p = write_utd_mat(tmp_path / "a1_s1_t1_depth_K2.mat", vol, "depth_K2", version="v7.3")
    import h5py

    with h5py.File(p) as f:
        assert f["depth_K2"].shape == (5, 512, 424)  # MATLAB's transposed storage
    assert np.array_equal(read_depth_mat(p), vol)


def test_utd_missing_variable_and_garbage(tmp_path):
    import scipy.io

    p = tmp_path / "a1_s1_t1_depth.mat"
    scipy.io.savemat(p, {"d_skel": np.zeros((20, 3, 4))})
    with pytest.raises(DataFormatError, match=r"a1_s1_t1_depth\.mat: no variable d_depth or depth_K2 .*d_skel"):
        read_depth_mat(p)
    q = tmp_path / "a2_s1_t1_depth.mat"
    q.write_bytes(b"MATLAB 5.0 MAT-file" + b"\0" * 300)
    with pytest.raises(DataFormatError, match=r"a2_s1_t1_depth\.mat: corrupt MAT v5"):
        read_depth_mat(q)
    r = tmp_path / "a3_s1_t1_depth.mat"
    r.write_bytes(b"hello")
    with pytest.raises(DataFormatError, match="not a MATLAB MAT-file"):
        read_depth_mat(r)


def _mat73(path, build):
    """A MAT v7.3 file: HDF5 with MATLAB's 512-byte preamble, its content made by ``build(h5file)``."""
    import h5py

    with h5py.File(path, "w", userblock_size=512) as f:
        build(f)
    with open(path, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file".ljust(116, b" ") + bytes(8) + b"\x00\x02IM")
    return path


def _outside(tmp_path, how):
    """An HDF5 builder whose d_depth reads data from outside the file (``secret.bin``, ``other.h5``)."""
    import h5py

    secret = tmp_path / "secret.bin"
    secret.write_bytes(b"not yours" * 100)
    with h5py.File(tmp_path / "other.h5", "w") as o:
        o["d_depth"] = np.ones((2, 3, 4), np.uint16)

    def build(f):
        if how == "external storage":
            f.create_dataset("d_depth", shape=(1, 2, 100), dtype="<u2", external=[(str(secret), 0, 400)])
        elif how == "external link":
            f["d_depth"] = h5py.ExternalLink(str(tmp_path / "other.h5"), "/d_depth")
        elif how == "soft link":
            f["x"] = np.ones((2, 3, 4), np.uint16)
            f["d_depth"] = h5py.SoftLink("/x")
        else:
            layout = h5py.VirtualLayout((2, 3, 4), np.uint16)
            layout[:] = h5py.VirtualSource(str(tmp_path / "other.h5"), "d_depth", (2, 3, 4))
            f.create_virtual_dataset("d_depth", layout)

    return build


OUTSIDE = {"external storage": r"/d_depth keeps its data in another file \('.*secret\.bin'\)",
           "external link": r"d_depth is a link into another file \('.*other\.h5'\)",
           "soft link": r"d_depth is a soft link \(to '/x'\)",
           "virtual dataset": r"/d_depth is a virtual dataset"}


@pytest.mark.parametrize("how", list(OUTSIDE), ids=lambda h: h.replace(" ", "-"))
def test_utd_v73_depth_from_outside_the_file_is_refused(tmp_path, how):
    """HDF5 reads what such a dataset names (another recording, /etc/passwd, /dev/zero, a FIFO
    that blocks forever): refused before it is followed."""
    p = _mat73(tmp_path / "a1_s1_t1_depth.mat", _outside(tmp_path, how))
    with pytest.raises(DataFormatError, match=rf"a1_s1_t1_depth\.mat: {OUTSIDE[how]}"):
        read_depth_mat(p)


@pytest.mark.parametrize("how", list(OUTSIDE), ids=lambda h: h.replace(" ", "-"))
def test_hdf5_check_file_refuses_data_from_outside_the_file(tmp_path, how):
    """The same for the NIR and netx readers, which check a whole file before reading it."""
    from snnstudy.hdf5 import check_file

    p = _mat73(tmp_path / "g.h5", _outside(tmp_path, how))
    with pytest.raises(ValueError, match=rf"g\.h5: {OUTSIDE[how]}"):
        check_file(p, 2**30)


def _v73_refs(f):
    f["x"] = np.ones((2, 2), np.uint16)
    f.create_dataset("d_depth", data=np.array([f["x"].ref], dtype=object), dtype=__import__("h5py").ref_dtype)


@pytest.mark.parametrize("version, value, match", [
    ("v7.3", lambda f: f.create_group("d_depth").create_dataset("x", data=[1]), r"/d_depth is an HDF5 group"),
    ("v7.3", _v73_refs, r"/d_depth holds HDF5 object references, which are not followed"),
    ("v5", np.array([[np.zeros((2, 2)), np.ones((3, 3))]], dtype=object), r"d_depth is a MATLAB cell array"),
    ("v5", {"frames": np.zeros((2, 2, 2))}, r"d_depth is a MATLAB struct array"),
    ("v5", "depth", r"d_depth is a MATLAB char array"),
], ids=["v73-struct", "v73-cell", "v5-cell", "v5-struct", "v5-char"])
def test_utd_depth_variable_that_is_no_numeric_array(tmp_path, version, value, match):
    """A MATLAB struct, cell or string under the depth variable's name: one line naming the file
    (was an AttributeError or a bare 'setting an array element with a sequence.')."""
    import scipy.io

    p = tmp_path / "a1_s1_t1_depth.mat"
    if version == "v5":
        scipy.io.savemat(p, {"d_depth": value})
    else:
        _mat73(p, value)
    with pytest.raises(DataFormatError, match=rf"a1_s1_t1_depth\.mat: {match}"):
        read_depth_mat(p)


def _strings_naming_one(path, count, length):
    """An HDF5 file whose ``s`` holds ``count`` variable-length strings, each descriptor naming the
    first element's stored string of ``length`` bytes (as a crafted file may; h5py writes one each)."""
    import h5py

    with h5py.File(path, "w") as f:
        f.create_dataset("s", data=np.array(["a" * length] + [""] * (count - 1), dtype=object),
                         dtype=h5py.string_dtype())
        offset, record = f["s"].id.get_offset(), f["s"].id.get_storage_size() // count
    b = bytearray(path.read_bytes())
    first = b[offset:offset + record]
    b[offset:offset + count * record] = first * count
    path.write_bytes(bytes(b))
    return path


def _hdf5_with(path, build):
    import h5py

    with h5py.File(path, "w") as f:
        build(f, h5py)
    return path


@pytest.mark.parametrize("build, match", [
    (lambda f, h5py: f.create_dataset("v", shape=(2,), dtype=h5py.vlen_dtype(np.int64)),
     r"/v holds variable-length data"),
    (lambda f, h5py: f.create_dataset("r", data=np.array([f.create_group("g").ref], dtype=object),
                                      dtype=h5py.ref_dtype), r"/r holds HDF5 object references"),
    (lambda f, h5py: f.create_dataset("r", data=np.array([f.create_dataset("x", data=np.arange(4)).regionref[1:]],
                                                         dtype=object),
                                      dtype=h5py.regionref_dtype), r"/r holds HDF5 object references"),
    (lambda f, h5py: f.create_dataset("o", data=np.void(b"\x01\x02\x03")), r"/o holds \|V3 data \(opaque"),
    (lambda f, h5py: f.create_dataset("c", shape=(2,), dtype=[("a", "<f4"), ("b", h5py.string_dtype())]),
     r"/c holds variable-length data"),
], ids=["vlen-int", "object-ref", "region-ref", "opaque", "compound-with-vlen"])
def test_hdf5_data_that_is_no_plain_values_is_refused(tmp_path, build, match):
    """References, opaque blobs and variable-length data other than strings: no NIR, netx or MAT
    file read here has them, and HDF5 allocates what a variable-length element claims."""
    from snnstudy.hdf5 import check_file

    p = _hdf5_with(tmp_path / "g.h5", build)
    with pytest.raises(ValueError, match=rf"^{p}: {match}"):
        check_file(p, 2**30)


def test_hdf5_strings_are_bounded_by_what_their_descriptors_claim(tmp_path):
    """Variable-length strings (NIR node types, edges) are read, but a few KB of descriptors may all
    name one large stored string: what they claim is summed from the file before HDF5 reads them."""
    import h5py

    from snnstudy.hdf5 import check_file

    p = _strings_naming_one(tmp_path / "g.h5", 400, 100_000)
    with h5py.File(p) as f:  # the crafted file reads: 400 copies of the one string (40 MB from 100 KB)
        assert [len(s) for s in f["s"][:3]] == [100_000] * 3
    with pytest.raises(ValueError, match=rf"^{p}: /s's 400 strings claim 38\.1 MiB, more than the file's "
                                         rf"{p.stat().st_size} bytes"):
        check_file(p, 2**30)

    q = _strings_naming_one(tmp_path / "one.h5", 1, 10)
    b = bytearray(q.read_bytes())
    with h5py.File(q) as f:
        offset = f["s"].id.get_offset()
    b[offset:offset + 4] = (2**31 - 1).to_bytes(4, "little")  # HDF5 allocated that before checking the heap
    q.write_bytes(bytes(b))
    with pytest.raises(ValueError, match=rf"^{q}: /s's 1 strings claim 2048\.0 MiB"):
        check_file(q, 2**30)

    fine = tmp_path / "fine.h5"
    with h5py.File(fine, "w") as f:
        f["edges"] = np.array([["a", "bb"], ["ccc", "d"]], dtype=object).astype(h5py.string_dtype())
        f.create_dataset("type", data="Conv2d", dtype=h5py.string_dtype())
        f["fixed"] = np.array([b"Dense"], "S10")
        f["long"] = np.array(["x" * 100_000, "y" * 100_000], dtype=object).astype(h5py.string_dtype())
    check_file(fine, 2**30)  # long strings too: each is stored in the file
    with pytest.raises(ValueError, match=rf"^{fine}: /long declares 0\.2 MiB \(2,\), more than the 0 MiB allowed"):
        check_file(fine, 150_000)  # what strings claim counts against the cap


def _v5_declaring(path, frames):
    """A MAT v5 d_depth whose header declares (480, 640, frames) uint16 but holds 8 values."""
    import scipy.io

    scipy.io.savemat(path, {"d_depth": np.ones((2, 2, 2), np.uint16)}, do_compression=False)
    b = bytearray(path.read_bytes())
    b[160:172] = np.array([480, 640, frames], "<i4").tobytes()  # the dims, after the matrix and flags tags
    path.write_bytes(bytes(b))
    return path


@pytest.mark.parametrize("what, match", [
    ("cell", r"d_depth is a MATLAB cell array"),
    ("declared", r"d_depth declares 4687\.5 MiB \(480, 640, 8000\), more than the 4096 MiB allowed"),
    ("complex", r"d_depth is a complex MATLAB single array, not a real depth array"),  # twice what it declares
    ("complex-zlib", r"d_depth is a complex MATLAB single array, not a real depth array"),
], ids=["cell", "declared", "complex", "complex-zlib"])
def test_utd_v5_depth_variable_checked_from_its_header_before_loading(tmp_path, monkeypatch, what, match):
    """loadmat allocates what a variable holds (zlib inflates a thousandfold, and a cell may hold many
    elements of up to 4 GiB each): the variable's header decides first, as the v7.3 cap does."""
    import scipy.io

    p = tmp_path / "a1_s1_t1_depth.mat"
    if what == "cell":
        scipy.io.savemat(p, {"d_depth": np.array([[np.zeros((2, 2, 2), np.uint16)]], dtype=object)})
    elif what.startswith("complex"):
        depth = (np.ones((2, 2, 2)) * (1 + 2j)).astype(np.complex64)
        scipy.io.savemat(p, {"d_skel": np.zeros(3), "d_depth": depth}, do_compression=what == "complex-zlib")
    else:
        _v5_declaring(p, 8000)
    monkeypatch.setattr(scipy.io, "loadmat", lambda *a, **k: pytest.fail("loadmat ran on a refusable variable"))
    with pytest.raises(DataFormatError, match=rf"a1_s1_t1_depth\.mat: {match}"):
        read_depth_mat(p)


# ---------------------------------------------------------------- EVT3


def _ref_evt3(words):
    """Plain-Python EVT3 state machine (spec order), the reference for the vectorised one."""
    y = None
    base = pol = 0
    high = low = None
    epoch = 0
    cd, trig = [], []
    for w in words:
        typ, pay = w >> 12, w & 0xFFF
        if typ == 0x8:
            if high is not None and pay < high:
                epoch += 1
            high, low = pay, 0
        elif typ == 0x6:
            low = pay
        elif typ == 0x0:
            y = pay & 0x7FF
        elif typ == 0x3:
            base, pol = pay & 0x7FF, pay >> 11
        elif typ in (0x2, 0x4, 0x5):
            t = None if high is None else (epoch << 24) + (high << 12) + low
            if typ == 0x2:
                if t is not None and y is not None:
                    cd.append((pay & 0x7FF, y, t, pay >> 11))
            else:
                nb = 12 if typ == 0x4 else 8
                if t is not None and y is not None:
                    cd += [(base + i, y, t, pol) for i in range(nb) if pay >> i & 1]
                base += nb
        elif typ == 0xA and high is not None:
            trig.append(((epoch << 24) + (high << 12) + low, pay & 1, pay >> 8))
    return cd, trig


def _random_evt3(n, seed):
    rng = np.random.default_rng(seed)
    kinds = rng.choice([0x0, 0x2, 0x3, 0x4, 0x5, 0x6, 0x8, 0xA, 0xE], n, p=[.15, .3, .08, .1, .07, .12, .1, .04, .04])
    pay = rng.integers(0, 0x1000, n)
    # TIME_HIGH mostly increasing, with one wrap back
    highs = np.cumsum(kinds == 0x8) * 37 % 4096
    pay = np.where(kinds == 0x8, highs, pay)
    pay = np.where(kinds == 0x3, pay & 0x8FF, pay)  # base x small enough for 640 wide
    return ((kinds << 12) | pay).astype("<u2")


@pytest.mark.parametrize("seed", [0, 1])
def test_evt3_matches_reference_and_is_stateful(seed, native):
    words = _random_evt3(30_000, seed)
    cd_ref, trig_ref = _ref_evt3(words.tolist())
    dec = Evt3Decoder(native=native)
    dec.CHUNK = 997  # force many internal chunks too
    parts = [dec.decode(words[a:b].tobytes()) for a, b in ((0, 1), (1, 5000), (5000, 5001), (5001, 30_000))]
    cd = np.concatenate([p[0] for p in parts])
    trig = np.concatenate([p[1] for p in parts])
    assert [tuple(e) for e in cd.tolist()] == cd_ref
    assert [tuple(e) for e in trig.tolist()] == trig_ref
    assert len(cd_ref) > 10_000 and len(trig_ref) > 100


def test_evt3_encode_roundtrip(native):
    ev = _events(5000, 640, 480, t_max=40_000_000)  # > 2**24 us: clock rollovers
    trig = np.zeros(3, [("t", "<i8"), ("p", "u1"), ("id", "u1")])
    trig["t"], trig["p"], trig["id"] = [5, 20_000_000, 39_000_000], [1, 0, 1], [0, 2, 0]
    cd, tr = Evt3Decoder(native=native).decode(encode_evt3(ev, trig))
    assert np.array_equal(cd, ev)
    assert np.array_equal(tr["t"], trig["t"]) and np.array_equal(tr["id"], trig["id"])


@needs_bag
def test_evt3_real_bag_counts(native, monkeypatch):
    import snnstudy.data.readers.rosbag as rb

    monkeypatch.setattr(rb, "Evt3Decoder", lambda: Evt3Decoder(native=native))
    """event_camera_py's own tests assert these numbers for this bag."""
    bag = read_bag(BAG)
    assert bag.format == "rosbag1" and bag.event_topic == "/event_camera/events"
    assert bag.topics == {"/event_camera/events": "event_camera_msgs/msg/EventPacket"}
    assert (bag.width, bag.height) == (640, 480)
    ev, tr = bag.events, bag.triggers
    assert np.count_nonzero(ev["p"] == 0) == 218_291
    assert np.count_nonzero(ev["p"] == 1) == 125_183
    assert np.count_nonzero(tr["p"] == 0) == 2_078 and np.count_nonzero(tr["p"] == 1) == 2_079
    # sensor-time sum over CD + trigger events, message by message
    from rosbags.highlevel import AnyReader

    dec, total = Evt3Decoder(native=native), 0
    with AnyReader([BAG]) as r:
        for c, _, raw in r.messages():
            cd, trig = dec.decode(r.deserialize(raw, c.msgtype).events)
            total += int(cd["t"].sum()) + int(trig["t"].sum())
    assert total == 2_885_601_049_874
    assert 2.0e6 < bag.duration_us < 2.2e6 and ev["t"].min() >= 0


@needs_bag
def test_bag_without_expected_topic():
    with pytest.raises(DataFormatError, match=r"test_events_1\.bag: no depth topic found .*event_camera"):
        read_bag(BAG, need=("event", "depth"))
    with pytest.raises(DataFormatError, match=r"depth topic '/camera/depth' not in bag"):
        read_bag(BAG, depth_topic="/camera/depth")


def test_bag_truncated_or_wrong_magic(tmp_path):
    p = tmp_path / "bad.bag"
    p.write_bytes(b"#ROSBAG V2.0\n" + b"\x01" * 40)
    with pytest.raises(DataFormatError, match=r"bad\.bag: cannot open bag"):
        read_bag(p)
    q = tmp_path / "q.bag"
    q.write_bytes(b"#ROSBAG V1.2\n")
    with pytest.raises(DataFormatError, match=r"q\.bag: not a ROS1 bag"):
        read_bag(q)


class _Img:
    def __init__(self, arr, enc, big=False, pad=0):
        self.height, self.width = arr.shape
        self.encoding, self.is_bigendian = enc, big
        rowb = arr.astype(arr.dtype.newbyteorder(">" if big else "<")).tobytes()
        item = arr.dtype.itemsize
        rows = [rowb[i * self.width * item : (i + 1) * self.width * item] + b"\0" * pad for i in range(self.height)]
        self.step = self.width * item + pad
        self.data = np.frombuffer(b"".join(rows), np.uint8)


def test_depth_image_encodings():
    mm = np.array([[0, 1000], [2500, 65535]], np.uint16)
    assert np.array_equal(_image_mm("x", _Img(mm, "16UC1", pad=6)), mm)
    assert np.array_equal(_image_mm("x", _Img(mm, "16UC1", big=True)), mm)
    m = np.array([[np.nan, 1.0], [2.5, 0.0004]], np.float32)
    assert np.array_equal(_image_mm("x", _Img(m, "32FC1")), [[0, 1000], [2500, 0]])
    with pytest.raises(DataFormatError, match="encoding 'rgb8' not supported"):
        _image_mm("cam.bag", _Img(mm, "rgb8"))


def test_sniff(tmp_path):
    assert sniff(DATA / "aedat2_dvs128" / "alex_walking_again.aedat") == "aedat2.0"
    assert sniff(DATA / "aedat31_thirdparty" / "aedat2_led.aedat") == "aedat3.1"
    assert sniff(DATA / "utd_mhad" / "a1_s1_t1_depth.mat") == "mat_v5"
    (tmp_path / "z").write_bytes(b"\x00garbage")
    with pytest.raises(DataFormatError, match="unknown format"):
        sniff(tmp_path / "z")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_aedat(DATA / "aedat31_thirdparty" / "aedat2_led.aedat")  # no spurious warnings


def test_evt3_compact_stream_with_vectors_roundtrip(native):
    """A sensor-like stream (time / row words on change, VECT_BASE_X + VECT_12 runs) decodes
    to the same events, in one buffer or split anywhere (state carried across buffers)."""
    rng = np.random.default_rng(3)
    n = 20_000
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, 1000, n)) * 20_000 + 7  # shared times, past 2**24 us
    ev["y"], ev["p"] = rng.integers(0, 4, n), rng.integers(0, 2, n)  # few rows: vectors form
    ev["x"] = rng.integers(0, 96, n) + 500
    ev = np.unique(np.sort(ev, order=["t", "y", "p", "x"]))
    ev = np.sort(ev, order=["t", "y", "p", "x"])
    buf = encode_evt3(ev, compact=True)
    typ = np.frombuffer(buf, "<u2") >> 12
    assert np.count_nonzero(typ == 0x4) > 100 and len(buf) / 2 < 2 * len(ev)
    cd, _, idx = Evt3Decoder(native=native).decode(buf, with_index=True)
    assert np.array_equal(cd, ev)
    assert np.all(np.diff(idx) >= 0) and idx[-1] < len(buf) // 2
    assert set(typ[idx].tolist()) <= {0x2, 0x4}  # each event points at its ADDR_X / VECT_12 word
    dec = Evt3Decoder(native=native)
    cuts = [0, 3, 1001, 1002, 7777, len(buf) // 2]
    parts = [dec.decode(buf[2 * a : 2 * b]) for a, b in zip(cuts, cuts[1:], strict=False)]
    assert np.array_equal(np.concatenate([p[0] for p in parts]), ev)
    assert [tuple(e) for e in cd.tolist()] == _ref_evt3(np.frombuffer(buf, "<u2").tolist())[0]
    with pytest.raises(ValueError, match="no triggers"):
        encode_evt3(ev, np.zeros(1, [("t", "<i8"), ("p", "u1"), ("id", "u1")]), compact=True)


def test_bag_damaged_inside(tmp_path):
    from snnstudy.data.writers import write_rosbag

    ev = _events(5000)
    p = write_rosbag(tmp_path / "a.bag", 1, ev, (128, 128), np.zeros((10, 4, 4), np.uint16), np.arange(10) * 33_333)
    b = p.read_bytes()
    (tmp_path / "half.bag").write_bytes(b[: len(b) // 2])
    with pytest.raises(DataFormatError, match=r"half\.bag: cannot (open bag|read messages)"):
        read_bag(tmp_path / "half.bag")


def test_copies_equal_shared():
    """tests/data holds unmodified copies of ../shared/data (see PROVENANCE.md)."""
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} not available")
    for sub in ("aedat2_dvs128", "aedat31_thirdparty", "dvsgesture_labels", "utd_mhad"):
        for p in (SHARED / sub).iterdir():
            assert (DATA / sub / p.name).read_bytes() == p.read_bytes(), p


# ---------------------------------------------------------------- integrity (corrupt data is caught)


def test_aedat2_header_then_random_bytes_fails_naming_the_file(tmp_path):
    p = tmp_path / "noise.aedat"
    p.write_bytes(b"#!AER-DAT2.0\r\n# This is a raw AE data file\r\n"
                  + np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(DataFormatError, match=r"noise\.aedat: corrupt data at byte 44: address 0x[0-9a-f]{8} has "
                                              r"bits above the DVS128 layout"):
        read_aedat(p)


def test_aedat2_roundtrip_special_events_and_wrap(tmp_path):
    from snnstudy.data.writers import write_aedat2

    ev = _events(2000, t_max=3 * 2**32)  # jAER's 32-bit clock wraps twice
    p = write_aedat2(tmp_path / "w.aedat", ev, special_t=ev["t"][[5, 1500]])
    got, info = read_aedat2(p)
    assert np.array_equal(got, ev)
    assert np.array_equal(info.triggers["t"], ev["t"][[5, 1500]]) and set(info.triggers["p"]) == {1}


def test_aedat2_time_steps_back(tmp_path):
    from snnstudy.data.writers import write_aedat2

    ev = _events(100, t_max=10_000_000)
    ev["t"][50:] += 20_000
    ev["t"][50] = ev["t"][49] - 5_000  # 5 ms back: within the tolerance
    assert len(read_aedat2(write_aedat2(tmp_path / "ok.aedat", ev))[0]) == 100
    ev["t"][50] = ev["t"][49] - 50_000  # 50 ms back: corrupt
    p = write_aedat2(tmp_path / "back.aedat", ev)
    hdr = len(p.read_bytes()) - 8 * 100
    with pytest.raises(DataFormatError, match=rf"back\.aedat: corrupt data at byte {hdr + 8 * 50}: time steps back"):
        read_aedat2(p)
    assert len(read_aedat2(p, max_backstep_us=100_000)[0]) == 100


def test_aedat31_overwritten_events_are_caught_at_their_offset(tmp_path):
    ev = _events(20_000)
    p = write_aedat31(tmp_path / "o.aedat", ev, packet_events=4096)  # #Source DVS128: 128x128
    buf = bytearray(p.read_bytes())
    where = len(buf) // 2
    buf[where : where + 2000] = np.random.default_rng(2).integers(0, 256, 2000, dtype=np.uint8).tobytes()
    p.write_bytes(bytes(buf))
    with pytest.raises(DataFormatError, match=r"o\.aedat: (corrupt data at byte \d+|garbled packet header)") as exc:
        read_aedat31(p)
    if "corrupt data" in str(exc.value):
        at = int(str(exc.value).split("at byte ")[1].split(":")[0])
        assert where - 8 < at < where + 2000


def test_aedat31_time_steps_back_and_negative_times(tmp_path):
    ev = _events(5000, t_max=5_000_000)
    buf = bytearray(write_aedat31(tmp_path / "t.aedat", ev).read_bytes())
    first = buf.index(b"#!END-HEADER") + len(b"#!END-HEADER\r\n") + 28  # first event of the first packet
    at = first + 8 * 3000 + 4
    struct_ts = int.from_bytes(buf[at - 8 : at - 4], "little") - 200_000  # 0.2 s before the event before
    buf[at : at + 4] = max(struct_ts, 0).to_bytes(4, "little")
    (tmp_path / "b.aedat").write_bytes(bytes(buf))
    with pytest.raises(DataFormatError, match=rf"b\.aedat: corrupt data at byte {at - 4}: time steps back"):
        read_aedat31(tmp_path / "b.aedat")
    buf[at : at + 4] = (-5).to_bytes(4, "little", signed=True)
    (tmp_path / "n.aedat").write_bytes(bytes(buf))
    with pytest.raises(DataFormatError, match=r"n\.aedat: corrupt data at byte \d+: negative timestamp"):
        read_aedat31(tmp_path / "n.aedat")


def test_aedat31_negative_time_from_the_packet_overflow(tmp_path):
    """eventTSOverflow = -1 in a packet header puts its events 2^31 us before zero, though each
    event's own 31-bit ts field is positive: the check is on the times the reader returns."""
    buf = bytearray(write_aedat31(tmp_path / "t.aedat", _events(100, t_max=10_000)).read_bytes())
    first = buf.index(b"#!END-HEADER") + len(b"#!END-HEADER\r\n")  # the first packet header
    buf[first + 12 : first + 16] = (-1).to_bytes(4, "little", signed=True)  # its eventTSOverflow
    (tmp_path / "o.aedat").write_bytes(bytes(buf))
    with pytest.raises(DataFormatError, match=r"o\.aedat: corrupt data at byte \d+: negative timestamp -2147\d+ us"):
        read_aedat31(tmp_path / "o.aedat")


def _overwrite(src, dst, where, n, seed):
    buf = bytearray(Path(src).read_bytes())
    buf[where : where + n] = np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()
    Path(dst).write_bytes(bytes(buf))
    return Path(dst)


@needs_bag
@pytest.mark.parametrize("frac, seed", [(0.5, 0), (0.33, 1), (0.66, 2), (0.8, 3)])
def test_real_bag_with_bytes_overwritten_in_the_middle_fails(tmp_path, frac, seed):
    """2000 bytes overwritten in the real EVT3 bag: once 343,820 events over 572 s were read."""
    size = BAG.stat().st_size
    p = _overwrite(BAG, tmp_path / "hit.bag", int(size * frac), 2000, seed)
    with pytest.raises(DataFormatError, match=r"hit\.bag: (corrupt data in message \d+ of /event_camera/events"
                                              r"|cannot read messages)"):
        read_bag(p)


@needs_bag
def test_real_bag_message_times_check_alone(tmp_path, monkeypatch):
    """Without the sensor-size check, the message-time check still catches the overwrite."""
    import snnstudy.data.readers.rosbag as rb

    check = rb._check_messages

    def times_only(path, out, *a):
        w, h = out.width, out.height
        out.width = out.height = 0
        try:
            check(path, out, *a)
        finally:
            out.width, out.height = w, h

    monkeypatch.setattr(rb, "_check_messages", times_only)
    p = _overwrite(BAG, tmp_path / "hit.bag", BAG.stat().st_size // 2, 2000, 0)
    with pytest.raises(DataFormatError, match=r"hit\.bag: corrupt data in message \d+ of /event_camera/events "
                                              r"\(bag time \d+ ns\): event time \d+ ns lies [\d.]+ s after"):
        read_bag(p)
    assert len(read_bag(BAG).events) == 343_474  # the intact bag passes both checks


@pytest.mark.parametrize("version", [1, 2])
def test_bag_overwritten_event_array_is_caught(tmp_path, version):
    from snnstudy.data.writers import write_rosbag

    ev = _events(60_000, t_max=3_000_000)
    p = write_rosbag(tmp_path / ("a.bag" if version == 1 else "a"), version, ev, (128, 128))
    store = p if version == 1 else next(p.glob("*.db3"))
    _overwrite(store, store, store.stat().st_size // 2, 200, 4)  # inside one message's events
    with pytest.raises(DataFormatError, match=r"a(\.bag)?: corrupt data in message \d+ of /prophesee/camera/"
                                              r"cd_events_buffer \(bag time \d+ ns\): event at x=\d+, y=\d+ is outside"):
        read_bag(p)


def test_bag_header_stamp_far_from_its_bag_time(tmp_path):
    from rosbags.rosbag1 import Writer

    from snnstudy.data.readers.rosbag import event_array_bytes, typestore_with_event_msgs

    ts, t0 = typestore_with_event_msgs(False), 1_700_000_000_000_000_000
    ev = _events(200, t_max=100_000)
    with Writer(tmp_path / "s.bag") as w:
        c = w.add_connection("/cam/events", "dvs_msgs/msg/EventArray", typestore=ts)
        for k in range(10):
            part = ev[20 * k : 20 * (k + 1)]
            ns = t0 + part["t"] * 1000
            stamp = int(ns[-1]) + (5_000_000_000 if k == 6 else 0)  # message 6 claims 5 s later
            w.write(c, int(ns[-1]) + 1000, event_array_bytes(part, ns, stamp, 128, 128, cdr=False, seq=k))
    with pytest.raises(DataFormatError, match=r"s\.bag: corrupt data in message 6 of /cam/events .*header stamp "
                                              r"\d+ ns is \+5\.000 s away from its bag time"):
        read_bag(tmp_path / "s.bag")
    assert len(read_bag(tmp_path / "s.bag", time_tolerance_us=None).events) == 200  # checks off
    assert len(read_bag(tmp_path / "s.bag", time_tolerance_us=6_000_000).events) == 200
