"""Data: each source turns a ``data`` config into labelled recordings split by subject.

``load_dataset(cfg, cache_dir)`` is the way in; sources are plugins (``data/sources/``), every
one cached through the one sample store (``data/store.py``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

from snnstudy.errors import ConfigError

from .faults import EmptySplitError, summary
from .types import EVENT_DTYPE, Recording, Split

__all__ = ["EVENT_DTYPE", "EmptySplitError", "Recording", "Split", "arm_data", "data_label", "load_dataset",
           "training_subjects", "val_key", "validates"]

log = logging.getLogger(__name__)


def load_dataset(cfg: Mapping, cache_dir: str | Path, progress: bool = True) -> Split:
    """Recordings of the configured source: train, validation (from training subjects) and test.

    Raises ConfigError (a ValueError naming ``data.<key>``) for a bad key before anything is
    read, and EmptySplitError when no training recording is left.
    """
    from .sources import configure, with_defaults

    if not isinstance(cfg, dict):  # an omegaconf DictConfig
        from omegaconf import OmegaConf

        cfg = OmegaConf.to_container(cfg, resolve=True)
    cache_dir = Path(cache_dir).expanduser()
    cfg = _without_embedded_keys(cfg)
    source = configure(cfg if _standalone(cfg) else with_defaults(cfg))
    split = source.load(cache_dir, progress)
    if not split.train:
        raise _empty(source, split, cache_dir)
    return split


def training_subjects(cfg: Mapping) -> list[int]:
    """The training subjects of a data config (its test subjects excluded), from the source's
    index: what ``sweep.cv_folds`` splits into folds."""
    from .sources import configure, with_defaults

    if not isinstance(cfg, dict):
        from omegaconf import OmegaConf

        cfg = OmegaConf.to_container(cfg, resolve=True)
    cfg = _without_embedded_keys(cfg)
    source = configure(cfg if _standalone(cfg) else with_defaults(cfg))
    return source.training_subjects()


def _standalone(cfg: Mapping) -> bool:
    from .sources import find

    return cfg.get("name") is None or find(cfg.get("name"), cfg.get("module")).standalone


def data_label(cfg: Mapping) -> str:
    """How runs name a data config (their data tag), as its source says."""
    from .sources import find

    return find(cfg.get("name"), cfg.get("module")).label(cfg)


def validates(cfg: Mapping) -> bool:
    """Whether a data config holds training subjects out for validation, as its source says
    (``data=paper`` holds one config per arm: ask ``arm_data`` first)."""
    from .sources import find

    return cfg.get("name") != "per_arm" and find(cfg.get("name"), cfg.get("module")).validates(cfg)


def val_key(data, arm: str) -> str:
    """The key that holds a study's validation fold out, for this data config and arm."""
    return f"data.{arm}.val_subjects" if data.get("name") == "per_arm" else "data.val_subjects"


def _without_embedded_keys(cfg: dict) -> dict:
    """``+debug=smoke`` shrinks the embedded dataset (data.n_subjects, data.trials, ...), and
    Hydra merges those keys whatever ``data=`` is chosen: a source without such a key drops it
    (the keys it shares, e.g. data.val_subjects, apply). Any other unknown key stays an error."""
    import dataclasses

    from .sources import find

    if _standalone(cfg):
        return cfg
    embedded = {f.name for f in dataclasses.fields(find("synthetic").Config)}
    own = {f.name for f in dataclasses.fields(find(cfg.get("name"), cfg.get("module")).Config)}
    drop = sorted((embedded - own) & set(cfg))
    if drop:
        log.info("data.name=%s has no key %s (set for the embedded dataset, e.g. by +debug=smoke): left out",
                 cfg["name"], ", ".join(drop))
    return {k: v for k, v in cfg.items() if k not in drop}


def _empty(source, split: Split, cache_dir: Path) -> EmptySplitError:
    what = f"data.name={source.name}: no training recordings"
    if split.skipped:
        listing = cache_dir / "skipped" / f"{source.name}.txt"
        listing.parent.mkdir(parents=True, exist_ok=True)
        listing.write_text("".join(s + "\n" for s in split.skipped))
        return EmptySplitError(f"{what}; {summary(split.skipped)}; the list is in {listing}")
    why = "; ".join(source.notes)
    if not why and split.val:
        why = f"data.val_subjects={list(source.cfg.val_subjects)} takes every training subject"
    return EmptySplitError(f"{what} ({len(split.val)} validation, {len(split.test)} test)" + (f": {why}" if why else ""))


def arm_data(data, arm: str):
    """The data config of one arm. ``name: per_arm`` (data=paper) holds one per arm, under one
    ``root``; it is checked here so a missing download is named before anything is decoded."""
    if data.name != "per_arm":
        return data
    label = data.get("label", "per_arm")
    if arm not in data:
        raise ConfigError("arm.name", arm, f"data={label} has no data for this arm (it has "
                                           f"{[k for k in ('event', 'depth', 'fusion') if k in data]})")
    layout = dict(data.layout)
    where = "; ".join(f"<root>/{folder}/: {what}" for folder, what in layout.items())
    if not data.root:
        raise ConfigError("data.root", None, f"data={label} reads the paper's datasets: download them into one "
                                             f"folder ({where}) and pass data.root=DIR (or set SNNSTUDY_DATA_ROOT); "
                                             f"to run the recipe on the embedded dataset instead: data=synthetic")
    root = Path(str(data.root)).expanduser()
    needed = [str(f) for f in data.get("needs", {}).get(arm, layout)]
    missing = [f for f in needed if not (root / f).exists()]
    if missing:
        raise ConfigError("data.root", str(root), f"missing {', '.join(f'{root / f}/' for f in missing)} for "
                                                  f"arm={arm}; download: " + "; ".join(f"<root>/{f}/: {layout[f]}"
                                                                                      for f in missing))
    return data[arm]
