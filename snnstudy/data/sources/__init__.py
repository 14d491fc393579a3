"""Data sources as plugins: one :class:`Source` per dataset, found by ``data.name``.

A source is one class, in one module, plus one yaml (``conf/data/<name>.yaml``). The class
declares its ``name``, its ``modalities`` and its config schema (``Config``, a dataclass of its
``data.*`` keys), and implements ``index()`` (file names and label files, nothing decoded) and
``decode()`` (one file's samples). Defining the class registers it. The registry finds

- the sources of this package by their module name (``snnstudy/data/sources/<name>.py``), and
- a source defined anywhere else once its module is imported: ``data.module: my_pkg.my_source``
  names it in the yaml, and the loader imports it first.

Everything else is shared: checking the keys (a wrong key or type is a ConfigError naming
``data.<key>``, before anything is read), the validation split by subject, skipping bad files,
the cache (data/store.py, keyed by the files and the keys that change decoding), the vocabulary.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import importlib
import importlib.util
import json
import logging
import os
import pkgutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from snnstudy import CONF_DIR
from snnstudy.errors import ConfigError, MissingPathError
from snnstudy.registry import Registry

from ..faults import FAULTS, Skips, is_transient
from ..readers.errors import DataFormatError
from ..resize import resize_for
from ..store import STORE_VERSION, SampleStore, Skipped, Stored
from ..types import Recording, Sample, Split

__all__ = ["CONF_DIR", "DataFormatError", "ReleaseConfig", "SOURCES", "Source", "SourceConfig", "cache_key",
           "configure", "find", "index", "source_defaults", "vocab_mapping", "vocabulary", "with_defaults"]

log = logging.getLogger(__name__)

# data tables, not a Hydra group (they are read here, never composed)
VOCAB_DIR = Path(__file__).resolve().parent.parent / "vocabulary"


# ------------------------------------------------------------------------------------------
# Config schemas
# ------------------------------------------------------------------------------------------


@dataclass
class SourceConfig:
    """Keys every source has."""

    name: str = ""
    module: str | None = None  # imported before the source is looked up (a source defined elsewhere)
    val_subjects: list[int] = field(default_factory=list)  # validation, from the training subjects; [] = none


@dataclass
class ReleaseConfig(SourceConfig):
    """Keys of a source read from files (a downloaded release, recorded bags)."""

    root: str | None = None
    clip_ms: float | None = None  # keep the first clip_ms of each sample (null = all)
    crop: list[int] | None = None  # [x0, y0, width, height]
    resize: Any = None  # [w, h] or {event: [w, h], depth: [w, h]}: scale down to it before caching
    vocabulary: str | None = None  # null = own classes | core | extended (snnstudy/data/vocabulary)
    on_error: str = "skip"
    cache: bool = True

    def __post_init__(self):
        choice("on_error", self.on_error, ("skip", "fail"))
        if self.crop is not None and (len(self.crop) != 4 or min(self.crop[2:]) < 1 or min(self.crop[:2]) < 0):
            raise ConfigError("data.crop", self.crop, "give [x0, y0, width, height] (x0, y0 >= 0, width, height >= 1)")
        if isinstance(self.resize, Mapping) and set(self.resize) - {"event", "depth"}:
            raise ConfigError("data.resize", self.resize, "per modality, only the keys event and depth")
        for m in ("event", "depth"):
            resize_for(self.resize, m)
        if self.clip_ms is not None and not self.clip_ms > 0:
            raise ConfigError("data.clip_ms", self.clip_ms, "a positive duration in ms, or null for all")


def choice(key: str, value, allowed: tuple):
    if value not in allowed:
        raise ConfigError(f"data.{key}", value, f"choose one of {list(allowed)}")


# Keys that never change what is decoded: they pick files, labels or the split (the index reads
# them again every time), so changing them reuses the cache.
NOT_DECODING = frozenset({"name", "module", "root", "test_subjects", "val_subjects", "vocabulary", "on_error",
                          "cache", "classes", "actions", "subject_pattern", "labels", "bag_labels", "workers",
                          "val_without_test"})


# ------------------------------------------------------------------------------------------
# The plugin class and its registry
# ------------------------------------------------------------------------------------------


class Source:
    """One dataset. Subclasses set ``name``, ``modalities`` and ``Config``, and implement
    ``index`` and ``decode``; the rest (checks, split, skips, cache) is shared."""

    name: ClassVar[str]
    modalities: ClassVar[tuple[str, ...]]
    Config: ClassVar[type] = ReleaseConfig
    # old key -> new key, still accepted for one release with a warning
    renamed: ClassVar[dict[str, str]] = {"window_ms": "clip_ms"}
    cache_version: ClassVar[int] = 1  # bump when decode() changes its output
    #: Its config is whole as given: no conf/data/<name>.yaml merged under a partial one, and the
    #: embedded dataset's keys (set by +debug=smoke) are not dropped from it (synthetic, multi).
    standalone: ClassVar[bool] = False

    @classmethod
    def label(cls, cfg: Mapping) -> str:
        """How runs name this data (their data tag)."""
        return str(cfg.get("name")) + (f" ({cfg['vocabulary']})" if cfg.get("vocabulary") else "")

    @classmethod
    def validates(cls, cfg: Mapping) -> bool:
        """Whether the config holds training subjects out for validation (a val/* objective needs it)."""
        return bool(cfg.get("val_subjects"))

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "name" in cls.__dict__:  # a concrete dataset: register it where it is defined
            SOURCES.register(cls.name)(cls)

    def __init__(self, cfg, key: str = "data"):
        self.cfg = cfg
        self.key = key  # where its config sits, for messages: data, or data.sources.N in a combined one
        self.notes: list[str] = []  # why recordings were left out, for an empty split's message

    # ------------------------------------------------------------------ what a dataset implements

    def index(self, skips: Skips) -> tuple[list[Sample], list[str]]:
        """Samples (nothing decoded) and the native class names; bad label files go to ``skips``."""
        raise NotImplementedError

    def decode(self, path: Path, samples: list[Sample]) -> list[Recording]:
        """The recordings of one file's samples, in order (labels are set later); a bad file
        raises DataFormatError (or whatever its reader raises)."""
        raise NotImplementedError

    def present_modalities(self, recs: list[Recording]) -> tuple[str, ...]:
        return self.modalities

    def training_subjects(self) -> list[int]:
        """The subjects of the training part (never a test subject): what a study's subject folds
        are cut from. Reads the index only, nothing is decoded."""
        samples, _ = self.index(Skips(getattr(self.cfg, "on_error", "skip")))
        test = set(getattr(self.cfg, "test_subjects", ()) or ())
        return sorted({s.subject for s in samples if s.split == "train" and s.subject not in test})

    # ------------------------------------------------------------------ shared

    @classmethod
    def validate(cls, raw: Mapping) -> Any:
        """``raw`` checked against ``Config``: unknown keys, wrong types and bad choices are
        ConfigErrors naming ``data.<key>``."""
        from omegaconf import OmegaConf
        from omegaconf.errors import ConfigKeyError, ValidationError

        raw = dict(raw)
        for old, new in cls.renamed.items():
            value = raw.pop(old, None)
            if value is not None:
                log.warning("data.%s is deprecated and goes in the next release: use data.%s (taking data.%s=%s)",
                            old, new, new, value)
                raw[new] = value
        try:
            return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls.Config), raw))
        except ConfigKeyError as exc:
            key = str(exc.full_key or exc.key).split(".")[0].split("[")[0]
            known = sorted(f.name for f in dataclasses.fields(cls.Config))
            raise ConfigError(f"data.{key}", raw.get(key), f"unknown key {key!r} for data.name={cls.name}; its keys: {known}") from None
        except ValidationError as exc:
            key = str(exc.full_key).split(".")[0].split("[")[0]
            types = {f.name: f.type for f in dataclasses.fields(cls.Config)}
            raise ConfigError(f"data.{key}", raw.get(key), f"expected {types.get(key, 'another type')}") from None

    def load(self, cache_dir: Path | None, progress: bool = False) -> Split:
        skips = Skips(getattr(self.cfg, "on_error", "skip"))
        samples, classes = self.index(skips)
        check_val_subjects(self.cfg, samples, f"{self.key}.val_subjects")
        pairs = self._decoded(samples, cache_dir, skips, progress)
        return self._split(pairs, classes, skips)

    def _decoded(self, samples: list[Sample], cache_dir, skips: Skips, progress: bool):
        from ..readers import require_regular

        by_file: dict[Path, list[Sample]] = {}
        for s in samples:
            by_file.setdefault(s.path, []).append(s)
        for path in list(by_file):
            try:
                require_regular(Path(path))
            except DataFormatError as exc:
                skips.add(path, exc)
                del by_file[path]
        files = sorted(by_file)
        if cache_dir is None or not getattr(self.cfg, "cache", True):
            pairs = []
            for path in _bar(files, progress, f"decoding {self.name}"):
                try:
                    pairs += zip(by_file[path], self.decode(path, by_file[path]), strict=True)
                except FAULTS as exc:
                    skips.add(path, exc)
            return pairs
        key = cache_key(self._key_config(), files, samples)
        store = SampleStore(Path(cache_dir) / "decoded" / f"{self.name}-{key}.h5",
                            {"source": self.name, "key": key, "version": self.cache_version})
        names = {p: f"{k:05d}-{p.name}" for k, p in enumerate(files)}
        produced = set()

        def produce(todo: list[str]):
            paths = [p for p in files if names[p] in set(todo)]
            cached = len(files) - len(paths)
            log.info("decoding %d file(s) of %s into %s%s", len(paths), self.name, store.path,
                     f" ({cached} of {len(files)} already there, from an earlier build)" if cached else "")
            for path in _bar(paths, progress, f"decoding {self.name}"):
                try:
                    recs = self.decode(path, by_file[path])
                except FAULTS as exc:
                    line = skips.add(path, exc)
                    if not is_transient(exc):  # a content fault: remembered until the file changes
                        produced.add(names[path])
                        yield names[path], Skipped(line)
                    continue  # a transient one: not stored, so asked for again next time
                produced.add(names[path])
                yield names[path], [_to_store(r) for r in recs]

        entries = store.fill([names[p] for p in files], produce)
        pairs = []
        for path in files:
            entry = entries.get(names[path])
            if entry is None:
                continue
            if entry.skip is not None:
                if entry.name not in produced:
                    skips.cached(path, entry.skip)
                continue
            for smp, (attrs, arrays) in zip(by_file[path], store.arrays(entry), strict=True):
                pairs.append((smp, _from_store(smp, attrs, arrays)))
        return pairs

    def _key_config(self) -> dict:
        return {"cache_version": self.cache_version, **dataclasses.asdict(self.cfg)}

    def _split(self, pairs: list[tuple[Sample, Recording]], classes: list[str], skips: Skips) -> Split:
        names, to_shared = classes, None
        vocab = getattr(self.cfg, "vocabulary", None)
        if vocab:
            names = vocabulary(vocab)
            to_shared = vocab_mapping(self.name)
        val_subjects = set(self.cfg.val_subjects)
        parts: dict[str, list[Recording]] = {"train": [], "val": [], "test": []}
        dropped = 0
        for smp, rec in pairs:
            label = to_shared.get(smp.label) if to_shared is not None else smp.label
            if label not in names:
                dropped += 1
                continue
            rec.label = names.index(label)
            part = "test" if smp.split == "test" else "val" if smp.subject in val_subjects else "train"
            parts[part].append(rec)
        if dropped:
            self.notes.append(f"{dropped} {self.name} recording(s) of classes outside data.vocabulary={vocab} left out")
        for recs in parts.values():
            recs.sort(key=_order)  # one canonical order, the embedded dataset's
        everything = parts["train"] + parts["val"] + parts["test"]
        return Split(train=parts["train"], val=parts["val"], test=parts["test"], classes=list(names),
                     modalities=self.present_modalities(everything), skipped=skips.lines)


def require_root(cfg, name: str) -> Path:
    root = cfg.root
    if root in (None, "", "???", "null"):
        raise ConfigError("data.root", root, f"must point at the {name} release you downloaded: add data.root=DIR "
                                             "(or set its SNNSTUDY_*_ROOT variable)")
    root = Path(str(root)).expanduser()
    if not root.exists():
        if root.is_symlink():
            raise MissingPathError(f"data.root={root} is a symbolic link that leads nowhere (a loop, or its "
                                    f"target {os.readlink(root)} is gone)")
        raise MissingPathError(f"data.root={root} does not exist")
    return root


def check_val_subjects(cfg, samples: list[Sample], key: str = "data.val_subjects"):
    """Validation comes from the training subjects only: never a test subject (configured or
    found), never one that is not there."""
    if not samples:
        return  # nothing indexed: the empty split's message says why
    train = sorted({s.subject for s in samples if s.split == "train"})
    test = {s.subject for s in samples if s.split == "test"} | set(getattr(cfg, "test_subjects", ()))
    check_val_against(cfg.val_subjects, train, test, key)


def check_val_against(val_subjects, train_subjects, test_subjects, key: str = "data.val_subjects"):
    for v in val_subjects:
        if v in test_subjects:
            raise ConfigError(key, list(val_subjects), f"subject {v} is a test subject; validation is taken from the "
                                                       f"training subjects {sorted(train_subjects)} only")
        if v not in train_subjects:
            raise ConfigError(key, list(val_subjects), f"subject {v} is not a training subject; choose from "
                                                       f"{sorted(train_subjects)} (or [] for no validation)")


def _order(rec: Recording) -> tuple[int, int, int]:
    return rec.subject, rec.label, rec.trial


def _bar(items, progress: bool, desc: str):
    if not progress:
        return items
    from snnstudy.progress import bar

    return bar(items, desc=desc, unit="file", lines=10)  # off a terminal: a line per 10%


def _to_store(rec: Recording) -> Stored:
    attrs = {"duration_us": int(rec.duration_us), "event_size": list(rec.event_size) if rec.event_size else None,
             "fps": float(rec.fps) if rec.fps else None}
    arrays = {}
    if rec.events is not None:
        arrays["events"] = rec.events
    if rec.depth is not None:
        arrays["depth"] = rec.depth
        arrays["depth_t_us"] = rec.depth_t_us.astype("<i8", copy=False)
    return attrs, arrays


def _from_store(smp: Sample, attrs: dict, arrays: dict) -> Recording:
    size = attrs.get("event_size")
    return Recording(0, smp.subject, smp.trial, attrs["duration_us"], events=arrays.get("events"),
                     event_size=tuple(size) if size else None, depth=arrays.get("depth"),
                     depth_t_us=arrays.get("depth_t_us"), fps=attrs.get("fps"))


SOURCES: Registry[type[Source]] = Registry("data source", "data.name")


def find(name: str | None, module: str | None = None, key: str = "data.name") -> type[Source]:
    """The Source class called ``name``: after importing ``module`` (``data.module``), or the
    package's ``sources/<name>.py``."""
    if module:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ConfigError(key.rsplit(".", 1)[0] + ".module", module, f"cannot import it: {exc}") from None
    if isinstance(name, str) and name not in SOURCES and name.isidentifier():
        if importlib.util.find_spec(f"{__name__}.{name}") is not None:
            importlib.import_module(f"{__name__}.{name}")
    if name not in SOURCES:
        for info in pkgutil.iter_modules(__path__):  # to list every choice in the error
            importlib.import_module(f"{__name__}.{info.name}")
        raise ConfigError(key, name, f"unknown source {name!r}; choose one of {SOURCES.names()} (or name the "
                                     f"module that defines it in data.module)")
    return SOURCES.get(name)


def configure(cfg: Mapping, key: str = "data") -> Source:
    """The Source of a data config, its keys checked (errors name ``key.<key>``, e.g.
    ``data.sources.1.crop`` inside a combined dataset)."""
    cls = find(cfg.get("name"), cfg.get("module"), key=f"{key}.name")
    try:
        return cls(cls.validate(cfg), key)
    except ConfigError as exc:
        if key == "data" or not exc.key.startswith("data."):
            raise
        raise ConfigError(key + exc.key[len("data"):], exc.value, exc.allowed) from None


# ------------------------------------------------------------------------------------------
# Defaults, vocabulary and the cache key
# ------------------------------------------------------------------------------------------


def _yaml(path: Path) -> dict:
    # keyed by the file's mtime and the SNNSTUDY_* variables its ${oc.env:...} roots read
    env = tuple(sorted((k, v) for k, v in os.environ.items() if k.startswith("SNNSTUDY_")))
    return copy.deepcopy(_yaml_cached(path, _mtime(path), env))


def _mtime(path: Path) -> int | None:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None


@functools.lru_cache(maxsize=64)
def _yaml_cached(path: Path, mtime: int | None, env: tuple) -> dict:
    from omegaconf import OmegaConf

    if mtime is None:
        raise FileNotFoundError(f"config file {path} not found")
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


def source_defaults(name: str | None, key: str = "data.sources", module: str | None = None) -> dict:
    """conf/data/<name>.yaml, the base a partial source config is merged over (a source
    defined outside the package has its schema's defaults instead)."""
    path = CONF_DIR / "data" / f"{name}.yaml"
    if isinstance(name, str) and path.exists():
        return _yaml(path)
    find(name, module, key=key)
    return {}


def with_defaults(cfg: Mapping) -> dict:
    """``cfg`` over conf/data/<name>.yaml, so a partial source config (e.g. only name and root,
    as in data=paper's per-arm entries) gets the classes, split and topics of its dataset."""
    return {**source_defaults(cfg.get("name"), key="data.name", module=cfg.get("module")), **cfg}


def vocabulary(set_name: str) -> list[str]:
    """The gesture names of a shared vocabulary set ('core' or 'extended'), in label order."""
    sets = _yaml(VOCAB_DIR / "sets.yaml")
    if set_name not in sets:
        raise ConfigError("data.vocabulary", set_name, f"choose one of {sorted(sets)} ({VOCAB_DIR / 'sets.yaml'})")
    return list(sets[set_name])


def vocab_mapping(dataset: str) -> dict[str, str]:
    """Native class name -> shared gesture name for one dataset (unmapped classes are absent)."""
    path = VOCAB_DIR / f"{dataset}.yaml"
    if not path.exists():
        raise ConfigError("data.vocabulary", dataset, f"no {path}: map the dataset's classes there first")
    m = _yaml(path)
    return {str(native): str(shared) for shared, native in m.items() if native is not None}


def cache_key(cfg: Mapping, files: list[Path], samples: list[Sample] = ()) -> str:
    """Hash of the keys that change decoding, each source file's path, size and mtime, and the
    labelled intervals (so an edited labels CSV is decoded again)."""
    stats = []
    for p in files:
        if p.is_dir():  # a rosbag2 folder: its files
            parts = sorted(q for q in p.rglob("*") if q.is_file())
            stats.append([str(p), [[q.name, q.stat().st_size, q.stat().st_mtime_ns] for q in parts]])
        elif p.exists():
            st = p.stat()
            stats.append([str(p), st.st_size, st.st_mtime_ns])
        else:
            stats.append([str(p), None])
    pre = {k: v for k, v in cfg.items() if k not in NOT_DECODING and v is not None}
    rows = [[str(s.path), s.start_us, s.end_us] for s in samples]
    blob = json.dumps([STORE_VERSION, cfg["name"], pre, stats, rows], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


# ------------------------------------------------------------------------------------------
# index (python -m snnstudy.data index)
# ------------------------------------------------------------------------------------------


def index(cfg: Mapping) -> dict:
    """Counts for ``python -m snnstudy.data index``: samples, classes, subjects, split sizes."""
    name = cfg.get("name")
    if name in ("multi", "per_arm"):
        raise ValueError(f"index reads one release: --dataset {name!r} combines several (index each source on its own)")
    source = configure(with_defaults(cfg))
    if type(source).index is Source.index:
        raise ValueError(f"index reads one release: data.name={source.name} has no files to index")
    skips = Skips(getattr(source.cfg, "on_error", "skip"))
    samples, classes = source.index(skips)
    check_val_subjects(source.cfg, samples)
    val = set(source.cfg.val_subjects)

    def part(s: Sample) -> str:
        return "test" if s.split == "test" else "val" if s.subject in val else "train"

    return {
        "dataset": source.name,
        "samples": len(samples),
        "classes": classes,
        "subjects": sorted({s.subject for s in samples}),
        "val_subjects": sorted(val),
        "splits": {k: sum(part(s) == k for s in samples) for k in ("train", "val", "test")},
        "per_class": {c: sum(s.label == c for s in samples) for c in classes},
        "skipped": skips.lines,
    }
