"""Fused CPU kernels, in C: the ``csrc/*.c`` files of :data:`SOURCES` (interface: ``csrc/kernels.h``),
compiled together into one library on first use by :mod:`snnstudy.cbuild` and loaded via ctypes.

Why C and not a torch extension: it needs no torch headers, no compiler at install time, and no
new dependency. Where no compiler is found, the build fails (logged; an error under
``SNNSTUDY_REQUIRE_NATIVE=1``) or ``SNNSTUDY_NATIVE=0``, ``lib()`` returns None and callers fall
back to their pure-torch paths, which compute the same values (tests check both).

The kernels take raw pointers to contiguous tensors, and every OpenMP one the thread count to
use (torch's, ``torch.get_num_threads()``, which a study's workers set to cores // workers):

* ``float_voltage_fwd``, ``exact_*_fwd``, ``scan``, ``neuron_fwd`` / ``neuron_bwd`` (``neuron.c``):
  the neuron time recurrences of the dense path, one call per layer instead of several torch ops
  per time step; memory is (N, T, M) time-major, samples run in parallel (OpenMP).
* ``input_pool`` (``pool.c``): the sum pool on the raw uint8 input.
* ``spike_stats`` (``spike_stats.c``), ``spike_conv_*`` (``conv.c``) / ``spike_linear_*``
  (``linear.c``): synapses (forward and weight gradient) that skip the zero inputs, for spike
  trains after the first spiking layer; ``conv_neuron_*`` (``conv.c``): such a conv fused with the
  neuron (and sum pool) after it.
* ``snn_event_run`` / ``snn_event_run_list``: the event-driven exact-mode network (see
  ``snnstudy.model.event``), in ``event_layers.c`` (one layer's step), ``event_layer0.c`` (the
  input pool run ahead), ``event_run.c`` (samples and pipeline stages) and ``event_list.c``
  (event-list input).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

from snnstudy import cbuild

#: every C file of the library (each compiles on its own; the cache key covers them all and the
#: headers beside them)
SOURCES = tuple(Path(__file__).with_name("csrc") / name for name in (
    "isa.c", "neuron.c", "pool.c", "spike_stats.c", "conv.c", "linear.c",
    "event_layers.c", "event_avx2.c", "event_layer0.c", "event_run.c", "event_list.c"))
#: -ffp-contract=off keeps float results identical to the torch fallback (no fused multiply-add).
_FLAGS = ("-O3", "-ffp-contract=off", "-fno-trapping-math", "-fopenmp")

_LIB = None
_TRIED = False
_LEVEL: str | None = None


def lib():
    """The loaded kernel library, or None (SNNSTUDY_NATIVE=0, or it cannot be built: logged).

    It is the build for the best vector level this CPU has, or the one ``SNNSTUDY_ISA`` forces
    (:func:`snnstudy.cbuild.isa_level`); :func:`isa` names it."""
    global _LIB, _TRIED, _LEVEL
    if _TRIED:
        return _LIB
    level = cbuild.isa_level() if cbuild.enabled() else None
    handle = load_level(level) if level is not None else None
    _TRIED = True  # not before: under SNNSTUDY_REQUIRE_NATIVE=1 every call raises again
    if handle is not None:
        _LIB, _LEVEL = handle, level
    return _LIB


def load_level(level: str):
    """The kernel library built for the vector level ``level`` (None where it cannot be built)."""
    handle = cbuild.load(f"snnstudy_native_{level}", SOURCES, _FLAGS + cbuild.isa_flags(level),
                         fallback="the pure-torch path")
    if handle is not None:
        _declare(handle)
        built = handle.snn_isa()
        if built != list(cbuild.ISA_LEVELS).index(level):
            raise cbuild.NativeBuildError(f"the {level} kernel library reports level {built}")
    return handle


def isa() -> str:
    """The vector level of the loaded kernels, or ``none`` (the pure-torch path)."""
    return _LEVEL if lib() is not None else "none"


def _declare(h) -> None:
    p, i64, f64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double, ctypes.c_int
    for suf in ("f32", "f64"):
        getattr(h, f"float_voltage_fwd_{suf}").argtypes = [p, p, p, i64, i64, i64, f64, f64, i32, i64]
        getattr(h, f"float_voltage_bwd_{suf}").argtypes = [p, p, p, i64, i64, i64, f64, f64, f64, f64, i32, i64]
        getattr(h, f"scan_{suf}").argtypes = [p, p, i64, i64, i64, f64, i32, i64]
        getattr(h, f"exact_current_fwd_{suf}").argtypes = [p, p, i64, i64, i64, i64, i64]
        getattr(h, f"exact_voltage_fwd_{suf}").argtypes = [p, p, p, i64, i64, i64, i64, i64, i32, i64]
        getattr(h, f"neuron_fwd_{suf}").argtypes = [p, p, p, p, p, i64, i64, i64, i64, i64, i32, f64, f64, i64,
                                                   i64, i32, i64, i64, i64, f64, i32, i32, i32, i64]
        getattr(h, f"neuron_bwd_{suf}").argtypes = [p, p, p, p, i64, i64, i64, i64, i64, f64, f64, f64, f64, i32,
                                                   i32, p, i64, i64, i64, f64, i32, p, i32, i64]
    for suf in ("f32", "f64"):
        getattr(h, f"input_pool_{suf}").argtypes = [p, p, i64, i64, i64, i64, i64, i64, f64, i32, i64]
        getattr(h, f"spike_conv_fwd_{suf}").argtypes = [p, p, p, i64, i64, i64, i64, i64, i64, i64, i32, p, i32,
                                                       i64]
        getattr(h, f"spike_conv_wgrad_{suf}").argtypes = [p, p, p, i64, i64, i64, i64, i64, i64, i64, i32, p,
                                                         p, i64]
        getattr(h, f"spike_linear_fwd_{suf}").argtypes = [p, p, p, i64, i64, i64, i64]
        getattr(h, f"spike_linear_wgrad_{suf}").argtypes = [p, p, p, i64, i64, i64, p, i64]
        getattr(h, f"spike_stats_{suf}").argtypes = [p, i64, i64, p, p, p, i64]
        getattr(h, f"conv_neuron_bwd_wgrad_{suf}").argtypes = [p, p, p, p, p, p, p, p, p, i64, i64, i64, i64, i64,
                                                              i64, i64, i64, i32, f64, f64, f64, f64, i64, f64, i64]
        getattr(h, f"conv_neuron_fwd_{suf}").argtypes = [p, p, i64, i64, i64, i64, i64, i64, i64, i64, i32, p, p, p,
                                                        p, i32, f64, f64, i64, i64, i32, i64, f64, i32, i64]
    h.snn_event_run.argtypes = [p, i64, p, i64, i64, i64, i64, p, i64]
    h.snn_event_run_list.argtypes = [p, i64, p, i64, i64, p, i64]
    h.snn_event_run_list.restype = i64
    h.snn_isa.argtypes = []
    h.snn_isa.restype = i32


class Layer(ctypes.Structure):
    """Mirror of the C ``layer_t`` (``csrc/kernels.h``)."""

    _fields_ = [(name, ctypes.c_int64) for name in (
        "type", "in_c", "in_h", "in_w", "out_c", "out_h", "out_w", "k", "pad", "keep_c", "keep_v", "theta",
        "stage", "in_cf", "ring", "pool_w", "acc16")] + [
        (name, ctypes.c_void_p) for name in ("w", "map", "bias", "acc", "u", "v", "spk", "nspk", "count")]


class EventList(ctypes.Structure):
    """Mirror of the C ``ev_list_t`` (``csrc/kernels.h``)."""

    _fields_ = [("base", ctypes.c_void_p)] + [(name, ctypes.c_int64) for name in (
        "n", "stride", "off_x", "off_y", "off_t", "off_p", "t0_us", "dt_us", "sensor_w", "sensor_h", "binary")]
