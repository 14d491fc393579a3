"""The embedded event + depth dataset (data/synthetic.py generates it), split by subject."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from snnstudy.errors import ConfigError

from .. import synthetic
from ..types import Split
from . import Source, check_val_against


@dataclass(frozen=True)
class SynConfig(synthetic.SyntheticConfig):
    name: str = "synthetic"
    module: str | None = None
    test_subjects: list[int] = field(default_factory=lambda: [4, 5])  # cross-subject, as in the real datasets
    val_subjects: list[int] = field(default_factory=lambda: [3])
    workers: int | None = None  # generator processes; null = all cores

    def __post_init__(self):
        super().__post_init__()
        test = set(self.test_subjects)
        if not test or len(test) >= self.n_subjects or any(not 0 <= s < self.n_subjects for s in test):
            raise ConfigError("data.test_subjects", sorted(test), f"need a non-empty proper subset of subjects "
                                                                  f"0..{self.n_subjects - 1}")
        train = [s for s in range(self.n_subjects) if s not in test]
        check_val_against(self.val_subjects, train, test)

    def generator(self) -> synthetic.SyntheticConfig:
        """Only the keys that change the generated data (and so the cache key)."""
        return synthetic.SyntheticConfig(**{
            f.name: tuple(v) if isinstance(v := getattr(self, f.name), list) else v
            for f in dataclasses.fields(synthetic.SyntheticConfig)})


class Synthetic(Source):
    name = "synthetic"
    standalone = True
    modalities = ("event", "depth")
    Config = SynConfig
    renamed = {"event_size": "event_sensor_size", "depth_size": "depth_sensor_size"}

    def training_subjects(self) -> list[int]:
        return [s for s in range(self.cfg.n_subjects) if s not in set(self.cfg.test_subjects)]

    def load(self, cache_dir, progress=False) -> Split:
        sc = self.cfg.generator()
        recs = synthetic.recordings(sc, cache_dir, workers=self.cfg.workers, progress=progress)
        test, val = set(self.cfg.test_subjects), set(self.cfg.val_subjects)
        return Split(
            train=[r for r in recs if r.subject not in test and r.subject not in val],
            val=[r for r in recs if r.subject in val],
            test=[r for r in recs if r.subject in test],
            classes=list(sc.classes),
            modalities=self.modalities,
        )
