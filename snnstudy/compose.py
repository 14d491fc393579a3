"""Composing configs from code (studies, pipelines) the way the command line would.

Studies and pipelines build each job's config with Hydra's compose API from the user's command
line plus their own overrides. Values that only resolve under ``@hydra.main`` (the working
directory in the tracking URI, the cache dir from the environment) are pinned first, so a
worker process or a later job sees exactly what the command saw.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Mapping, Sequence

from snnstudy import CONF_DIR


@contextlib.contextmanager
def hydra_context():
    """A compose context that works inside @hydra.main and in fresh worker processes."""
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        yield
        return
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        yield


def compose(overrides: Sequence[str], return_hydra_config: bool = False):
    from hydra import compose as _compose

    with hydra_context():
        return _compose("config", overrides=list(overrides), return_hydra_config=return_hydra_config)


def quote(v) -> str:
    """A value as a Hydra override literal."""
    if isinstance(v, str):
        return "'" + v.replace("\\", "\\\\").replace("'", "\\'") + "'"
    if isinstance(v, bool):
        return str(v).lower()
    if v is None:
        return "null"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(quote(x) for x in v) + "]"
    return str(v)


def command_overrides(pinned: Mapping[str, object], drop: Sequence[str] = ()) -> list[str]:
    """The command line's overrides with ``pinned`` keys fixed to their resolved values.

    ``drop`` removes overrides of keys (or groups) the caller sets per job itself.
    """
    from hydra.core.hydra_config import HydraConfig

    task = list(HydraConfig.get().overrides.task)
    skip = set(pinned) | set(drop)
    kept = [o for o in task if o.split("=", 1)[0].lstrip("+~") not in skip]
    return kept + [f"++{k}={quote(v)}" for k, v in pinned.items()]


def fingerprint(cfg, exclude: Sequence[str] = ()) -> str:
    """A short hash of what a config computes: every key but ``exclude`` (top-level or
    ``group.key``), interpolations resolved. Excluded keys are dropped before resolving, so a
    tracking URI that only resolves under @hydra.main does not get in the way."""
    from omegaconf import OmegaConf

    raw = OmegaConf.to_container(cfg, resolve=False)
    for key in exclude:
        node, *rest = key.split(".")
        if rest:
            raw.get(node, {}).pop(rest[0], None)
        else:
            raw.pop(node, None)
    resolved = OmegaConf.to_container(OmegaConf.create(raw), resolve=True)
    text = json.dumps(resolved, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
