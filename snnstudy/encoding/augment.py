"""Training-time augmentation on the encoded spikes (so the deterministic encoding can be kept):
small moves in space and time, and holes. Never a mirror: it turns swipe_left into swipe_right."""

from __future__ import annotations

import numpy as np


def _take_or_zero(x: np.ndarray, idx: np.ndarray, axis: int) -> np.ndarray:
    """``x`` re-indexed along ``axis`` (nearest neighbour); indices outside it give 0."""
    n = x.shape[axis]
    out = np.take(x, np.clip(idx, 0, n - 1), axis=axis)
    inside = (idx >= 0) & (idx < n)
    if not inside.all():
        shape = [1] * x.ndim
        shape[axis] = len(idx)
        out *= inside.reshape(shape).astype(out.dtype)
    return out


def _resample_index(n: int, factor: float, shift: float) -> np.ndarray:
    """Source index of every output cell when the axis is scaled by ``factor`` about its centre
    and moved by ``shift`` cells."""
    centre = (n - 1) / 2
    return np.floor((np.arange(n) - centre - shift) / factor + centre + 0.5).astype(np.int64)


def augment_spikes(x: np.ndarray, rng: np.random.Generator, shift: float = 0.0, scale: float = 0.0,
                   stretch: float = 0.0, offset: float = 0.0, drop: float = 0.0) -> np.ndarray:
    """A random variant of a spike tensor (C, H, W, T): moved by up to ``shift`` of its height and
    width, zoomed by up to ``scale``, played up to ``stretch`` slower or faster and ``offset`` of
    the window earlier or later, and each spike dropped with probability ``drop``. All 0: ``x``."""
    _, h, w, t = x.shape
    if shift or scale:
        factor = 1.0 + rng.uniform(-scale, scale)
        dy, dx = rng.uniform(-shift, shift, 2) * (h, w)
        x = _take_or_zero(x, _resample_index(h, factor, dy), 1)
        x = _take_or_zero(x, _resample_index(w, factor, dx), 2)
    if stretch or offset:
        factor = 1.0 + rng.uniform(-stretch, stretch)
        x = _take_or_zero(x, _resample_index(t, factor, rng.uniform(-offset, offset) * t), 3)
    if drop:
        x = x * (rng.random(x.shape, dtype=np.float32) >= drop).astype(x.dtype)
    return x


class Augment:
    """``encoding.augment`` bound to :func:`augment_spikes`; ``None`` from :meth:`from_config`
    when every amount is 0."""

    KEYS = ("shift", "scale", "stretch", "offset", "drop")

    def __init__(self, **amounts):
        self.amounts = {k: float(amounts.get(k, 0.0)) for k in self.KEYS}

    @classmethod
    def from_config(cls, encoding) -> Augment | None:
        aug = encoding.get("augment") or {}
        made = cls(**{k: aug[k] for k in cls.KEYS if k in aug})
        return made if any(made.amounts.values()) else None

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return augment_spikes(x, rng, **self.amounts)
