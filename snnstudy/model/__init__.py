"""Spiking CNN core: lava-dl SLAYER CUBA semantics (float and lava-exact modes), event-driven and
streaming inference."""

import os as _os

# Large activations (hundreds of MiB per layer at T=500) are freshly mmapped by every training
# step; with 4 KiB pages the page faults cost more than the arithmetic of most elementwise
# passes. torch's CPU allocator can back allocations with transparent huge pages instead (read
# at allocation time; an explicit setting in the environment wins).
_os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

# Loaded on first use (PEP 562): ``snnstudy.model.neuron_models`` (the neuron group's schemas)
# is imported when the config composes, which must not import torch.
_LAZY = {"Conv": "blocks", "Dense": "blocks", "Flatten": "blocks", "Pool": "blocks", "SpikeDropout": "blocks",
         "EventSCNN": "event", "as_exact": "event", "SpikeRate": "loss", "predict": "loss", "SCNN": "network",
         "FusionSCNN": "network", "CubaLIF": "neuron.cuba", "CubaParams": "neuron.cuba", "StreamingSCNN": "stream"}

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


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
