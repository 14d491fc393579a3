"""Spiking CNN core: lava-dl SLAYER CUBA semantics in pure torch (float mode)."""

from .blocks import Conv, Dense, Flatten, Pool, SpikeDropout
from .loss import SpikeRate, predict
from .network import SCNN, FusionSCNN
from .neuron import CubaLIF, CubaParams

__all__ = [
    "CubaParams",
    "CubaLIF",
    "SCNN",
    "FusionSCNN",
    "SpikeRate",
    "predict",
    "Conv",
    "Dense",
    "Flatten",
    "Pool",
    "SpikeDropout",
]
