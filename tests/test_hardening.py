"""What a user or an attacker trips over, met as they would meet it: one line, never a hang."""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from snnstudy.data import load_dataset
from snnstudy.data.sources import source_defaults

DATA = Path(__file__).parent / "data"


def _cli(args, cwd, timeout=120):
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def test_an_unknown_top_level_key_is_refused_like_a_nested_one(tmp_path):
    res = _cli(["snnstudy", "+foo_bar=1", "--cfg", "job"], tmp_path)
    assert res.returncode == 2 and res.stdout == ""
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("error: foo_bar=1: no such top-level key") and "'train'" in line


def test_a_space_of_only_invalid_values_stops_before_any_trial(tmp_path):
    start = time.monotonic()
    res = _cli(["snnstudy", "+sweep=depth_encoding", "~sweep.params", "+sweep.params={encoding.dt_ms: 'choice(0, -1)'}",
                f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"cache_dir={tmp_path}/cache"], tmp_path)
    assert res.returncode == 2, res.stderr[-2000:]
    assert res.stderr.strip().splitlines()[-1] == "error: sweep.params.encoding.dt_ms='0': must be > 0"
    assert not (tmp_path / "optuna.db").exists() and time.monotonic() - start < 60


def test_a_fifo_named_like_a_recording_is_skipped_and_named(tmp_path):
    root = tmp_path / "utd"
    root.mkdir()
    for f in ("a1_s1_t1_depth.mat", "a8_s1_t3_depth.mat"):
        shutil.copy(DATA / "utd_mhad" / f, root / f)
    os.mkfifo(root / "a2_s1_t1_depth.mat")
    cfg = {**source_defaults("utd_mhad"), "root": str(root), "test_subjects": [4], "val_subjects": []}
    start = time.monotonic()
    split = load_dataset(cfg, tmp_path / "cache", progress=False)
    assert time.monotonic() - start < 10
    assert len(split.train) == 2
    (line,) = split.skipped
    assert line.startswith(str(root / "a2_s1_t1_depth.mat")) and "not a regular file" in line
    res = _cli(["snnstudy.data", "inspect", str(root / "a2_s1_t1_depth.mat")], tmp_path, timeout=10)
    assert res.returncode == 2 and "not a regular file" in res.stderr


def test_inspect_into_a_closed_pipe_exits_quietly(tmp_path):
    shell = (f"{sys.executable} -m snnstudy.data inspect {DATA / 'aedat2_dvs128' / 'alex_walking_again.aedat'} | head -1;"
             " echo rc=${PIPESTATUS[0]}")
    res = subprocess.run(["bash", "-c", shell], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.stdout.splitlines() == ["{", "rc=0"] and "Traceback" not in res.stderr, res.stderr[-2000:]


def test_a_local_folder_named_snnstudy_is_named_as_the_cause(tmp_path):
    (tmp_path / "snnstudy").mkdir()
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}  # as if the folder were the working directory's
    for module in ("snnstudy", "snnstudy.data"):
        res = subprocess.run([sys.executable, "-m", module, "--help"], cwd=tmp_path, env=env, capture_output=True,
                             text=True, timeout=60)
        if res.returncode == 0:
            pytest.skip("this install is not hidden by a namespace folder (a regular site-packages install)")
        (line,) = res.stderr.strip().splitlines()
        assert line == f"error: {tmp_path / 'snnstudy'} hides the installed snnstudy package (Python imports that " \
                       "folder instead); run from another folder, or rename it"


