"""``python -m snnstudy +best_of=NAME``: train the config study NAME recommends, by its name.

The study's parent run holds ``best_config.yaml`` (the winner when the verdict is "improved",
else the baseline). This fetches it from the tracking store (``tracking.uri=...``, default
``./mlflow.db``) and reads it as plain data, since whoever can write to the store wrote it: only
the project's config sections, no Hydra settings, no ``_target_``-style keys, no resolver
calls or plugin modules of its own. Its sections replace the project's packaged ones, under
the project's own ``hydra`` section; the result is kept under the cache and handed to Hydra as
``--config-dir/--config-name`` (so it works from any folder and for an installed package), and
``__main__`` validates it before Hydra starts, like any other run's config.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

from snnstudy.errors import ConfigError
from snnstudy.plain_yaml import plain_yaml
from snnstudy.records import BEST_CONFIG_ARTIFACT, KIND_TAG, STUDY_TAG, default_tracking_uri

KEY = "best_of"
#: A recommended config is a few KB; anything far bigger is not one.
MAX_BYTES = 1 << 20
#: Where this machine records and caches: the study writes the project's defaults, and those apply
#: (or the command line's); never the store's choice.
MACHINE_KEYS = ("tracking.uri", "tracking.artifact_root", "cache_dir")
#: The Hydra keys confirm.best_config_yaml writes; the project's own values apply.
HYDRA_WRITTEN = ("hydra.run.dir", "hydra.job.chdir", "hydra.output_subdir")
#: Keys naming a plugin: a ``my_pkg.my_module:name`` value imports that module (registry.py).
PLUGIN_KEYS = ("name", "optimizer", "schedule", "format", "exporter")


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
    uri = _value(rest, "tracking.uri") or default_tracking_uri()
    cache = Path(_value(rest, "cache_dir") or os.environ.get("SNNSTUDY_CACHE_DIR") or "~/.cache/snnstudy").expanduser()
    folder = cache.absolute() / "best_of" / re.sub(r"[^A-Za-z0-9_.-]", "_", name)  # Hydra's compose API wants it so
    text, where = fetch(uri, name)
    cfg = checked(text, where, name)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / BEST_CONFIG_ARTIFACT).write_text(as_yaml(cfg, where))
    # Hydra's overrides are one positional list: the flags (--cfg job, ...) go first, so that the
    # overrides added here join the user's instead of following a flag as stray arguments
    from hydra._internal.utils import get_args_parser

    overrides = list(get_args_parser().parse_args(rest).overrides)
    flags = list(rest)
    for o in overrides:
        flags.remove(o)
    return ["--config-dir", str(folder), "--config-name", Path(BEST_CONFIG_ARTIFACT).stem, *flags, *overrides,
            f"++tracking.run_name=best of {name}", f"++tracking.best_of={name}"]


def fetch(uri: str, name: str) -> tuple[str, str]:
    """The newest study NAME's best_config.yaml in the store at ``uri``, and where it came from."""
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
                path = Path(c.download_artifacts(run.info.run_id, BEST_CONFIG_ARTIFACT, tmp))
            except Exception:
                continue
            where = f"{BEST_CONFIG_ARTIFACT} of run {run.info.run_id}"
            if path.stat().st_size > MAX_BYTES:
                raise ConfigError(KEY, name, f"{where}: {path.stat().st_size} bytes, more than any config "
                                             f"({MAX_BYTES}); it is not the study's")
            try:
                return path.read_bytes().decode("utf-8"), where
            except UnicodeDecodeError as exc:
                raise ConfigError(KEY, name, f"{where}: not UTF-8 text (byte {exc.start})") from None
    raise ConfigError(KEY, name, f"study {name!r} has no {BEST_CONFIG_ARTIFACT} yet (it has not finished its "
                                 "confirmation); run the study command again to finish it")


