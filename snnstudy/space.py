"""The search-space grammar: Hydra's sweep syntax (``choice``, ``range``, ``interval``, ``tag(log,
...)``) as Optuna-ready parameters, and the points of a composed config inside that space.

Pure: nothing here composes, trains or touches a storage.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import optuna


def format_value(v) -> str:
    """A Python value back in Hydra's override syntax."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "null"
    if isinstance(v, list | tuple):
        return "[" + ",".join(format_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{format_value(x)}" for k, x in v.items()) + "}"
    return str(v)


@dataclass(frozen=True)
class Param:
    """One searched key: categorical over override strings, or an int/float range."""

    key: str
    kind: str  # categorical | int | float
    choices: tuple = ()  # Optuna-storable values: str/int/float/bool, or a list's override string
    low: float = 0
    high: float = 0
    step: float | None = None
    log: bool = False

    def suggest(self, trial: optuna.Trial) -> str:
        if self.kind == "categorical":
            return format_value(trial.suggest_categorical(self.key, list(self.choices)))
        if self.kind == "int":
            return str(trial.suggest_int(self.key, int(self.low), int(self.high), step=int(self.step or 1),
                                         log=self.log))
        return format_value(trial.suggest_float(self.key, self.low, self.high, step=self.step, log=self.log))

    def grid(self) -> list:
        if self.kind == "categorical":
            return list(self.choices)
        if self.kind == "int":
            return list(range(int(self.low), int(self.high) + 1, int(self.step or 1)))
        if self.step is None:
            raise ValueError(f"sweep.params.{self.key}: the grid sampler needs choice() or range(), "
                             f"not a continuous interval")
        n = int(round((self.high - self.low) / self.step))
        return [self.low + i * self.step for i in range(n + 1)]

    def describe(self) -> str:
        """The parameter in words, stable across runs: what a resumed study compares."""
        if self.kind == "categorical":
            return f"choice({', '.join(format_value(c) for c in self.choices)})"
        step = f", step {self.step:g}" if self.step else ""
        return f"{self.kind}[{self.low:g}, {self.high:g}{step}{', log' if self.log else ''}]"

    def point(self, value):
        """``value`` (from a composed config) as this parameter's Optuna value, or None outside."""
        if self.kind == "categorical":
            for c in self.choices:
                if format_value(c) == format_value(value):
                    return c
            return None
        if isinstance(value, bool) or not isinstance(value, int | float):
            return None
        if not self.low - 1e-12 <= value <= self.high + 1e-12:
            return None
        if self.kind == "int":
            ok = float(value).is_integer() and (int(value) - int(self.low)) % int(self.step or 1) == 0
            return int(value) if ok else None
        if self.step and abs((value - self.low) / self.step - round((value - self.low) / self.step)) > 1e-9:
            return None
        return float(value)


def parse_space(params: Mapping[str, str]) -> dict[str, Param]:
    """``sweep.params`` written in Hydra's sweep grammar, as Optuna-ready parameters."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, RangeSweep

    parser = OverridesParser.create()
    space: dict[str, Param] = {}
    for key, expr in flat_params(params or {}).items():
        try:
            (ov,) = parser.parse_overrides([f"{key}={expr}"])
        except Exception as exc:
            raise ValueError(f"sweep.params.{key}: cannot parse {expr!r}: {exc}") from exc
        v = ov.value()
        log_scale = "log" in getattr(v, "tags", set())
        if isinstance(v, ChoiceSweep):
            native = (str, int, float, bool)
            space[key] = Param(key, "categorical",
                               tuple(x if isinstance(x, native) else format_value(x) for x in v.list))
        elif isinstance(v, RangeSweep):
            # Hydra's range excludes stop (Python's semantics); Optuna's high is inclusive.
            start, stop, step = v.start, v.stop, v.step
            if step == 0 or (stop - start) / step <= 0:
                raise ValueError(f"sweep.params.{key}: {expr} is empty")
            n = math.ceil((stop - start) / step - 1e-9)
            last = start + (n - 1) * step
            lo, hi = min(start, last), max(start, last)
            if all(isinstance(x, int) for x in (start, stop, step)):
                space[key] = Param(key, "int", low=lo, high=hi, step=abs(step), log=log_scale)
            else:
                space[key] = Param(key, "float", low=float(lo), high=float(hi), step=abs(float(step)))
        elif isinstance(v, IntervalSweep):
            kind = "int" if isinstance(v.start, int) and isinstance(v.end, int) else "float"
            space[key] = Param(key, kind, low=v.start, high=v.end, log=log_scale)
        else:
            raise ValueError(f"sweep.params.{key}: {expr!r} is not a sweep (use choice, range or interval)")
    return space


def flat_params(params: Mapping, prefix: str = "") -> dict[str, str]:
    """YAML writes ``encoding.depth.polarity: ...``; the command line nests it: accept both."""
    out = {}
    for k, v in params.items():
        if isinstance(v, Mapping):
            out.update(flat_params(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = str(v)
    return out


def describe(space: Mapping[str, Param]) -> dict[str, str]:
    return {k: p.describe() for k, p in sorted(space.items())}


def differences(stored: Mapping[str, str], current: Mapping[str, str]) -> list[str]:
    """What changed between a stored space description and the current one, in words."""
    out = []
    for k in sorted(set(stored) | set(current)):
        a, b = stored.get(k), current.get(k)
        if a != b:
            out.append(f"{k}: {a or 'absent'} -> {b or 'absent'}")
    return out


def default_point(space: Mapping[str, Param], lookup) -> tuple[dict | None, str]:
    """The point of ``space`` that a composed config already is (its baseline), or (None, why).

    ``lookup(key)`` gives the config's value of a key, or its group choice for a group.
    """
    point = {}
    for key, p in space.items():
        value = lookup(key)
        v = p.point(value)
        if v is None:
            return None, f"{key}={format_value(value)} lies outside {p.describe()}"
        point[key] = v
    return point, ""
