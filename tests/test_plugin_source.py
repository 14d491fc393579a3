"""Adding a dataset is one Source class plus one yaml: this module holds the class, and
tests/conf/data/toy_npz.yaml the config; nothing in the package is edited. It trains a smoke
run through snnstudy.job.run."""

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from mlflow.tracking import MlflowClient

from snnstudy import CONF_DIR
from snnstudy.data.sources import ReleaseConfig, Source, require_root
from snnstudy.data.types import EVENT_DTYPE, Recording, Sample

TEST_CONF = Path(__file__).parent / "conf"
NAME = re.compile(r"s(\d+)_(\w+?)_t(\d+)\.npy$")


@dataclass
class ToyConfig(ReleaseConfig):
    classes: list[str] = field(default_factory=list)
    sensor_size: list[int] = field(default_factory=lambda: [32, 32])
    test_subjects: list[int] = field(default_factory=list)


class ToyNpz(Source):
    """A folder of ``s<subject>_<class>_t<trial>.npy`` files, each one recording's events."""

    name = "toy_npz"
    modalities = ("event",)
    Config = ToyConfig

    def index(self, skips):
        root = require_root(self.cfg, self.name)
        samples = []
        for p in sorted(root.glob("*.npy")):
            m = NAME.match(p.name)
            subject = int(m[1])
            samples.append(Sample(p, m[2], subject, int(m[3]), "test" if subject in self.cfg.test_subjects else "train"))
        return samples, list(self.cfg.classes)

    def decode(self, path, samples):
        ev = np.load(path)
        return [Recording(0, samples[0].subject, samples[0].trial, int(ev["t"].max()) + 1, events=ev,
                          event_size=tuple(self.cfg.sensor_size))]


def _write_release(root: Path):
    """A bar sweeping left to right or right to left across a 32x32 sensor in 200 ms."""
    root.mkdir()
    rng = np.random.default_rng(0)
    for s in range(3):
        for c, name in enumerate(["left_to_right", "right_to_left"]):
            for t in range(2):
                n = 3000
                ev = np.zeros(n, EVENT_DTYPE)
                ev["t"] = np.sort(rng.integers(0, 200_000, n))
                x = (ev["t"] * 32 // 200_000).astype(np.int64)
                ev["x"] = x if c == 0 else 31 - x
                ev["y"], ev["p"] = rng.integers(0, 32, n), rng.integers(0, 2, n)
                np.save(root / f"s{s}_{name}_t{t}.npy", ev)


def test_a_dataset_from_a_test_module_trains_a_smoke_run(tmp_path):
    from snnstudy.job import run

    _write_release(tmp_path / "toy")
    overrides = [
        f"hydra.searchpath=[file://{TEST_CONF}]", "data=toy_npz", f"data.root={tmp_path / 'toy'}",
        "arm=event", "encoding.event.size=[32,32]", "encoding.sample_ms=200", "encoding.dt_ms=10",
        "topology.input_pool=1", "topology.dense=32", "train.epochs=1", "train.latency_samples=2",
        f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"tracking.artifact_root={tmp_path}/mlruns",
        f"cache_dir={tmp_path}/cache", "tracking.experiment=toy",
    ]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    res = run(cfg, output_dir=tmp_path / "out", progress=False)
    run_ = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(res["run_id"])
    assert run_.info.status == "FINISHED" and 0 <= res["test/accuracy"] <= 1
    assert run_.data.tags["snnstudy.data"] == "toy_npz" and run_.data.params["data.module"] == "test_plugin_source"
    assert len(list((tmp_path / "cache" / "decoded").glob("toy_npz-*.h5"))) == 1  # the one sample store


def test_the_toy_source_gets_the_shared_checks_and_split(tmp_path):
    from snnstudy.data import load_dataset
    from snnstudy.errors import ConfigError

    _write_release(tmp_path / "toy")
    cfg = {"name": "toy_npz", "module": "test_plugin_source", "root": str(tmp_path / "toy"),
           "classes": ["left_to_right", "right_to_left"], "test_subjects": [2], "val_subjects": [1]}
    split = load_dataset(cfg, tmp_path / "cache", progress=False)
    assert {r.subject for r in split.train} == {0} and {r.subject for r in split.val} == {1}
    assert {r.subject for r in split.test} == {2} and split.modalities == ("event",)
    with pytest.raises(ConfigError, match=r"data\.sensor_size=.*expected list\[int\]"):
        load_dataset({**cfg, "sensor_size": "wide"}, tmp_path / "cache")
    with pytest.raises(ConfigError, match=r"data\.val_subjects=\[2\]: subject 2 is a test subject"):
        load_dataset({**cfg, "val_subjects": [2]}, tmp_path / "cache")
    with pytest.raises(ConfigError, match=r"data\.module='no_such_module'"):
        load_dataset({**cfg, "name": "other", "module": "no_such_module"}, tmp_path / "cache")
