"""Streaming inference with persistent state: a sample fed in chunks gives exactly the spikes of
one pass, and every chunk's latency is recorded.

Two engines:

* ``event`` (exact-mode numerics, the default for an exact-mode network): the event-driven
  ``EventSCNN``, whose integer states, rings of delayed spike lists and step counter persist
  between ``feed`` calls. Its spikes equal the dense exact-mode path's.
* ``dense`` (float mode, the default for a float-mode network): the network's own blocks, one
  chunk at a time, with each neuron's current, post-reset voltage and pending delayed spike
  carried to the next chunk. The carried state enters through the same floating-point
  operations as within one pass (``a * state + x`` at the chunk's first step), so the spikes are
  bit-identical to one pass.

Usage::

    stream = StreamingSCNN(net, dt_ms=1.0)
    stream.reset(batch=1)
    for chunk in chunks:              # (N, C, H, W, t) pieces of a sample
        out = stream.feed(chunk)      # (N, n_classes, t) spikes
    stream.latency_report()           # per-chunk ms, p50/p95, real-time factor

    stream.reset(1)                   # or packets of events (x, y, t_us, p), as a camera sends them:
    for packet in packets:            # each one the next 50 steps (50 ms at dt_ms=1)
        out = stream.feed_events(packet, steps=50)
"""

from __future__ import annotations

import statistics
import time

import torch
from torch import nn

from .blocks import Flatten, to_time_major
from .event import EventSCNN
from .neuron import SpikingVoltage
from .ops.common import native_for as _native_for


def _carry_in(x0: torch.Tensor, state: torch.Tensor, a: float, lib) -> torch.Tensor:
    """First step of a chunk with the carried state, exactly as the dense kernels compute it:
    native ``(T)a * state + x`` (product rounded, then the add); torch ``x + a * state``."""
    if lib is not None:
        return torch.mul(state, a).add_(x0) if a != 0.0 else x0.clone()
    return torch.add(x0, state, alpha=a)


class _FloatNeuronState:
    """Carried state of one float-mode block: current, post-reset voltage, last undelayed spike."""

    def __init__(self) -> None:
        self.current = None
        self.voltage = None
        self.pending = None

    def run(self, neuron, z: torch.Tensor) -> torch.Tensor:
        """Delayed spikes of ``neuron`` for this chunk of synaptic input z (N, ..., t)."""
        params = neuron.params
        lib = _native_for(z)
        # current integrator (identity when current_decay == 1)
        a_c = params.retain_current
        if a_c != 0.0:
            if self.current is None:
                cur = neuron.current(z)
            else:
                z = z.clone()
                z[..., 0] = _carry_in(z[..., 0], self.current, a_c, lib)
                cur = neuron.current(z)  # same scan: y[0] = x[0] (the carried term is inside x[0])
            self.current = cur[..., -1].clone()
        else:
            cur = z
        u = neuron.normalize(cur)
        a_v = params.retain_voltage
        if self.voltage is not None:
            u = u.clone()
            u[..., 0] = _carry_in(u[..., 0], self.voltage, a_v, lib)
        spikes, v = SpikingVoltage.apply(u, params, False)
        last = v[..., -1]
        self.voltage = last * (last < params.spike_threshold).to(last.dtype)
        out = torch.empty_like(spikes)
        out[..., 1:] = spikes[..., :-1]
        out[..., 0] = 0 if self.pending is None else self.pending
        self.pending = spikes[..., -1].clone()
        return out


