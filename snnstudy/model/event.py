"""Event-driven inference of an SCNN: only active inputs touch their fan-out.

The engine runs lava-dl's exact (fixed-point) CUBA numerics with integer arithmetic, so the
order in which spikes are accumulated cannot change a single bit: its spikes are exactly those
of the dense path of the same network in exact mode (``as_exact(net)(x)`` in eval mode; the
tests check this spike for spike). A float-mode network is run with its exact-mode numerics.

Per step and layer it scatters the weight rows of the previous layer's spikes (a sum-pool input
pixel adds to one neuron, a conv input to ``k*k*out_c``, a dense input to ``out``), then updates
every neuron of the layer (current, norm offset as a bias, voltage, threshold, hard reset).
Because every block emits with lava's 1-step delay, the layers of one step are independent; with
fewer samples than threads they run in parallel as a pipeline of stages. A first layer that is a
sum pool on the raw input depends on nothing but the input, so the C kernel runs it for all of a
call's steps before the others (one pass over the dense input, its spikes kept as a bitmap).

State persists across calls (``feed``), so a sample fed in chunks gives exactly the spikes of one
pass; ``reset`` (or ``__call__``) starts from zero. Two back ends compute the same values:

* the C kernel ``snn_event_run`` of ``snnstudy.model.native`` (int32 states, OpenMP), and
* a pure-torch fallback (int64 states, ``index_add_`` of precomputed fan-out tables), used when
  no C compiler is available or ``SNNSTUDY_NATIVE=0``.

The network's layers and the tables both back ends read are built in ``snnstudy.model.event_layers``.
"""

from __future__ import annotations

import copy
import ctypes
import os
from dataclasses import replace

import torch
from torch import nn

# looked up here at run time (not through event_layers), so a test can patch event._input_bound
from .event_layers import _fan_table, _input_bound, _input_map, _layers_of, _scatter_torch, _weights_c
from .neuron import STATE_SCALE, WEIGHT_SCALE, CubaParams

_TYPES = {"pool": 0, "conv": 1, "dense": 2}


def as_exact(net: nn.Module) -> nn.Module:
    """A deep copy of ``net`` whose every neuron uses lava-exact numerics (weights shared by value)."""
    twin = copy.deepcopy(net)
    for mod in twin.modules():
        params = getattr(mod, "params", None)
        if isinstance(params, CubaParams):
            mod.params = replace(params, mode="exact")
    return twin


def _threads(requested: int | None) -> int:
    if requested:
        return int(requested)
    return max(1, torch.get_num_threads())


