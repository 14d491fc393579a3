"""Several sources on one shared vocabulary (``name: multi``), each keeping its own split protocol."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from snnstudy.errors import ConfigError

from ..types import Split
from . import Source, choice, configure, source_defaults


@dataclass
class MultiConfig:
    name: str = "multi"
    module: str | None = None
    vocabulary: str | None = None  # core | extended: required, the sources' classes differ
    on_error: str = "skip"  # passed to every source (a source's own on_error wins)
    sources: list[Any] = field(default_factory=list)  # each merged over conf/data/<name>.yaml
    # null: each source its own (conf/data/<name>.yaml); []: no validation for any of them
    val_subjects: list[int] | None = None

    def __post_init__(self):
        choice("on_error", self.on_error, ("skip", "fail"))
        if self.val_subjects:
            raise ConfigError("data.val_subjects", self.val_subjects, "subjects differ between the sources: set "
                                                                      "data.sources.N.val_subjects per source, or [] "
                                                                      "to turn validation off for all")


class Multi(Source):
    name = "multi"
    standalone = True

    @classmethod
    def label(cls, cfg):
        return "+".join(str(s["name"]) for s in cfg["sources"]) + f" ({cfg.get('vocabulary')})"

    @classmethod
    def validates(cls, cfg):
        return True  # each source holds out its own (data.sources.N.val_subjects)
    modalities = ("event", "depth")
    Config = MultiConfig
    renamed = {}

    def training_subjects(self) -> list[int]:
        raise ConfigError("sweep.cv_folds", "data.name=multi", "subject folds need one source (subject numbers "
                                                               "differ between the combined ones); set sweep.cv_folds=null "
                                                               "and validate on data.sources.N.val_subjects")

    def load(self, cache_dir, progress=False) -> Split:
        if not self.cfg.vocabulary:
            raise ConfigError("data.vocabulary", self.cfg.vocabulary, "core | extended is required to combine sources")
        if not self.cfg.sources:
            raise ConfigError("data.sources", [], "list the sources to combine")
        parts = []
        for i, sub in enumerate(self.cfg.sources):
            sub = dict(sub)
            sub = {**source_defaults(sub.get("name"), f"data.sources.{i}.name", sub.get("module")),
                   "on_error": self.cfg.on_error,
                   **sub, "vocabulary": self.cfg.vocabulary}
            if self.cfg.val_subjects == []:
                sub["val_subjects"] = []
            source = configure(sub, key=f"data.sources.{i}")
            parts.append(source.load(cache_dir, progress))
            self.notes += source.notes
        mods = tuple(m for m in ("event", "depth") if all(m in p.modalities for p in parts))
        if not mods:
            raise ValueError(f"data.sources share no modality: {[p.modalities for p in parts]}")
        return Split(
            train=[r for p in parts for r in p.train],
            val=[r for p in parts for r in p.val],
            test=[r for p in parts for r in p.test],
            classes=parts[0].classes,
            modalities=mods,
            skipped=[s for p in parts for s in p.skipped],
        )