def test_inspect_says_where_the_sensor_size_comes_from(tmp_path):
    """An AEDAT 3.1 file whose #Source names no known camera: the size is a lower bound from the
    events, and inspect says so; --sensor-size gives the real one (and is checked)."""
    import json

    from snnstudy.data.__main__ import inspect

    shared = Path(__file__).resolve().parents[2] / "shared" / "data" / "aedat31_thirdparty" / "aedat2_led.aedat"
    if not shared.exists():
        pytest.skip(f"{shared} is absent (the shared sample data)")
    out = inspect(shared)
    assert out["size_from"].startswith("events: the largest coordinate + 1, a lower bound")
    given = inspect(shared, sensor_size=(128, 128))
    assert (given["width"], given["height"]) == (128, 128) and given["size_from"].startswith("given")
    res = _cli(["snnstudy.data", "inspect", str(shared), "--sensor-size", "128,128"], tmp_path)
    assert res.returncode == 0 and json.loads(res.stdout)["height"] == 128
    res = _cli(["snnstudy.data", "inspect", str(shared), "--sensor-size", "16,16"], tmp_path)
    assert res.returncode == 2 and "exceed the sensor size 16x16" in res.stderr
    dvs128 = inspect(DATA / "aedat2_dvs128" / "alex_walking_again.aedat")
    assert dvs128["size_from"].startswith("DVS128") and (dvs128["width"], dvs128["height"]) == (128, 128)


def _declaring_mat(path: Path, frames: int) -> Path:
    """A 2 KB MAT v7.3 (HDF5) file declaring a (frames, 640, 480) uint16 depth video, never written."""
    import h5py

    with h5py.File(path, "w", userblock_size=512) as h:
        h.create_dataset("d_depth", shape=(frames, 640, 480), dtype="uint16", chunks=(1, 640, 480))
    with open(path, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file".ljust(116, b" ") + bytes(8) + b"\x00\x02IM")
    return path


@pytest.mark.parametrize("frames", [40000, 5000], ids=["22.9 GiB", "2.9 GiB"])
def test_a_mat_file_declaring_more_than_it_holds_is_skipped_before_any_allocation(tmp_path, frames):
    import resource

    root = tmp_path / "utd"
    root.mkdir()
    for f in ("a1_s1_t1_depth.mat", "a8_s1_t3_depth.mat"):
        shutil.copy(DATA / "utd_mhad" / f, root / f)
    bomb = _declaring_mat(root / "a2_s1_t1_depth.mat", frames)
    assert bomb.stat().st_size < 4096
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cfg = {**source_defaults("utd_mhad"), "root": str(root), "test_subjects": [4], "val_subjects": [],
           "on_error": "skip"}
    split = load_dataset(cfg, tmp_path / "cache", progress=False)
    assert len(split.train) == 2
    (line,) = split.skipped
    assert line.startswith(str(bomb)) and "declares" in line
    grown_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mib < 1024  # the declared 2.9-22.9 GiB were never allocated
    res = _cli(["snnstudy.data", "inspect", str(bomb)], tmp_path)
    assert res.returncode == 2 and "declares" in res.stderr and str(bomb) in res.stderr


def test_a_data_root_that_is_a_symlink_loop_is_named_as_one(tmp_path):
    loop = tmp_path / "loop"
    loop.symlink_to(tmp_path / "loop")
    cfg = {**source_defaults("utd_mhad"), "root": str(loop)}
    with pytest.raises(FileNotFoundError, match="is a symbolic link that leads nowhere"):
        load_dataset(cfg, tmp_path / "cache", progress=False)


def test_many_bad_files_are_counted_not_listed_line_by_line(tmp_path, caplog):
    import logging

    root = tmp_path / "utd"
    root.mkdir()
    shutil.copy(DATA / "utd_mhad" / "a1_s1_t1_depth.mat", root / "a1_s1_t1_depth.mat")
    for t in range(1, 5):
        for a in range(2, 12):
            (root / f"a{a}_s1_t{t}_depth.mat").write_bytes(b"not a mat file")
    cfg = {**source_defaults("utd_mhad"), "root": str(root), "test_subjects": [4], "val_subjects": []}
    with caplog.at_level(logging.WARNING):
        split = load_dataset(cfg, tmp_path / "cache", progress=False)
    assert len(split.skipped) == 40 and len(split.train) == 1
    lines = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len([m for m in lines if m.startswith("skipping ")]) == 5
    assert any("counted, not shown one by one" in m for m in lines) and len(lines) <= 8
