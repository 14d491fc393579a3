"""lava-dl's SpikeRate loss and rate classifier."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def predict(spikes: torch.Tensor) -> torch.Tensor:
    """Class with the highest mean output rate; spikes (N, K, T) -> (N,) long."""
    return spikes.mean(dim=-1).argmax(dim=1)


def causal_window_rate(spikes: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over the last ``window`` steps at every step, zeros before t = 0 (no renormalisation)."""
    csum = spikes.cumsum(dim=-1)
    lagged = F.pad(csum[..., :-window], (window, 0)) if window < spikes.shape[-1] else torch.zeros_like(csum)
    return (csum - lagged) / window


class SpikeRate(nn.Module):
    """Squared error between output rates and target rates, summed over batch and classes.

    Targets: ``true_rate`` for the labelled class, ``false_rate`` for the others. With a moving
    window the rate is a causal windowed mean per step and the error is summed over time too.
    """

    def __init__(
        self, true_rate: float = 0.2, false_rate: float = 0.03, moving_window: int | None = None
    ) -> None:
        super().__init__()
        if moving_window is not None and int(moving_window) < 1:
            raise ValueError(f"moving_window must be >= 1, got {moving_window}")
        self.true_rate = float(true_rate)
        self.false_rate = float(false_rate)
        self.moving_window = None if moving_window is None else int(moving_window)

    def extra_repr(self) -> str:
        return f"true_rate={self.true_rate}, false_rate={self.false_rate}, moving_window={self.moving_window}"

    def target(self, label: torch.Tensor, n_classes: int, dtype: torch.dtype) -> torch.Tensor:
        one_hot = F.one_hot(label.long(), n_classes).to(dtype)
        return self.false_rate + (self.true_rate - self.false_rate) * one_hot

    def forward(self, spikes: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        """spikes (N, K, T) or (N, C, H, W, T) (flattened to K = C*H*W, as lava does)."""
        if spikes.dim() > 3:
            spikes = spikes.flatten(1, -2)
        if spikes.dim() != 3 or label.shape != spikes.shape[:1]:
            raise ValueError(
                f"expected spikes (N, K, T) and label (N,), got {tuple(spikes.shape)}, {tuple(label.shape)}"
            )
        target = self.target(label.to(spikes.device), spikes.shape[1], spikes.dtype)
        if self.moving_window is None:
            return ((spikes.mean(dim=-1) - target) ** 2).sum()
        rate = causal_window_rate(spikes, self.moving_window)
        return ((rate - target.unsqueeze(-1)) ** 2).sum()
