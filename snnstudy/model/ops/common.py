"""What every kernel binding shares: the time-major memory the C kernels read, their calling
convention, and the bookkeeping of saved tensors.

Tensors are processed slice by slice along the last axis *without* forcing a contiguous copy:
the blocks hand in time-last views whose memory is time-major ``(N, T, C, ...)`` (a free view of
the conv output), so each ``x[..., t]`` is contiguous per sample and outputs created with
``empty_like`` keep that layout for the next layer.
"""

from __future__ import annotations

import torch


def native_for(x: torch.Tensor):
    """The C kernel library if it can run on x (CPU, float32/64), else None (torch path)."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or x.dim() < 2:
        return None
    from .. import native

    return native.lib()


def dtype_suffix(x: torch.Tensor) -> str:
    """The C kernels' name suffix for x's dtype."""
    return "f32" if x.dtype == torch.float32 else "f64"


def _is_time_major(ut: torch.Tensor) -> bool:
    """Memory is (N, T, M) with the M = prod(shape[2:]) neurons of a step dense in any order
    (channel-first or channels-last), which is all the elementwise-in-neurons kernels need."""
    n, steps = ut.shape[:2]
    m = ut[0, 0].numel() if n and steps else 0
    if (steps > 1 and ut.stride(1) != m) or (n > 1 and ut.stride(0) != steps * m):
        return False
    expected = 1
    for size, stride in sorted(zip(ut.shape[2:], ut.stride()[2:], strict=True), key=lambda p: p[1]):
        if size == 1:
            continue
        if stride != expected:
            return False
        expected *= size
    return True


def time_major(x: torch.Tensor) -> torch.Tensor:
    """(N, ..., T) time-last -> (N, T, ...) with time-major memory: a free view for the blocks'
    tensors (channel-first or channels-last per step), a contiguous copy otherwise."""
    ut = x.movedim(-1, 1)
    return ut if _is_time_major(ut) else ut.contiguous()


def time_last_empty(like_tm: torch.Tensor) -> torch.Tensor:
    """An empty (N, T, ...) buffer with the same (time-major) memory layout as ``like_tm``."""
    return torch.empty_like(like_tm)


def channels_last_step(ut: torch.Tensor) -> bool:
    """(N, T, C, H, W) whose per-step memory is (H, W, C)."""
    return ut.dim() == 5 and ut.shape[2] > 1 and ut[0, 0].permute(1, 2, 0).is_contiguous() and \
        not ut[0, 0].is_contiguous()


def step_dims(x_tm: torch.Tensor) -> tuple[int, int, int]:
    """(N, T, neurons per step) of a time-major tensor: the kernels' (n, steps, m)."""
    n, steps = x_tm.shape[:2]
    return n, steps, x_tm[0, 0].numel()


def native_call(lib, kernel: str, x: torch.Tensor, *args, outputs: int = 1, in_place: bool = False):
    """Runs the C ``<kernel>_f32|f64(x, out_1, .., out_k, n, steps, m, *args, threads)`` on x's time-major
    memory and returns the k outputs time-last. ``in_place``: the one output is x's own memory."""
    xt = time_major(x)
    outs = [xt] if in_place else [time_last_empty(xt) for _ in range(outputs)]
    getattr(lib, f"{kernel}_{dtype_suffix(x)}")(xt.data_ptr(), *(o.data_ptr() for o in outs), *step_dims(xt),
                                                *args, torch.get_num_threads())
    return [o.movedim(1, -1) for o in outs]


def native_scan(lib, x: torch.Tensor, a: float, reverse: bool) -> torch.Tensor:
    """``y[t] = a y[t -/+ 1] + x[t]`` over the last axis in one C call; returns time-last."""
    return native_call(lib, "scan", x, float(a), int(reverse))[0]


def saved_once(ctx, name: str, n_fixed: int) -> tuple:
    """The fused kernels' saved tensors: ``n_fixed`` always there, then the dropout mask and the
    pool's inside map, each ``None`` when absent. Their backward writes its gradient into the saved
    voltage in place, so a second backward through the same graph would read garbage: refuse it."""
    if ctx.consumed:
        raise RuntimeError(f"{name}: backward ran twice through the same graph (its saved voltage "
                           "holds the first backward's gradient); retain_graph is not supported here")
    ctx.consumed = True
    fixed, rest = ctx.saved_tensors[:n_fixed], list(ctx.saved_tensors[n_fixed:])
    mk = rest.pop(0) if ctx.has_mask else None
    ins = rest.pop(0) if ctx.has_inside else None
    return (*fixed, mk, ins)


def keep_spikes(x: torch.Tensor, packed: torch.Tensor | None):
    """What a synapse saves of its input x for backward: its uint8 copy where the blocks' spike
    scan made one (0/1 spikes: a quarter of the memory), else x itself; and the copy's (shape,
    strides, dtype), or None."""
    if packed is None:
        return x, None
    return packed, (tuple(x.shape), tuple(x.stride()), x.dtype)