def checked(text: str, where: str, name: str) -> dict:
    """The config to train from a fetched best_config.yaml: its sections over the project's
    packaged config, under the project's own ``hydra`` section, with the project's defaults
    where this machine records and caches (as the study wrote them). Anything else in it is a
    ConfigError naming ``where`` and the key."""
    from omegaconf import OmegaConf

    from snnstudy import CONF_DIR
    from snnstudy.compose import compose
    from snnstudy.validate import TOP_LEVEL

    def refuse(key: str, why: str):
        raise ConfigError(KEY, name, f"{where}: {key}: {why}" if key else f"{where}: {why}")

    raw = plain_yaml(text, refuse)
    if not isinstance(raw, dict):
        refuse("", "not a mapping of config sections")
    packaged = OmegaConf.to_container(compose([]), resolve=False)
    sections = [k for k in TOP_LEVEL if k not in ("sweep", "pipeline", "hydra")]  # a best_of trains one run
    for key, value in raw.items():
        if key == "hydra":
            _hydra_written(value, "hydra", refuse)
        elif key not in sections:
            refuse(str(key), f"not a section +best_of takes (it takes {sections})")
        elif isinstance(packaged.get(key), dict) and not isinstance(value, dict):
            refuse(key, f"a section of keys in the project's config, not a {type(value).__name__}")
        else:
            _check_node(value, [key], refuse)
    cfg = {**packaged, **{k: v for k, v in raw.items() if k != "hydra"}}
    cfg["cache_dir"] = packaged["cache_dir"]
    cfg["tracking"] = {**cfg["tracking"], **{k: packaged["tracking"][k] for k in ("uri", "artifact_root")}}
    cfg["hydra"] = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "config.yaml"), resolve=False)["hydra"]
    return cfg


def _hydra_written(value, key: str, refuse) -> None:
    """Only the Hydra keys confirm.best_config_yaml writes (their values unused: the project's
    own apply); anything else there would be Hydra's to act on (callbacks, launchers)."""
    if isinstance(value, dict):
        for k, v in value.items():
            _hydra_written(v, f"{key}.{k}", refuse)
    elif key not in HYDRA_WRITTEN:
        refuse(key, "Hydra's settings come from the project, never from the store")


def _check_node(value, path: list, refuse) -> None:
    """Plain data only: no Hydra instantiation keys, no resolver calls, no plugin module to import."""
    key = ".".join(str(p) for p in path)
    if key in MACHINE_KEYS:
        return  # replaced by the project's defaults
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                refuse(f"{key}.{k}", "a key must be text")
            if len(k) > 2 and k.startswith("_") and k.endswith("_"):
                refuse(f"{key}.{k}", "a Hydra instantiation key; a config from the store is data, not code")
            _check_node(v, [*path, k], refuse)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_node(v, [*path, i], refuse)
    elif isinstance(value, str):
        if (path[-1] in PLUGIN_KEYS and ":" in value) or (path[-1] == "module" and value):
            refuse(key, "names a module to import; +best_of runs no code from the store (train a copy you have "
                        "read with --config-dir/--config-name)")
        if path[-1] in PLUGIN_KEYS and "${" in value:  # a reference could bring a module name from any key
            refuse(key, "a plugin's name from the store is written out, never a reference (${...}) to another key")
        resolvers = _resolvers(value, key, refuse) if "${" in value else []
        if resolvers:
            refuse(key, f"calls the resolver {resolvers[0]!r}; from the store only references to other keys "
                        "(${a.b}) are taken")
    elif value is not None and not isinstance(value, bool | int | float):
        refuse(key, f"not plain data (a YAML {type(value).__name__})")


def _resolvers(value: str, key: str, refuse) -> list[str]:
    """The resolvers an interpolation in ``value`` calls (``${oc.env:X}``: ``oc.env``), nested ones included."""
    from omegaconf import grammar_parser
    from omegaconf.errors import GrammarParseError
    from omegaconf.grammar.gen.OmegaConfGrammarParser import OmegaConfGrammarParser

    try:
        todo, names = [grammar_parser.parse(value)], []
    except GrammarParseError as exc:
        refuse(key, f"not a valid interpolation ({exc})")
    while todo:
        node = todo.pop()
        if isinstance(node, OmegaConfGrammarParser.ResolverNameContext):
            names.append(node.getText())
        todo.extend(getattr(node, "children", None) or [])
    return names


def as_yaml(cfg: dict, where: str) -> str:
    """The checked config as the YAML a ``--config-dir`` run reads (``rewrite``'s file, the study report's copy)."""
    from omegaconf import OmegaConf

    return f"# +best_of: the sections of {where} over the project's config\n" + OmegaConf.to_yaml(OmegaConf.create(cfg))
