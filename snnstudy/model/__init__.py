"""Spiking CNN core: lava-dl SLAYER CUBA semantics (float and lava-exact modes), event-driven and
streaming inference."""

from .blocks import Conv, Dense, Flatten, Pool, SpikeDropout
from .event import EventSCNN, as_exact
from .loss import SpikeRate, predict
from .network import SCNN, FusionSCNN
from .neuron import CubaLIF, CubaParams
from .stream import StreamingSCNN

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
    "EventSCNN",
    "StreamingSCNN",
    "as_exact",
]
