"""NIR (Neuromorphic Intermediate Representation) export of an SCNN, and re-import into snnstudy.

NIR describes a network in continuous time; a simulator picks a step ``dt`` and discretizes. The
SLAYER CUBA block is discrete: one step per input time bin. ``export`` writes the continuous-time
parameters whose forward-Euler discretization at the step ``dt`` (graph metadata ``dt``, default
``DEFAULT_DT`` = 1e-4 s, the step snnTorch's ``import_from_nir`` assumes) is that block exactly.
**A consumer must simulate with forward Euler at exactly that dt, one step per input bin.**

Graph (node names are the SCNN's module names), per spiking block ``B``:
``B`` (synapse) -> ``B_lif`` (CubaLIF) -> ``B_delay`` (Delay), between ``input`` and ``output``:

* sum pool (k x k, stride k, weight ``w``): ``Conv2d`` with weight ``w * eye(C)`` per k x k
  window (a channel-diagonal conv), stride k, no padding, zero bias. snnTorch's reader has no
  ``SumPool2d`` (only an average pool) but reads ``Conv2d``; ``load`` also accepts ``SumPool2d``.
* conv: ``Conv2d`` (weight (out, in, k, k), stride 1, padding p, bias = -norm offset);
* flatten: ``Flatten`` (start_dim 0, end_dim -1 on the unbatched (C, H, W): NIR shapes have no
  batch dimension; C, H, W order, as ``blocks.Flatten``);
* dense: ``Affine`` (weight (out, in), bias = -norm offset).

lava CUBA (decays are the lost fraction per step; ``dc`` current, ``dv`` voltage)::

    U[t] = (1 - dc) U[t-1] + z[t];   V[t] = (1 - dv) Vs[t-1] + U[t] - m;   spike iff V >= theta + eps
    Vs = 0 after a spike;  the block outputs the spikes one step later (out[0] = 0)

NIR CubaLIF, forward Euler at step dt::

    I[t] = (1 - dt/tau_syn) I[t-1] + (dt/tau_syn) w_in S[t]
    v[t] = (1 - dt/tau_mem) v[t-1] + (dt/tau_mem) (v_leak + r I[t]);  spike iff v > v_threshold
    v = v_reset = 0 after a spike

so, equating term by term:

* ``tau_syn = dt / dc``, ``w_in = tau_syn / dt = 1 / dc`` (the current gain dt/tau_syn * w_in = 1);
* ``tau_mem = dt / dv``, ``r = tau_mem / dt = 1 / dv`` (so r I enters v with gain 1), ``v_reset = 0``;
* ``v_threshold = threshold + eps`` (float mode; eps = 0.01/4096: equal up to v == threshold
  exactly); exact mode ``int(64 threshold) / 64``: lava's V >= theta + eps on the 1/4096 grid
  is V > theta, what NIR's strict ">" says;
* the mean-only batch norm's offset ``m`` (eval: running mean; exact mode ``q8`` of it):
  ``bias = -m`` on the synapse when ``dc == 1`` (the default: U = z + bias, exact); otherwise a
  bias would accumulate in the current, so it goes into ``v_leak = -m / dv`` (dt/tau_mem *
  v_leak = -m), which snnTorch's reader rejects ("v_leak not supported");
* the 1-step output delay: a ``Delay`` of ``dt`` per neuron (plus ``d * dt`` where the block has
  lava's axonal delay ``d``); dropout is off at inference and is not exported;
* ``dc == 0`` or ``dv == 0`` (an infinite time constant) has no CubaLIF form: ``export`` refuses.

Exact mode writes lava's fixed-point values: decays ``D = round(4096 d)`` as ``dc = D / 4096``
(retained fraction ``(4096 - D) / 4096``), threshold ``int(64 thr) / 64``, weights ``q8(w) =
round(32 w) / 32`` clamped to [-4, 254/64], pool weight ``q8(w)``, norm offset ``q8(mean)``. The
fixed-point truncations (states in 1/4096, shifts toward zero) are not expressible in NIR: a
float simulator of an exact-mode graph differs from lava only by them.

Each CubaLIF node's metadata holds the lava-dl parameters (``current_decay``, ``voltage_decay``,
``threshold``, ``norm_offset``) and the graph's metadata ``dt``, ``mode``, ``tau_grad``,
``scale_grad``; ``load`` uses them when they agree with the NIR fields (so a round trip is bit
exact), and derives everything from the NIR fields for a graph without them.

For consumers without a ``Delay`` node (snnTorch's ``import_from_nir``) ``without_delays`` drops
the delays: every layer then sees its input one step earlier, so its output spikes differ (the
class decision mostly agrees; see docs/interop.md). The fusion network exports as one graph with
two inputs (``event_input``, ``depth_input``): its head's first dense synapse is split into the two
Affines of its event and depth columns, which NIR sums into the same CubaLIF.
"""

from __future__ import annotations

# The export and the import live in nir_export and nir_load; this module keeps the names (and
# documents the mapping) where callers import them.
from .nir_export import DEFAULT_DT, SOURCE, export, to_graph, unsupported, without_delays
from .nir_load import MAX_FILE_BYTES, from_graph, load

__all__ = ["DEFAULT_DT", "MAX_FILE_BYTES", "SOURCE", "export", "from_graph", "load", "to_graph", "unsupported",
           "without_delays"]
