"""Shared fixtures: a tiny synthetic dataset config, isolated caches and MLflow stores."""

import os
import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

# Tiny but complete: 3 subjects (one for validation, one held out), 3 classes, short recordings.
TINY_DATA = [
    "data.n_subjects=3",
    "data.test_subjects=[2]",
    "data.val_subjects=[1]",
    "data.trials=2",
    "data.classes=[right_hand_wave,hand_clapping,push]",
    "data.duration_ms=300",
    "data.render_hz=200",
    "data.workers=1",
    "encoding.sample_ms=300",
    "encoding.dt_ms=10",
    "train.epochs=1",
    "train.latency_samples=2",
]


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A fresh working directory with its own dataset cache."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SNNSTUDY_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now (for a server a test starts)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_health(url: str, attempts: int = 120) -> bool:
    """Poll an MLflow server's ``/health`` until it answers 200 (about a minute at most)."""
    import time
    import urllib.request

    for _ in range(attempts):
        try:
            if urllib.request.urlopen(f"{url}/health", timeout=2).status == 200:
                return True
        except OSError:
            time.sleep(0.5)
    return False


def run_cli(args, cwd, env_extra=None, timeout=600):
    import subprocess

    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "snnstudy", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


# A small SCNN for the core's engines (event, streaming, netx): every layer kind, fast to run.
SMALL_TOPO = {"input_pool": 2, "conv1": {"channels": 4, "kernel": 3}, "pool1": 2,
              "conv2": {"channels": 6, "kernel": 3}, "pool2": 1, "dense": 16, "weight_scale": 8.0}


def trained_scnn(params, topo=None, in_shape=(2, 16, 16), seed=0):
    """A small SCNN whose norms hold nonzero running means (a few training-mode passes), in eval."""
    import torch

    from snnstudy.model import SCNN

    torch.manual_seed(seed)
    net = SCNN(in_shape, 5, SMALL_TOPO if topo is None else topo, params, dropout=0.1)
    net.train()
    with torch.no_grad():
        for _ in range(3):
            net((torch.rand(4, *in_shape, 30) < 0.15).to(torch.uint8))
    return net.eval()


def expect_one_line_error_after_edit(path, edit, load, message: str) -> None:
    """Edit the HDF5 file at ``path`` in place with ``edit(h5file)``, then check that ``load(path)``
    fails with one line that starts with the path and matches ``message`` (a regex)."""
    import re

    import h5py

    with h5py.File(path, "r+") as f:
        edit(f)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {message}") as info:
        load(path)
    assert "\n" not in str(info.value)


def replace_dataset(key: str, value):
    """An edit for ``expect_one_line_error_after_edit``: the HDF5 dataset ``key`` replaced by ``value``."""
    def edit(f):
        del f[key]
        f[key] = value
    return edit


def expect_missing_and_foreign_named(tmp_path, load, suffix: str, foreign: bytes, message: str) -> None:
    """``load`` of a missing file names it (FileNotFoundError), and of a file that is not HDF5
    fails with a ValueError matching ``message``."""
    with pytest.raises(FileNotFoundError, match=f"nope{re.escape(suffix)}"):
        load(tmp_path / f"nope{suffix}")
    bad = tmp_path / f"bad{suffix}"
    bad.write_bytes(foreign)
    with pytest.raises(ValueError, match=message):
        load(bad)
