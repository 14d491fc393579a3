"""Shared fixtures: a tiny synthetic dataset config, isolated caches and MLflow stores."""

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

# Tiny but complete: 3 subjects (one held out), 3 classes, short recordings.
TINY_DATA = [
    "data.n_subjects=3",
    "data.test_subjects=[2]",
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


def run_cli(args, cwd, env_extra=None, timeout=600):
    import subprocess

    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "snnstudy", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)
