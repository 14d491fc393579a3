"""CUBA LIF neuron with lava-dl SLAYER semantics (float and lava-exact modes).

``base``: lava's numeric conventions (scales, modes, the 8-bit quantizer); ``norm``: the
mean-only batch norm; ``cuba``: ``CubaParams`` and the ``CubaLIF`` layer. The kernels they run
are in ``snnstudy.model.ops``.

Every name the former single module had is still importable from here: pickled networks name
``snnstudy.model.neuron.CubaLIF`` and ``.CubaParams``. The names of ``cuba`` and of the kernels
load on first use (PEP 562) because the kernels import ``base`` and ``norm`` from this package:
importing them here eagerly would make ``import snnstudy.model.ops.neuron`` circular.
"""

from .base import (
    MAX_DELAY,
    MODES,
    Q8_MAX,
    Q8_MIN,
    Q8_STEP,
    SPIKE_EPS,
    STATE_SCALE,
    WEIGHT_SCALE,
    quantize_8bit,
)
from .norm import MeanCenter, NormLink, QuantMeanCenter

_LAZY = {
    "CubaLIF": "snnstudy.model.neuron.cuba",
    "CubaParams": "snnstudy.model.neuron.cuba",
    **dict.fromkeys(("surrogate", "LeakyIntegrator", "SpikingVoltage", "FusedNeuron"), "snnstudy.model.ops.neuron"),
    **dict.fromkeys(("exact_current_forward", "exact_voltage_forward", "spikes_from_voltage", "ExactCurrent",
                     "ExactSpikingVoltage"), "snnstudy.model.ops.exact"),
    **dict.fromkeys(("time_major", "time_last_empty", "native_scan", "saved_once"), "snnstudy.model.ops.common"),
}

__all__ = [
    "MAX_DELAY", "MODES", "Q8_MAX", "Q8_MIN", "Q8_STEP", "SPIKE_EPS", "STATE_SCALE", "WEIGHT_SCALE", "quantize_8bit",
    "MeanCenter", "NormLink", "QuantMeanCenter", *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
