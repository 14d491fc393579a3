"""Large CPU buffers kept from one training step for the next.

A fresh allocation of hundreds of MiB is mmapped, and its first touch page-faults and zeroes
every page: 10-20 % of a training step at T=500 on the bench machine. A kept buffer is reused
as is. A buffer is free again once no tensor uses its storage (autograd dropped the saved
voltage after backward). Free buffers of other sizes are released whenever a new one is made;
small buffers are not kept. Only buffers that live through the step anyway belong here (the
voltages saved for backward, the synaptic inputs that become them in place): a kept buffer
is not returned to malloc when freed, so short-lived ones would raise the peak memory.
"""

from __future__ import annotations

import math

import torch

#: smaller buffers come from malloc's heap (no fresh pages) and are not kept
MIN_BYTES = 1 << 20


class BufferCache:
    def __init__(self) -> None:
        self._buffers: list[torch.Tensor] = []

    @staticmethod
    def _free(t: torch.Tensor) -> bool:
        # the cache's own tensor and the temporary storage wrapper hold it: nobody else
        return torch._C._storage_Use_Count(t.untyped_storage()._cdata) <= 2

    def empty(self, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        """An uninitialised CPU tensor of ``shape`` (contiguous)."""
        numel = math.prod(shape)
        if numel * torch.empty((), dtype=dtype).element_size() < MIN_BYTES or not _CAN_TELL:
            return torch.empty(shape, dtype=dtype)
        for buf in self._buffers:
            if buf.dtype == dtype and buf.numel() == numel and self._free(buf):
                return buf.view(shape)
        self._buffers = [b for b in self._buffers if not self._free(b)]
        buf = torch.empty(numel, dtype=dtype)
        self._buffers.append(buf)
        return buf.view(shape)


#: whether this torch tells a storage's users (a private but long-standing call); else no caching
_CAN_TELL = hasattr(torch._C, "_storage_Use_Count")
_CACHE = BufferCache()


def empty(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """``torch.empty(shape, dtype=dtype)`` on the CPU, from the kept buffers where possible."""
    return _CACHE.empty(tuple(int(v) for v in shape), dtype)


def _dense_order(t: torch.Tensor) -> list[int] | None:
    """t's dims from the outermost to the innermost in memory, if t is dense (no gaps, no overlap)."""
    order = sorted(range(t.dim()), key=lambda d: t.stride(d), reverse=True)
    expected = 1
    for d in reversed(order):
        if t.shape[d] != 1 and t.stride(d) != expected:
            return None
        expected *= t.shape[d]
    return order


def empty_like(t: torch.Tensor) -> torch.Tensor:
    """``torch.empty_like(t)`` (same memory layout) for a dense CPU tensor, from the kept buffers."""
    order = None if t.device.type != "cpu" else _dense_order(t)
    if order is None:
        return torch.empty_like(t)
    buf = empty(tuple(t.shape[d] for d in order), t.dtype)
    return buf.permute(*(order.index(d) for d in range(t.dim())))
