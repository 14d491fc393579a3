"""One plugin mechanism for every extension point (sources, encoders, neuron models, optimizers,
schedules, samplers, pruners, exporters).

A plugin registers itself where it is defined: a name, and (for a plugin with options of its
own) a typed config dataclass whose ``__post_init__`` checks the ranges. A config picks it by
name; a plugin defined outside the package is loaded first by its module, given either as
``<group>.module: my_pkg.my_plugin`` or as the name ``my_pkg.my_plugin:name``. Every failure
(an unknown name, a module that cannot be imported, a wrong key, type or range) is a
ConfigError that names the key.

A config read from a file (a checkpoint, a run's artifacts) resolves its plugins ``from_file``:
it may use those already loaded, but never import a module, since that runs the module's code.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import sys
from collections.abc import Callable, Iterator, Mapping
from contextvars import ContextVar
from typing import Any, Generic, TypeVar

from snnstudy.errors import ConfigError

T = TypeVar("T")


#: The file whose config is being resolved (see ``from_file``), or None for the user's own config.
_FROM_FILE: ContextVar[str | None] = ContextVar("snnstudy_plugins_from_file", default=None)


@contextlib.contextmanager
def from_file(path):
    """Resolve the plugins of a config read from ``path`` (a checkpoint, a run's config artifact):
    only those already registered (built in, or loaded by the user's own config or code); a module
    it names that is not loaded yet is refused, not imported."""
    token = _FROM_FILE.set(str(path))
    try:
        yield
    finally:
        _FROM_FILE.reset(token)


def import_plugin(module: str, key: str) -> None:
    """Import ``module`` so that the plugins it defines register (``key``: where it was named)."""
    source = _FROM_FILE.get()
    if source is not None:
        if module in sys.modules:  # loaded by the user already: importing it again runs nothing
            return
        from snnstudy.data.readers.errors import DataFormatError

        raise DataFormatError(source, f"{key}={module!r}: a file may not load code; if you trust that plugin, "
                                      f"import it yourself (import {module}) or name it in your own config, "
                                      f"then load again")
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise ConfigError(key, module, f"cannot import it: {exc}") from None


def typed_config(schema: type, raw: Mapping, prefix: str, what: str = "") -> Any:
    """``raw`` as an instance of the dataclass ``schema``: unknown keys, wrong types and the
    ranges its ``__post_init__`` checks are ConfigErrors naming ``prefix.<key>``."""
    from omegaconf import OmegaConf
    from omegaconf.errors import ConfigKeyError, MissingMandatoryValue, ValidationError

    raw = {k: v for k, v in raw.items()}
    names = [f.name for f in dataclasses.fields(schema)]
    for key in raw:
        if key not in names:
            raise ConfigError(f"{prefix}.{key}", raw[key], f"unknown key{' for ' + what if what else ''}; "
                                                            f"the keys here are {names}")
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), raw))
    except (ConfigKeyError, ValidationError, MissingMandatoryValue) as exc:
        key = str(exc.full_key or exc.key or "").split(".")[0].split("[")[0]
        types = {f.name: f.type for f in dataclasses.fields(schema)}
        missing = isinstance(exc, MissingMandatoryValue)
        raise ConfigError(f"{prefix}.{key}", raw.get(key), "must be set" if missing else
                          f"expected {types.get(key, 'another type')}") from None


def _store_schema(config: type) -> None:
    """The config in Hydra's ConfigStore under its class name, so that a yaml option can name it
    (``- /CubaConfig@_here_``) and compose with its types."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=config.__name__, node=config)


@dataclasses.dataclass
class PluginConfig:
    """Keys every plugin's config node has: the name it is registered under, and the module that
    defines it when that is outside the package. Its subclasses are the Hydra schemas of their
    groups too (``- /CubaConfig@_here_``), so types are checked when the config composes."""

    name: str = "???"
    module: str | None = None


@dataclasses.dataclass(frozen=True)
class Plugin(Generic[T]):
    name: str
    make: T  # the class or factory
    config: type | None  # its typed options (a dataclass), or None when it has none of its own


class Registry(Generic[T]):
    def __init__(self, what: str, key: str):
        self.what, self.key = what, key  # e.g. "sampler", "sweep.sampler" (the key that names one)
        self._items: dict[str, Plugin[T]] = {}

    def register(self, name: str, config: type | None = None) -> Callable[[T], T]:
        if config is not None and not dataclasses.is_dataclass(config):
            raise TypeError(f"the config of {self.what} {name!r} must be a dataclass")

        def add(item: T) -> T:
            old = self._items.get(name)
            if old is not None and old.make is not item:
                raise ValueError(f"{self.what} {name!r} is registered twice")
            self._items[name] = Plugin(name, item, config)
            if config is not None:
                _store_schema(config)
            return item

        return add

    def plugin(self, name: object, module: str | None = None) -> Plugin[T]:
        """The plugin called ``name``, after importing ``module`` (or the module of a
        ``module:name`` name)."""
        name = str(name)
        if module:
            import_plugin(str(module), self.key.rsplit(".", 1)[0] + ".module")
        if ":" in name and name not in self._items:
            mod, _, name = name.rpartition(":")
            import_plugin(mod, self.key)
        try:
            return self._items[name]
        except KeyError:
            raise ConfigError(self.key, name, f"unknown {self.what}; choose one of {self.names()} (or load one from "
                                              f"outside the package as my_pkg.my_module:{name})") from None

    def get(self, name: object, module: str | None = None) -> T:
        return self.plugin(name, module).make

    def options(self, node: Mapping, prefix: str, name: object | None = None) -> tuple[T, Any]:
        """The plugin a config node names (its ``name`` and ``module`` keys, or ``name``) and the
        node's other keys as that plugin's typed config (the node itself when it has none)."""
        plugin = self.plugin(node.get("name") if name is None else name, node.get("module"))
        if plugin.config is None:
            return plugin.make, node
        fields = {f.name for f in dataclasses.fields(plugin.config)}
        own = {k: v for k, v in node.items() if k in fields or k not in ("name", "module")}
        return plugin.make, typed_config(plugin.config, own, prefix, f"{self.what} {plugin.name!r}")

    def names(self) -> list[str]:
        return sorted(self._items)

    def __contains__(self, name: object) -> bool:
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())
