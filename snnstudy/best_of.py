"""``python -m snnstudy +best_of=NAME``: train the config study NAME recommends, by its name.

The study's parent run holds ``best_config.yaml`` (the winner when the verdict is "improved",
else the baseline). This fetches it from the tracking store (``tracking.uri=...``, default
``./mlflow.db``), keeps it under the cache, and hands Hydra ``--config-dir/--config-name`` for
it, so it works from any folder and for an installed package without the repository's sweeps/.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

from snnstudy.errors import ConfigError
from snnstudy.records import BEST_CONFIG_ARTIFACT, KIND_TAG, STUDY_TAG

KEY = "best_of"


def _value(argv: Sequence[str], key: str) -> str | None:
    for a in argv:
        k, sep, v = a.lstrip("+").partition("=")
        if sep and k == key:
            return v
    return None


def rewrite(argv: Sequence[str]) -> list[str]:
    """The command line with ``+best_of=NAME`` replaced by the fetched config (unchanged without it)."""
    picked = [a for a in argv if a.lstrip("+~").partition("=")[0] == KEY]
    if not picked:
        return list(argv)
    if len(picked) > 1 or any(a.startswith(("--config-dir", "--config-name", "-cd", "-cn")) for a in argv):
        raise ConfigError(KEY, picked, "name one study, without --config-dir/--config-name")
    name = picked[0].partition("=")[2].strip()
    if not name:
        raise ConfigError(KEY, name, "name a study, e.g. +best_of=depth_encoding")
    rest = [a for a in argv if a not in picked]
    uri = _value(rest, "tracking.uri") or f"sqlite:///{Path.cwd()}/mlflow.db"
    cache = Path(_value(rest, "cache_dir") or os.environ.get("SNNSTUDY_CACHE_DIR") or "~/.cache/snnstudy").expanduser()
    folder = cache / "best_of" / re.sub(r"[^A-Za-z0-9_.-]", "_", name)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / BEST_CONFIG_ARTIFACT).write_text(fetch(uri, name))
    return ["--config-dir", str(folder), "--config-name", Path(BEST_CONFIG_ARTIFACT).stem, *rest,
            f"++tracking.run_name=best of {name}", f"++tracking.best_of={name}"]


def fetch(uri: str, name: str) -> str:
    """The newest study NAME's best_config.yaml in the store at ``uri``."""
    import tempfile

    from snnstudy import tracking

    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).exists():
        raise ConfigError(KEY, name, f"no MLflow store at {uri[len('sqlite:///'):]}: run where the study ran, or "
                                     "pass tracking.uri=<the study's store>")
    c = tracking.client(uri)
    exps = [e.experiment_id for e in c.search_experiments()]
    studies = c.search_runs(exps, f"tags.`{KIND_TAG}` = 'study'", order_by=["attributes.start_time DESC"],
                            max_results=1000) if exps else []
    mine = [r for r in studies if r.data.tags.get(STUDY_TAG) == name]
    if not mine:
        known = sorted({r.data.tags.get(STUDY_TAG, "?") for r in studies})
        raise ConfigError(KEY, name, f"no study {name!r} in {tracking.redact(uri)}; its studies: {known}")
    with tempfile.TemporaryDirectory() as tmp:
        for run in mine:  # the newest that got as far as its best config
            try:
                return Path(c.download_artifacts(run.info.run_id, BEST_CONFIG_ARTIFACT, tmp)).read_text()
            except Exception:
                continue
    raise ConfigError(KEY, name, f"study {name!r} has no {BEST_CONFIG_ARTIFACT} yet (it has not finished its "
                                 "confirmation); run the study command again to finish it")