class EventSCNN:
    """Event-driven, stateful exact-mode inference of an ``SCNN`` (its current weights and norm
    statistics are copied at construction).

    ``engine(x)`` resets and runs a whole sample; ``engine.feed(chunk)`` continues from the state
    left by the previous call. Input (N, C, H, W, T) spike counts (any integer or 0/1 float
    dtype, values 0..255); output float spikes (N, n_classes, T).
    """

    #: spike lists buffered between pipeline stages (how far one stage may run ahead)
    RING = 64
    #: input spike rate per input and step assumed for a layer until a run has measured it
    DEFAULT_RATE = 0.1

    def __init__(self, net: nn.Module, threads: int | None = None, backend: str = "auto") -> None:
        if backend not in ("auto", "native", "torch"):
            raise ValueError(f"backend must be auto, native or torch, got {backend!r}")
        self.in_shape = tuple(net.in_shape)
        self.layers = _layers_of(net)
        self.n_classes = self.layers[-1].out_shape[0]
        self.threads = _threads(threads)
        lib = None
        if backend != "torch":
            from . import native

            lib = native.lib()
            if lib is None and backend == "native":
                raise RuntimeError("the native kernel library is unavailable (no C compiler or SNNSTUDY_NATIVE=0)")
        self._lib = lib
        self.batch = 0
        self.steps_done = 0
        self._tables = None
        self._maps = None
        self._weights = None
        self._narrow = None
        if lib is None:
            self._tables = [_fan_table(layer) for layer in self.layers]
        self._assign_owners()

    def _isa(self) -> str:
        if self._lib is None:
            return "none"
        from . import native

        return native.isa()

    @property
    def backend(self) -> str:
        return "native" if self._lib is not None else "torch"

    def _assign_owners(self, rates: list[float] | None = None) -> None:
        """Contiguous pipeline stages (one thread each, used when batch < threads) that minimise
        the largest stage's estimated work at the layers' input spike ``rates`` (default
        ``DEFAULT_RATE``); the last layer of a stage feeds the next stage through a ring of
        ``RING`` spike lists, every other layer through 2."""
        rates = rates or [self.DEFAULT_RATE] * len(self.layers)
        isa = self._isa()
        costs = [layer.cost(rate, isa) for layer, rate in zip(self.layers, rates, strict=True)]
        n, k = len(costs), min(self.threads, len(costs))
        best: dict = {}

        def solve(i: int, parts: int):  # (max stage cost, cut points) for layers i.. in `parts` stages
            if (i, parts) in best:
                return best[i, parts]
            if parts == 1:
                result = (sum(costs[i:]), [])
            else:
                result = None
                for j in range(i + 1, n - parts + 2):
                    sub, cuts = solve(j, parts - 1)
                    cand = (max(sum(costs[i:j]), sub), [j, *cuts])
                    if result is None or cand[0] < result[0]:
                        result = cand
            best[i, parts] = result
            return result

        cuts = solve(0, k)[1] if k > 1 else []
        self._stage = [sum(1 for c in cuts if c <= i) for i in range(n)]
        self._ring = [self.RING if (i + 1 in cuts) else 2 for i in range(n)]

    # -- state -------------------------------------------------------------------------------
    def measured_rates(self) -> list[float] | None:
        """Each layer's input spike rate (per input and step) since the last reset, from the
        spike counts; the raw input's is not counted (``DEFAULT_RATE``). None before a run."""
        if not self.steps_done or not self.batch:
            return None
        per = self.steps_done * self.batch
        return [self.DEFAULT_RATE] + [st_count / (per * layer.n_out) for st_count, layer in
                                      zip(self.spike_counts()[:-1], self.layers[:-1], strict=True)]

    def reset(self, batch: int) -> None:
        """Zero all states for ``batch`` samples. The C engine first re-balances its pipeline
        stages at the spike rates of the run just ended (spikes do not depend on the stages)."""
        rates = self.measured_rates() if self._lib is not None else None
        if rates is not None:
            stages = (self._stage, self._ring)
            self._assign_owners(rates)
            if (self._stage, self._ring) != stages:
                self.state = []  # ring sizes changed: allocate anew
        if self._lib is not None and getattr(self, "state", None) and int(batch) == self.batch:
            for st in self.state:  # same shapes: zero in place (fresh pages would fault in again)
                for t in st.values():
                    t.zero_()
            self.steps_done = 0
            return
        self.batch = int(batch)
        self.steps_done = 0
        b = self.batch
        self.state = []
        for layer, ring in zip(self.layers, self._ring, strict=True):
            n = layer.n_out
            if self._lib is not None:
                st = dict(acc=torch.zeros(b, n, dtype=torch.int32), u=torch.zeros(b, n, dtype=torch.int32),
                          v=torch.zeros(b, n, dtype=torch.int32), spk=torch.zeros(b, ring, n, dtype=torch.int32),
                          nspk=torch.zeros(b, ring, dtype=torch.int64), count=torch.zeros(b, dtype=torch.int64))
            else:
                st = dict(u=torch.zeros(b, n, dtype=torch.int64), v=torch.zeros(b, n, dtype=torch.int64),
                          spikes=torch.zeros(b, n, dtype=torch.bool), count=torch.zeros(b, dtype=torch.int64))
            self.state.append(st)
        if self._lib is not None:
            from .native import Layer

            self._structs = (Layer * len(self.layers))()
            self._bias_full = [layer.bias.repeat(layer.n_out // layer.out_shape[0]).contiguous()
                               for layer in self.layers]
            if self._maps is None:
                self._maps = [_input_map(layer) for layer in self.layers]
                self._narrow = [i > 0 and _input_bound(layer) < 2**15 for i, layer in enumerate(self.layers)]
                self._weights = [_weights_c(layer, narrow) for layer, narrow in zip(self.layers, self._narrow, strict=True)]
            for i, (s, layer, st, stage, ring, bias) in enumerate(zip(
                    self._structs, self.layers, self.state, self._stage, self._ring, self._bias_full, strict=True)):
                (s.in_c, s.in_h, s.in_w), (s.out_c, s.out_h, s.out_w) = layer.in_shape, layer.out_shape
                s.type, s.k, s.pad = _TYPES[layer.kind], layer.k, layer.pad
                s.keep_c, s.keep_v, s.theta = layer.keep_c, layer.keep_v, layer.theta
                s.stage, s.in_cf, s.ring = stage, int(layer.in_cf), ring
                s.pool_w = int(layer.weight[0]) if layer.kind == "pool" else 0
                s.acc16 = int(self._narrow[i])
                s.w, s.bias = self._weights[i].data_ptr(), bias.data_ptr()
                s.map = None if self._maps[i] is None else self._maps[i].data_ptr()
                for name in ("acc", "u", "v", "spk", "nspk", "count"):
                    setattr(s, name, st[name].data_ptr())

    def spike_counts(self) -> list[int]:
        """Spikes emitted by each layer since the last reset, summed over the batch."""
        return [int(st["count"].sum()) for st in self.state]

    # -- running -----------------------------------------------------------------------------
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        self.reset(x.shape[0])
        return self.feed(x)

    def feed(self, x: torch.Tensor) -> torch.Tensor:
        """Run the next ``T`` steps of the current samples (state carried from the last call)."""
        if x.dim() != 5 or tuple(x.shape[1:4]) != self.in_shape:
            raise ValueError(f"expected input (N, {self.in_shape}, T), got {tuple(x.shape)}")
        if x.shape[0] != self.batch:
            if self.steps_done:
                raise ValueError(f"batch changed from {self.batch} to {x.shape[0]} mid-stream; call reset")
            self.reset(x.shape[0])
        x = x.detach().cpu()
        if x.dtype != torch.uint8:
            if x.is_floating_point() and bool(((x != x.round()) | (x < 0) | (x > 255)).any()):
                raise ValueError("event input must be integer spike counts in 0..255")
            x = x.to(torch.uint8)
        x = x.contiguous()
        if x.shape[0] == 0 or x.shape[-1] == 0:  # nothing to run; the state stays as it is
            return torch.zeros(x.shape[0], self.n_classes, x.shape[-1], dtype=torch.float32)
        out = self._run_native(x) if self._lib is not None else self._run_torch(x)
        self.steps_done += x.shape[-1]
        return out

    def run_events(self, events, steps: int, dt_us: int, t0_us: int = 0, sensor_size=None,
                   accumulate: str = "binary") -> torch.Tensor:
        """One sample given as an event list, as a camera or a reader delivers it; see
        :meth:`feed_events`. Returns spikes (1, n_classes, steps)."""
        self.reset(1)
        return self.feed_events(events, steps, dt_us, t0_us, sensor_size, accumulate)

    def feed_events(self, events, steps: int, dt_us: int, t0_us: int = 0, sensor_size=None,
                    accumulate: str = "binary") -> torch.Tensor:
        """The next ``steps`` steps of one sample (state carried, like :meth:`feed`) from the
        events with ``t0_us <= t < t0_us + steps * dt_us``: binned on the fly into the engine's
        input, channel 1 for ``p > 0``, coordinates scaled from ``sensor_size`` (width, height;
        default the input's) as the encoder does. ``binary`` keeps one spike per input and step,
        ``count`` their counts. The spikes equal :meth:`feed` on the dense tensor
        ``snnstudy.encoding.events_to_spikes`` makes of the same events.

        ``events``: a structured array with fields x, y, t (microseconds), p (the readers'
        ``EVENT_DTYPE``), or a mapping with ``x``, ``y``, ``t_us`` (or ``t``) and ``p`` arrays.
        Sorted by time is fastest (unsorted lists are sorted first)."""
        import numpy as np

        steps, dt_us, t0_us = int(steps), int(dt_us), int(t0_us)
        if steps < 0 or dt_us < 1:
            raise ValueError(f"steps must be >= 0 and dt_us >= 1, got steps={steps}, dt_us={dt_us}")
        if accumulate not in ("binary", "count"):
            raise ValueError(f"accumulate must be binary or count, got {accumulate!r}")
        if self.in_shape[0] != 2:
            raise ValueError(f"an event list feeds a 2-channel (OFF, ON) input; this network takes {self.in_shape}")
        if self.batch != 1:
            if self.steps_done:
                raise ValueError(f"an event list is one sample, but the stream holds {self.batch}; call reset")
            self.reset(1)
        records = _event_records(events)
        sensor_w, sensor_h = (self.in_shape[2], self.in_shape[1]) if sensor_size is None else (int(v) for v in sensor_size)
        if steps == 0:
            return torch.zeros(1, self.n_classes, 0, dtype=torch.float32)
        if self._lib is None:
            from snnstudy.encoding import events_to_spikes

            dense = events_to_spikes(records, (sensor_w, sensor_h), (self.in_shape[2], self.in_shape[1]),
                                     dt_us / 1000.0, steps * dt_us / 1000.0, t0_us, accumulate)
            x = torch.from_numpy(np.minimum(dense, 255)).to(torch.uint8)[None]
            return self.feed(x[..., :steps])
        out = torch.zeros(1, self.n_classes, steps, dtype=torch.float32)
        for _ in range(2):  # once more, sorted, if the records are not in time order
            from .native import EventList

            lst = EventList(records.ctypes.data, records.size, records.dtype.itemsize,
                            *(records.dtype.fields[f][1] for f in ("x", "y", "t", "p")),
                            t0_us, dt_us, sensor_w, sensor_h, int(accumulate == "binary"))
            used = self._lib.snn_event_run_list(ctypes.cast(self._structs, ctypes.c_void_p), len(self.layers),
                                                ctypes.byref(lst), steps, self.steps_done, out.data_ptr(),
                                                self.threads)
            if used == -2:
                raise ValueError(f"event coordinates outside the sensor: x must be < {sensor_w} and y < {sensor_h} "
                                 f"(sensor_size (width, height) = ({sensor_w}, {sensor_h}))")
            if used >= 0:
                break
            records = records[np.argsort(records["t"], kind="stable")]
        self.steps_done += steps
        return out

    def _run_native(self, x: torch.Tensor) -> torch.Tensor:
        n, steps = x.shape[0], x.shape[-1]
        out = torch.zeros(n, self.n_classes, steps, dtype=torch.float32)
        n_in = x[0, ..., 0].numel()
        layers = ctypes.cast(self._structs, ctypes.c_void_p)
        self._lib.snn_event_run(layers, len(self.layers), x.data_ptr(), n, steps, n_in, self.steps_done,
                                out.data_ptr(), self.threads)
        return out

    def _run_torch(self, x: torch.Tensor) -> torch.Tensor:
        n, steps = x.shape[0], x.shape[-1]
        frames = x.reshape(n, -1, steps)
        out = torch.zeros(n, self.n_classes, steps, dtype=torch.float32)
        for t in range(steps):
            out[:, :, t] = self.state[-1]["spikes"].float()
            # every layer reads its input's spikes of the step before: take them all first
            inputs = [frames[:, :, t].to(torch.int64)] + [st["spikes"].clone() for st in self.state[:-1]]
            for layer, table, st, inp in zip(self.layers, self._tables, self.state, inputs, strict=True):
                acc = _scatter_torch(layer, table, inp, n)
                cur = acc * (STATE_SCALE // (WEIGHT_SCALE // 2))
                if layer.keep_c:
                    cur = cur + torch.div(st["u"] * layer.keep_c, STATE_SCALE, rounding_mode="trunc")
                st["u"] = cur
                volt = cur - layer.bias.to(torch.int64).repeat(layer.n_out // layer.out_shape[0])
                volt = volt + torch.div(st["v"] * layer.keep_v, STATE_SCALE, rounding_mode="trunc")
                fire = volt > layer.theta
                st["v"] = volt.masked_fill(fire, 0)
                st["spikes"] = fire
                st["count"] += fire.sum(dim=1)
        return out


def _event_records(events):
    """``events`` as a contiguous array of records whose x, y, t, p have the readers' types
    (EVENT_DTYPE's; any field order, offsets or padding): no copy if it is one."""
    import numpy as np

    from snnstudy.data.types import EVENT_DTYPE

    if isinstance(events, np.ndarray) and events.dtype.names is not None and all(
            k in events.dtype.names and events.dtype.fields[k][0] == EVENT_DTYPE.fields[k][0] for k in ("x", "y", "t", "p")):
        return np.ascontiguousarray(events.reshape(-1))
    names = getattr(getattr(events, "dtype", None), "names", None)
    if names is not None:
        fields = {k: events[k] for k in ("x", "y", "t", "p") if k in names}
    elif hasattr(events, "keys"):
        fields = {k: events[k] for k in ("x", "y", "p") if k in events}
        if "t_us" in events or "t" in events:
            fields["t"] = events["t_us"] if "t_us" in events else events["t"]
    else:
        raise TypeError(f"events must be a structured array (x, y, t, p) or a mapping of arrays, got "
                        f"{type(events).__name__}")
    missing = [k for k in ("x", "y", "t", "p") if k not in fields]
    if missing:
        raise ValueError(f"events lack field(s) {', '.join(missing)} (need x, y, t or t_us, p)")
    arrays = {k: np.asarray(v).reshape(-1) for k, v in fields.items()}
    n = {v.size for v in arrays.values()}
    if len(n) != 1:
        raise ValueError(f"event fields differ in length: {({k: v.size for k, v in arrays.items()})}")
    for k in ("x", "y"):
        if arrays[k].size and arrays[k].min() < 0:
            raise ValueError(f"event field {k} holds negative values")
    out = np.empty(n.pop(), dtype=EVENT_DTYPE)
    for k, v in arrays.items():
        out[k] = v if k != "p" else (v > 0)
    return out


def native_available() -> bool:
    if os.environ.get("SNNSTUDY_NATIVE", "1") == "0":
        return False
    from . import native

    return native.lib() is not None
