"""Run names that say what sets a run apart (its arm, data and command-line overrides)."""

from __future__ import annotations

from collections.abc import Sequence

from snnstudy.redact import redact

NAME_SEP = " · "
# Overrides a run name leaves out: the arm and data it names anyway, and where records go.
_UNNAMED = ("arm", "data", "cache_dir")
_UNNAMED_PREFIXES = ("tracking.", "hydra.")


def run_name(arm: str, data: str, overrides: Sequence[str] = (), limit: int = 120) -> str:
    """What sets this run apart, e.g. ``event · synthetic · train.lr=0.02 debug=smoke``: the arm,
    the data, and the command-line overrides (passwords masked, at most ``limit`` characters)."""
    shown = []
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+")
        if key.lstrip("~") in _UNNAMED or key.lstrip("~").startswith(_UNNAMED_PREFIXES):
            continue
        key, eq, value = o.lstrip("+").partition("=")
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]  # the shell-safe quotes of the command line
        text = redact(key + eq + value)
        shown.append(text if len(text) <= 40 else text[:39] + "…")
    name = NAME_SEP.join([arm, data])
    for i, text in enumerate(shown):
        more = f" (+{len(shown) - i - 1} more)" if i < len(shown) - 1 else ""
        sep = NAME_SEP if i == 0 else " "
        if len(name) + len(sep) + len(text) + len(more) > limit:
            return name + f"{' ' if i else NAME_SEP}(+{len(shown) - i} more)"
        name += sep + text
    return name


def trial_run_name(study: str, number: int) -> str:
    """A study trial's run name, e.g. ``depth_encoding #7``."""
    return f"{study} #{number}"
