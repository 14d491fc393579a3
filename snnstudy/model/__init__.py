"""Spiking CNN core: lava-dl SLAYER CUBA semantics (float and lava-exact modes), event-driven and
streaming inference."""

import os as _os

# Large activations (hundreds of MiB per layer at T=500) are freshly mmapped by every training
# step; with 4 KiB pages the page faults cost more than the arithmetic of most elementwise
# passes. torch's CPU allocator can back allocations with transparent huge pages instead (read
# at allocation time; an explicit setting in the environment wins).
_os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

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
