"""Data sources: each turns a ``data`` config into labelled recordings split by subject."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from .types import EVENT_DTYPE, Recording

__all__ = ["EVENT_DTYPE", "Recording", "Split", "load_dataset"]


@dataclass
class Split:
    train: list[Recording]
    test: list[Recording]
    classes: list[str]
    modalities: tuple[str, ...]  # which sensors the recordings carry: "event", "depth"
    skipped: list[str] = field(default_factory=list)  # "path: reason" of files left out
    val: list[Recording] = field(default_factory=list)  # held out of train, by subject (data.val_subjects)


def _synthetic(cfg: Mapping, cache_dir: Path, progress: bool) -> Split:
    from . import synthetic

    fields = {f.name for f in dataclasses.fields(synthetic.SyntheticConfig)}
    own = {"name", "test_subjects", "val_subjects", "workers"}
    unknown = sorted(set(cfg) - fields - own)
    if unknown:
        raise ValueError(f"data: unknown key(s) {unknown} for the synthetic dataset")
    gen = {k: (tuple(v) if isinstance(v, list | tuple) else v) for k, v in cfg.items() if k in fields}
    sc = synthetic.SyntheticConfig(**gen)
    test_subjects = set(cfg.get("test_subjects", []))
    bad = sorted(s for s in test_subjects if not 0 <= s < sc.n_subjects)
    if bad or not test_subjects or len(test_subjects) >= sc.n_subjects:
        raise ValueError(
            f"data.test_subjects={sorted(test_subjects)}: need a non-empty proper subset of "
            f"subjects 0..{sc.n_subjects - 1}"
        )
    path = synthetic.generate(sc, cache_dir, workers=cfg.get("workers"), progress=progress)
    recs, classes = synthetic.load(path)
    val_subjects = set(cfg.get("val_subjects") or [])
    if val_subjects & test_subjects or not val_subjects <= set(range(sc.n_subjects)):
        raise ValueError(f"data.val_subjects={sorted(val_subjects)}: must be training subjects, not test")
    return Split(
        train=[r for r in recs if r.subject not in test_subjects | val_subjects],
        val=[r for r in recs if r.subject in val_subjects],
        test=[r for r in recs if r.subject in test_subjects],
        classes=classes,
        modalities=("event", "depth"),
    )


def _real(cfg: Mapping, cache_dir: Path, progress: bool) -> Split:
    from .sources import load_split

    return load_split(cfg, cache_dir, progress)


SOURCES = {
    "synthetic": _synthetic,
    "dvs_gesture": _real,
    "utd_mhad": _real,
    "utd_kinect2": _real,
    "rosbag": _real,
    "multi": _real,
}


def load_dataset(cfg: Mapping, cache_dir: str | Path, progress: bool = True) -> Split:
    """Recordings of the configured source, split into train and test subjects."""
    if not isinstance(cfg, dict):  # an omegaconf DictConfig
        from omegaconf import OmegaConf

        cfg = OmegaConf.to_container(cfg, resolve=True)
    name = cfg.get("name")
    if name not in SOURCES:
        raise ValueError(f"data.name={name!r} is not a known source; choose one of {sorted(SOURCES)}")
    return SOURCES[name](cfg, Path(cache_dir).expanduser(), progress)
