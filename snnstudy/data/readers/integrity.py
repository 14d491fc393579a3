"""Plausibility checks on decoded events, so a corrupt file fails instead of decoding to noise.

Event cameras emit events in time order, at pixels of their sensor. Random or overwritten
bytes decode to coordinates outside the sensor and to times that jump back and forth, which
these checks catch; the readers then raise :class:`DataFormatError` with the byte offset of
the first offending event.

Tolerance: a step back in time of at most ``MAX_BACKSTEP_US`` (10 ms) is accepted, and kept
as it is (event order is not changed). Sensors and their drivers can emit events slightly out
of order (EVT 2.0 carries only 6 low time bits per event; multi-threaded recorders interleave
buffers), but no camera steps back by more than a few hundred microseconds, while corrupt data
steps back by seconds or hours. Larger steps back are corruption, except where a format's
clock is known to wrap (AEDAT 2.0's 32-bit timestamps, handled by its reader).
"""

from __future__ import annotations

import numpy as np

MAX_BACKSTEP_US = 10_000


BLOCK = 1 << 16  # events checked at a time: each block's fields stay in cache


def first_violation(
    ev: np.ndarray, width: int | None, height: int | None, max_backstep_us: int = MAX_BACKSTEP_US
) -> tuple[int, str] | None:
    """(index, reason) of the first event outside the sensor or stepping back in time by more
    than ``max_backstep_us``; None when every event is plausible. ``width`` / ``height`` None:
    coordinates are not checked (the sensor size is unknown)."""
    for a in range(0, len(ev), BLOCK):
        blk = ev[a : a + BLOCK + 1]  # one event of overlap: steps across blocks are seen
        x, y, t = blk["x"], blk["y"], blk["t"]
        off = width is not None and (int(x.max()) >= width or int(y.max()) >= height)
        if off or int(t.min()) < 0 or (len(t) > 1 and int(np.diff(t).min()) < -max_backstep_us):
            i, why = _first_in_block(blk, width, height, max_backstep_us)
            return a + i, why
    return None


def _first_in_block(blk, width, height, max_backstep_us) -> tuple[int, str]:
    x, y, t = blk["x"], blk["y"], blk["t"]
    found: list[tuple[int, str]] = []
    if width is not None:
        bad = np.flatnonzero((x >= width) | (y >= height))
        if len(bad):
            i = int(bad[0])
            found.append((i, f"event at x={int(x[i])}, y={int(y[i])} is outside the {width}x{height} sensor"))
    neg = np.flatnonzero(t < 0)
    if len(neg):
        i = int(neg[0])
        found.append((i, f"negative timestamp {int(t[i])} us"))
    back = np.flatnonzero(np.diff(t) < -max_backstep_us)
    if len(back):
        i = int(back[0]) + 1
        found.append((i, f"time steps back from {int(t[i - 1])} to {int(t[i])} us (more than the "
                         f"{max_backstep_us} us tolerated)"))
    return min(found)
