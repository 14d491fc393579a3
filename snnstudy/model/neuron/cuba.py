"""The CUBA LIF neuron with lava-dl SLAYER semantics: its parameters and its layer module.

Time is the last axis: ``(N, C, ..., T)``. The time recurrences (float or lava-exact, see ``MODES``)
run in the kernels of ``snnstudy.model.ops``; this module picks and chains them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from ..ops.common import native_for
from ..ops.exact import ExactCurrent, ExactSpikingVoltage
from ..ops.neuron import FusedNeuron, LeakyIntegrator, SpikingVoltage
from .base import MODES, SPIKE_EPS, STATE_SCALE, WEIGHT_SCALE, quantize_8bit
from .norm import MeanCenter, NormLink, QuantMeanCenter, channel_dims, q8_offset


@dataclass(frozen=True)
class CubaParams:
    """CUBA neuron hyper-parameters in lava-dl conventions (decays are the *lost* fraction).

    ``mode`` picks the numerics (see ``MODES``); every derived constant below already accounts
    for it, so the kernels just read ``retain_current``/``retain_voltage``/``spike_threshold``.
    """

    threshold: float = 1.25
    current_decay: float = 1.0
    voltage_decay: float = 0.3
    tau_grad: float = 0.03
    scale_grad: float = 3.0
    mode: str = "float"

    def __post_init__(self) -> None:
        for name in ("current_decay", "voltage_decay"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if self.threshold <= 0:
            raise ValueError(f"threshold must be > 0, got {self.threshold}")
        if self.tau_grad <= 0:
            raise ValueError(f"tau_grad must be > 0, got {self.tau_grad}")
        if self.mode not in MODES:
            raise ValueError(f"neuron mode must be one of {MODES}, got {self.mode!r}")
        if self.mode == "exact" and int(self.threshold * WEIGHT_SCALE) <= 0:
            raise ValueError(f"threshold {self.threshold} quantizes to 0 in exact mode (step 1/64)")

    @property
    def exact(self) -> bool:
        return self.mode == "exact"

    def layer(self, num_channels: int | None = None, norm: bool = False) -> CubaLIF:
        """One block's neurons (the NeuronParams protocol of snnstudy.model.neuron_models)."""
        return CubaLIF(self, num_channels=num_channels, norm=norm)

    # -- fixed-point constants (exact mode) ---------------------------------------------------
    @property
    def current_decay_int(self) -> int:
        """lava stores ``round(4096 * decay)``; the state keeps ``(4096 - D) / 4096``."""
        return int(round(STATE_SCALE * self.current_decay))

    @property
    def voltage_decay_int(self) -> int:
        return int(round(STATE_SCALE * self.voltage_decay))

    @property
    def threshold_q(self) -> float:
        """Threshold as the neuron uses it: lava truncates it to the 1/64 weight grid."""
        return int(self.threshold * WEIGHT_SCALE) / WEIGHT_SCALE if self.exact else self.threshold

    @property
    def threshold_int(self) -> int:
        """Exact mode spikes iff the integer voltage V (units 1/4096) is ``> threshold_int``:
        ``V / 4096 >= theta + 0.01/4096`` for integer V."""
        return int(self.threshold * WEIGHT_SCALE) * (STATE_SCALE // WEIGHT_SCALE)

    # -- what the kernels use -----------------------------------------------------------------
    @property
    def retain_current(self) -> float:
        """Fraction of the current kept per step; also the backward scan's factor."""
        if self.exact:
            return (STATE_SCALE - self.current_decay_int) / STATE_SCALE
        return 1.0 - self.current_decay

    @property
    def retain_voltage(self) -> float:
        if self.exact:
            return (STATE_SCALE - self.voltage_decay_int) / STATE_SCALE
        return 1.0 - self.voltage_decay

    @property
    def spike_threshold(self) -> float:
        """Comparison level (and surrogate centre): lava's ``theta + eps``."""
        return self.threshold_q + SPIKE_EPS

    @property
    def surrogate_tau(self) -> float:
        """lava scales the surrogate width with the threshold: ``100 * tau_grad * theta``."""
        return 100.0 * self.tau_grad * self.threshold_q

    @property
    def surrogate_scale(self) -> float:
        """lava's ``0.1 * scale_grad`` multiplier."""
        return 0.1 * self.scale_grad


class CubaLIF(nn.Module):
    """CUBA LIF layer: current integrator -> optional mean-only batch norm -> spiking voltage.

    States start at zero on every call (no persistent state; see ``snnstudy.model.stream`` for
    chunked inference). The norm acts on the current, per channel (dim 1), between current and
    voltage, as in lava-dl.

    ``mode`` (default: ``params.mode``) selects float or lava-exact numerics:

    * ``float``: float states, ``v >= theta + eps``, backward factors ``1 - decay``, norm
      subtracts the plain batch mean. Use it for fast training studies.
    * ``exact``: lava-dl 0.6.0 bit for bit: integer states in 1/4096 with truncating shifts,
      decays ``round(4096 d)``, threshold on the 1/64 grid, norm subtracts
      ``q8(mean) = round(32 mean)/32`` (the running mean is kept unquantized, as lava does);
      backward uses the quantized decays. Use it to reproduce SLAYER numbers or for Lava export.
    """

    momentum = 0.1

    def __init__(
        self,
        params: CubaParams,
        num_channels: int | None = None,
        norm: bool = False,
        mode: str | None = None,
    ) -> None:
        super().__init__()
        if mode is not None and mode not in MODES:
            raise NotImplementedError(f"neuron mode {mode!r} is not implemented (have {MODES})")
        if mode is not None and mode != params.mode:
            params = replace(params, mode=mode)
        if norm and num_channels is None:
            raise ValueError("norm=True needs num_channels")
        self.params = params
        self.num_channels = num_channels
        self.norm = bool(norm)
        if self.norm:
            self.register_buffer("running_mean", torch.zeros(int(num_channels)))

    @property
    def mode(self) -> str:
        return self.params.mode

    def extra_repr(self) -> str:
        return f"{self.params}, num_channels={self.num_channels}, norm={self.norm}"

    def current(self, z: torch.Tensor) -> torch.Tensor:
        """Synaptic current. Float mode: identity (no loop, no copy) when current_decay == 1."""
        if self.params.exact:
            return ExactCurrent.apply(z, self.params)
        a = self.params.retain_current
        if a == 0.0:
            return z
        return LeakyIntegrator.apply(z, a)

    def norm_offset(self) -> torch.Tensor:
        """What eval mode subtracts per channel: the running mean (exact mode: ``q8`` of it)."""
        if self.params.exact:
            return quantize_8bit(self.running_mean)
        return self.running_mean

    def normalize(self, u: torch.Tensor) -> torch.Tensor:
        """Mean-only batch norm; gradient flows through the batch mean in training."""
        if not self.norm:
            return u
        if u.shape[1] != self.num_channels:
            raise ValueError(f"expected {self.num_channels} channels, got shape {tuple(u.shape)}")
        if self.training:
            centred, mu = (QuantMeanCenter if self.params.exact else MeanCenter).apply(u)
            with torch.no_grad():
                self.running_mean.mul_(1.0 - self.momentum).add_(
                    mu.to(self.running_mean.dtype), alpha=self.momentum
                )
            return centred
        return u - self.norm_offset().to(u.dtype).view(1, -1, *([1] * (u.dim() - 2)))

    def dynamics(
        self, z: torch.Tensor, delay: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(normalized current, pre-reset voltage, spikes), for inspection and oracle checks."""
        if z.dim() < 3:
            raise ValueError(f"expected (N, C, ..., T), got shape {tuple(z.shape)}")
        u = self.normalize(self.current(z))
        voltage_fn = ExactSpikingVoltage if self.params.exact else SpikingVoltage
        spikes, voltage = voltage_fn.apply(u, self.params, bool(delay))
        return u, voltage, spikes

    def fusable(self, z: torch.Tensor, pool_kernel: int = 0) -> bool:
        """Whether ``forward`` runs the fused C kernels on z (with a following k x k sum pool)."""
        if native_for(z) is None or z.dim() < 3:
            return False
        return not pool_kernel or (z.dim() == 5 and z.shape[2] >= pool_kernel and z.shape[3] >= pool_kernel)

    def forward(self, z: torch.Tensor, delay: bool = False, mask: torch.Tensor | None = None,
                pool: tuple[int, float] | None = None, consume: bool = False,
                link: NormLink | None = None, channels_first: bool = False) -> torch.Tensor:
        """Spikes of z (same shape); ``delay=True`` shifts them one step later (``out[..., 0] = 0``).

        ``mask``: an already scaled dropout mask of shape ``z.shape[:-1]``, multiplied into the
        spikes. ``pool=(k, scale)``: return ``scale`` times the k x k sums of the spikes instead
        (N, C, H/k, W/k, T), what a following sum-pool synapse computes; needs ``fusable(z, k)``.
        ``consume=True``: z is the caller's temporary, used by nothing else; the fused kernel may
        then overwrite it (it holds the voltage saved for backward). ``link``: the zero-skipping
        conv synapse that made z (see ``NormLink``; used with ``consume`` only).
        ``channels_first``: a layout hint (same values): spikes of channels-last neurons are
        written channel-first per step, which a following Flatten reads without a copy.
        With the C kernels the norm, voltage, dropout, delay (and pool) run fused (one pass
        forward, one backward, only the voltage saved), exact mode's current too where its decay
        is 1; otherwise as ``dynamics``."""
        if z.dim() < 3:
            raise ValueError(f"expected (N, C, ..., T), got shape {tuple(z.shape)}")
        lib = native_for(z)
        if pool is not None and not self.fusable(z, pool[0]):
            raise ValueError("pool fusion needs the C kernels and H, W of at least the pool kernel")
        if lib is None:
            spikes = self.dynamics(z, delay)[2]
            return spikes if mask is None else spikes * mask.to(spikes.dtype).unsqueeze(-1)
        p = self.params
        identity = self.identity_current
        if link is not None and not (consume and identity and link.channel_sum is not None
                                     and link.quantized == p.exact):
            link = None
        qcur = p.exact and identity and (not (self.norm and self.training) or link is not None)
        u = z if qcur else self.current(z)
        if self.norm and u.shape[1] != self.num_channels:
            raise ValueError(f"expected {self.num_channels} channels, got shape {tuple(u.shape)}")
        mu = None
        if self.norm and self.training:
            with torch.no_grad():
                mu = (link.channel_sum / link.count).to(u.dtype) if link is not None else \
                    u.detach().mean(dim=channel_dims(u))
        offset, inside, norm_grad = self.norm_terms(mu, u.dtype)
        return FusedNeuron.apply(u, self.params, offset, inside, mask, norm_grad, bool(delay), pool, lib,
                                 bool(consume), qcur, link, bool(channels_first))

    @property
    def identity_current(self) -> bool:
        """The current is z itself (float) or lava's trunc(4096 z) / 4096 (exact): a current decay
        of 1, so the fused kernels need no current pass of their own."""
        p = self.params
        return p.current_decay_int == STATE_SCALE if p.exact else p.retain_current == 0.0

    def norm_terms(self, mu: torch.Tensor | None, dtype: torch.dtype):
        """(offset, inside, norm_grad) of the fused kernels: no norm: (None, None, False); eval:
        the running mean's offset; training: from the batch mean ``mu`` of the current (exact:
        ``clamp(q8(mu))``, gradient where not clamped, as QuantMeanCenter), updating the running
        mean."""
        if not self.norm:
            return None, None, False
        if not self.training:
            return self.norm_offset().detach().to(dtype), None, False
        inside = None
        with torch.no_grad():
            if self.params.exact:
                offset, inside = q8_offset(mu)
            else:
                offset = mu
            self.running_mean.mul_(1.0 - self.momentum).add_(mu.to(self.running_mean.dtype), alpha=self.momentum)
        return offset, inside, True
