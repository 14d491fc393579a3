"""lava-dl's numeric conventions, shared by the neuron, the synapses, the kernels and the exporters.

A leaf (torch only): the kernels in ``snnstudy.model.ops`` import it, so it must not import them.
"""

from __future__ import annotations

import torch

#: lava's spike threshold offset (``0.01 / 4096``). Float mode INCLUDES it, so a voltage exactly
#: at ``threshold`` does not spike, as in lava; the surrogate is centred on ``threshold + eps``.
SPIKE_EPS = 0.01 / 4096

#: ``float``: float states, raw weights -- differentiable-friendly, fastest, for training studies.
#: ``exact``: lava-dl 0.6.0's fixed-point CPU numerics bit for bit (integer states in 1/4096,
#: integer decays, 8-bit weights and norm mean) -- for reproducing SLAYER results and for
#: networks meant for Loihi/Lava export. The two differ only by these roundings.
MODES = ("float", "exact")

#: Fixed-point scales of lava-dl's CUBA neuron: states and decays in 1/4096, weights in 1/64.
STATE_SCALE = 4096
WEIGHT_SCALE = 64
#: lava's axonal delay limit (steps).
MAX_DELAY = 62

#: lava's 8-bit quantizer (weights and the norm mean): step 2/64, range [-256, 254]/64.
Q8_STEP = 2.0 / WEIGHT_SCALE
Q8_MIN, Q8_MAX = -256.0 / WEIGHT_SCALE, 254.0 / WEIGHT_SCALE


def quantize_8bit(x: torch.Tensor) -> torch.Tensor:
    """``clamp(round(32 x) / 32, -4, 254/64)``: straight-through rounding, zero gradient where
    the rounded value is clamped (torch.round is half-to-even, as in lava)."""
    rounded = x + (torch.round(x / Q8_STEP) * Q8_STEP - x).detach()
    return rounded.clamp(Q8_MIN, Q8_MAX)
