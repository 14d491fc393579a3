"""Data: each source turns a ``data`` config into labelled recordings split by subject.

``load_dataset(cfg, cache_dir)`` is the way in; sources are plugins (``data/sources/``), every
one cached through the one sample store (``data/store.py``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

from .faults import EmptySplitError, summary
from .types import EVENT_DTYPE, Recording, Split

__all__ = ["EVENT_DTYPE", "EmptySplitError", "Recording", "Split", "arm_data", "load_dataset", "training_subjects"]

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
    source = configure(cfg if cfg.get("name") in ("multi", "synthetic") else with_defaults(cfg))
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
    source = configure(cfg if cfg.get("name") in ("multi", "synthetic") else with_defaults(cfg))
    return source.training_subjects()


def _without_embedded_keys(cfg: dict) -> dict:
    """``+debug=smoke`` shrinks the embedded dataset (data.n_subjects, data.trials, ...), and
    Hydra merges those keys whatever ``data=`` is chosen: a source without such a key drops it
    (the keys it shares, e.g. data.val_subjects, apply). Any other unknown key stays an error."""
    import dataclasses

    from .sources import find

    if cfg.get("name") in (None, "synthetic", "multi"):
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
    if arm not in data:
        raise ValueError(f"data={data.get('label', 'per_arm')} has no data for arm={arm} (has "
                         f"{[k for k in ('event', 'depth', 'fusion') if k in data]})")
    layout = dict(data.layout)
    where = "\n".join(f"  <root>/{folder}/  {what}" for folder, what in layout.items())
    if not data.root:
        raise ValueError(f"data.root is not set. data={data.get('label', 'per_arm')} reads the paper's datasets; "
                         f"download them and put them in one folder as\n{where}\nthen pass data.root=<that "
                         f"folder> (or set SNNSTUDY_DATA_ROOT). To run the recipe on the embedded dataset "
                         f"instead: data=synthetic")
    root = Path(str(data.root)).expanduser()
    needed = [str(f) for f in data.get("needs", {}).get(arm, layout)]
    missing = [f for f in needed if not (root / f).exists()]
    if missing:
        raise FileNotFoundError(f"data.root={root}: missing {', '.join(f'{root / f}/' for f in missing)} for "
                                f"arm={arm}. Download:\n" + "\n".join(f"  <root>/{f}/  {layout[f]}" for f in missing))
    return data[arm]