class StreamingSCNN:
    """Chunked, stateful inference of an ``SCNN`` (eval mode) with per-chunk latency."""

    def __init__(self, net: nn.Module, engine: str | None = None, dt_ms: float = 1.0,
                 threads: int | None = None) -> None:
        if engine is None:
            engine = "event" if net.params.exact else "dense"
        if engine not in ("event", "dense"):
            raise ValueError(f"engine must be 'event' or 'dense', got {engine!r}")
        if engine == "dense" and net.params.exact:
            raise ValueError("exact-mode streaming runs on the event engine (engine='event')")
        self.engine = engine
        self.net = net.eval()
        self.dt_ms = float(dt_ms)
        self._event = EventSCNN(net, threads=threads) if engine == "event" else None
        blocks = [*net.features.children(), *net.head.children()]
        if engine == "dense" and any(getattr(b, "delay", None) is not None for b in blocks):
            raise NotImplementedError("streaming does not support axonal delays")
        self._blocks = blocks
        self.reset(0)

    def reset(self, batch: int = 0) -> None:
        """Forget all state (and the latency record); the next chunk starts a new sample."""
        self.batch = int(batch)
        self.steps_done = 0
        self.latencies_ms: list[float] = []
        self.chunk_steps: list[int] = []
        self._t_next_us = 0
        if self._event is not None:
            self._event.reset(self.batch)
        self._states = [None if isinstance(b, Flatten) else _FloatNeuronState() for b in self._blocks]

    def feed(self, chunk: torch.Tensor) -> torch.Tensor:
        """Spikes (N, n_classes, t) of the next t steps; the latency of this call is recorded."""
        if chunk.dim() != 5:
            raise ValueError(f"expected a chunk (N, C, H, W, t), got {tuple(chunk.shape)}")
        if self.steps_done and chunk.shape[0] != self.batch:
            raise ValueError(f"batch changed from {self.batch} to {chunk.shape[0]} mid-stream; call reset")
        if not self.steps_done:
            self.reset(chunk.shape[0])
        if chunk.shape[-1] == 0:  # an empty chunk: nothing to run or time
            if tuple(chunk.shape[1:4]) != tuple(self.net.in_shape):
                raise ValueError(f"expected input (N, {tuple(self.net.in_shape)}, t), got {tuple(chunk.shape)}")
            return torch.zeros(chunk.shape[0], self.net.n_classes, 0)
        t0 = time.perf_counter()
        if self._event is not None:
            out = self._event.feed(chunk)
        else:
            out = self._dense_chunk(chunk)
        self.latencies_ms.append(1000.0 * (time.perf_counter() - t0))
        self.chunk_steps.append(int(chunk.shape[-1]))
        self.steps_done += int(chunk.shape[-1])
        return out

    def feed_events(self, events, steps: int, t0_us: int | None = None, sensor_size=None,
                    accumulate: str = "binary") -> torch.Tensor:
        """Spikes (1, n_classes, steps) of the next ``steps`` steps of one sample from a packet of
        events (x, y, t in microseconds, p: as a camera driver or a bag delivers them), binned on
        the fly by the event engine at ``dt_ms``. The packet's window starts at ``t0_us`` (default:
        where the last one ended, the first at 0); events outside it are not used. The latency of
        this call, binning included, is recorded."""
        if self._event is None:
            raise ValueError("event packets run on the event engine (an exact-mode network, engine='event')")
        dt_us = self.dt_ms * 1000.0
        if dt_us != int(dt_us) or dt_us < 1:
            raise ValueError(f"event packets need a whole number of microseconds per step, got dt_ms={self.dt_ms}")
        if not self.steps_done:
            self.reset(1)
            self._t_next_us = 0
        if self.batch != 1:
            raise ValueError(f"event packets are one sample, but the stream holds {self.batch}; call reset")
        start = self._t_next_us if t0_us is None else int(t0_us)
        t0 = time.perf_counter()
        out = self._event.feed_events(events, steps, int(dt_us), start, sensor_size, accumulate)
        self.latencies_ms.append(1000.0 * (time.perf_counter() - t0))
        self.chunk_steps.append(int(steps))
        self.steps_done += int(steps)
        self._t_next_us = start + int(steps) * int(dt_us)
        return out

    @torch.no_grad()
    def _dense_chunk(self, chunk: torch.Tensor) -> torch.Tensor:
        net = self.net
        if tuple(chunk.shape[1:4]) != tuple(net.in_shape):
            raise ValueError(f"expected input (N, {net.in_shape}, t), got {tuple(chunk.shape)}")
        x = to_time_major(chunk, net._dtype())
        for block, state in zip(self._blocks, self._states, strict=True):
            x = block(x) if state is None else state.run(block.neuron, block.synapse(x))
        return x

    def run(self, x: torch.Tensor, chunk_steps: int) -> torch.Tensor:
        """Feed a whole sample in chunks of ``chunk_steps`` (from a fresh state); all spikes."""
        self.reset(x.shape[0])
        outs = [self.feed(x[..., a : a + chunk_steps]) for a in range(0, x.shape[-1], chunk_steps)]
        return torch.cat(outs, dim=-1)

    def latency_report(self) -> dict:
        """Per-chunk latency: list, median, p95, max (ms) and the real-time factor (chunk duration
        at ``dt_ms`` per step / time to compute it; > 1 is faster than real time)."""
        lat = self.latencies_ms
        if not lat:
            return {"chunks": 0}
        ordered = sorted(lat)
        p95 = ordered[min(len(ordered) - 1, int(round(0.95 * (len(ordered) - 1))))]
        total_ms = sum(lat)
        return {
            "chunks": len(lat),
            "chunk_ms": [round(v, 3) for v in lat],
            "median_chunk_ms": statistics.median(lat),
            "p95_chunk_ms": p95,
            "max_chunk_ms": ordered[-1],
            "steps": sum(self.chunk_steps),
            "realtime_factor": sum(self.chunk_steps) * self.dt_ms / total_ms if total_ms > 0 else float("inf"),
        }
