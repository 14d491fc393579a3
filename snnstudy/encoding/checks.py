"""The checks the pure encoding functions and the encoders share; each error names the
argument, or the config key when an encoder is built from the config (ConfigErrors, which are
ValueErrors: the command line prints them as one line)."""

from __future__ import annotations

import numpy as np

from snnstudy.errors import ConfigError
from snnstudy.schema import Accumulate, DMax, Ordering, Polarity, Transform

# Tolerance (in bins) when flooring float times, so that a time that is mathematically on a bin
# edge (e.g. (1 - 1600/4000) / 30 s = 20 ms, computed as 19.999999999999996 ms) is not pushed
# into the previous bin by rounding error.
_EPS_BINS = 1e-9

# The choices are the config schema's (snnstudy.schema), so both always agree.
_ACCUMULATE = tuple(Accumulate)
_TRANSFORMS = tuple(Transform)
_ORDERINGS = tuple(Ordering)
_D_MAX_MODES = tuple(DMax)
_POLARITIES = tuple(Polarity)

# Errors name the argument, or the config key when an encoder is built from the config; they
# are ConfigErrors (ValueErrors) so the command line prints them as one line.


def _check_choice(name: str, value, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(name, str(value), f"must be one of {[str(a) for a in allowed]}")


def _check_positive(name: str, value) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise ConfigError(name, value, "must be a positive finite number")
    return value


def _check_grid(dt_ms, sample_ms, prefix: str = "") -> int:
    """Validate the time grid once for both encoders; returns the number of bins T."""
    dt_ms = _check_positive(prefix + "dt_ms", dt_ms)
    sample_ms = float(sample_ms)
    if not np.isfinite(sample_ms) or sample_ms < dt_ms:
        raise ConfigError(prefix + "sample_ms", sample_ms, f"must be finite and at least dt_ms ({dt_ms!r})")
    return int(round(sample_ms / dt_ms))


def _check_size(name: str, size) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ConfigError(name, size, "must be a (width, height) pair") from None
    if width <= 0 or height <= 0:
        raise ConfigError(name, list(size), "must be positive (width, height)")
    return width, height
