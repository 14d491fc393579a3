"""Event streams are spikes already: binned onto the simulation grid."""

from __future__ import annotations

import numpy as np

from .checks import _ACCUMULATE, _EPS_BINS, _check_choice, _check_grid, _check_size


def events_to_spikes(
    events: np.ndarray,
    sensor_size: tuple[int, int],
    size: tuple[int, int],
    dt_ms: float,
    sample_ms: float,
    t0_us: int = 0,
    accumulate: str = "binary",
) -> np.ndarray:
    """Bin an event stream into a (2, H', W', T) spike tensor.

    Channel 0 holds OFF events (p == 0), channel 1 ON events (p > 0). ``sensor_size`` and
    ``size`` are (width, height). Coordinates are scaled as ``x * W' // W`` so any ratio works;
    "binary" keeps at most one spike per cell (SNN inputs are spikes), "count" keeps counts.
    Only events with ``t0_us <= t < t0_us + sample_ms * 1000`` are used.
    """
    _check_choice("accumulate", accumulate, _ACCUMULATE)
    n_bins = _check_grid(dt_ms, sample_ms)
    sensor_w, sensor_h = _check_size("sensor_size", sensor_size)
    out_w, out_h = _check_size("size", size)
    names = getattr(getattr(events, "dtype", None), "names", None)
    if names is None or not {"x", "y", "t", "p"} <= set(names):
        raise ValueError(
            f"events must be a structured array with fields x, y, t, p (EVENT_DTYPE), "
            f"got dtype {getattr(events, 'dtype', type(events))}"
        )
    events = events.reshape(-1)
    n_cells = 2 * out_h * out_w * n_bins
    if events.size == 0:
        return np.zeros((2, out_h, out_w, n_bins), dtype=np.float32)

    x = events["x"].astype(np.int64)
    y = events["y"].astype(np.int64)
    x_min, x_max, y_min, y_max = x.min(), x.max(), y.min(), y.max()
    if x_min < 0 or y_min < 0 or x_max >= sensor_w or y_max >= sensor_h:
        raise ValueError(
            f"event coordinates outside the sensor: x in [{x_min}, {x_max}], "
            f"y in [{y_min}, {y_max}] (max x={x_max}, max y={y_max}), but "
            f"sensor_size (width, height) = ({sensor_w}, {sensor_h})"
        )

    t_rel = events["t"].astype(np.int64) - int(t0_us)
    keep = (t_rel >= 0) & (t_rel < float(sample_ms) * 1000.0)
    t_bin = np.floor(t_rel[keep] / (float(dt_ms) * 1000.0) + _EPS_BINS).astype(np.int64)
    in_grid = t_bin < n_bins  # round(sample/dt) may give fewer bins than the window covers
    t_bin = t_bin[in_grid]
    xs = x[keep][in_grid] * out_w // sensor_w
    ys = y[keep][in_grid] * out_h // sensor_h
    ch = (events["p"][keep][in_grid] > 0).astype(np.int64)

    flat = ((ch * out_h + ys) * out_w + xs) * n_bins + t_bin
    if accumulate == "binary":
        out = np.zeros(n_cells, dtype=np.float32)
        out[flat] = 1.0
    else:
        out = np.bincount(flat, minlength=n_cells).astype(np.float32)
    return out.reshape(2, out_h, out_w, n_bins)
