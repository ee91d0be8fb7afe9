"""``slot_max``: the maximum over the neighbour slots of every row, and the slot it came from.

Layers that pool a per-neighbour MLP by a channel-wise maximum (the set upconvs of
:class:`lidarreg.PWCPoseRefiner`) reduce an (n, k, C) tensor over its k slots. In torch
``x.max(dim=1)`` is the reduction with indices, and on the CPU it runs about 20x slower than
``amax`` (11 ms for the refiner's (13019, 8, 64) neighbourhoods on two cores, against 0.5 ms);
``amax`` alone spreads the gradient over ties, which here are the repeated slots. The C++
kernel reads ``x`` once and writes the values and the first winning slot, as ``torch.max``
does; its backward writes each gradient to its winning slot (0 elsewhere) in one pass. The
reference (:mod:`lidarreg_ops.reference`) is ``torch.max``: the fallback and the test oracle.
Both give the same values and indices bit for bit, NaNs included (a NaN is the maximum, the
first one wins).
"""

from __future__ import annotations

import torch

from . import _build, _library  # noqa: F401
from ._backend import resolve_backend
from ._validate import check_tensor
from .reference import slot_max as _reference

__all__ = ["slot_max"]

_CHOICES = ("reference", "cpu")


def _kernel_available(backend: str) -> str | None:
    return _build.kernel_unavailable_reason("slot_max", backend)


class _SlotMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):  # noqa: D102
        values, index = torch.ops.lidarreg.slot_max(x)
        ctx.save_for_backward(index)
        ctx.k = x.shape[1]
        ctx.mark_non_differentiable(index)
        return values, index

    @staticmethod
    def backward(ctx, grad_values, grad_index):  # noqa: D102
        (index,) = ctx.saved_tensors
        return torch.ops.lidarreg.slot_max_backward(grad_values.contiguous(), index, ctx.k)


def slot_max(x: torch.Tensor, *, backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``values[i, c] = max_j x[i, j, c]`` and ``index[i, c]``, the first slot ``j`` reaching it.

    The same as ``torch.max(x, dim=1)`` (a NaN is the maximum; the first NaN wins), faster on
    the CPU. Differentiable in ``x``: the gradient of ``values[i, c]`` goes to
    ``x[i, index[i, c], c]``.

    Args:
        x: (n, k, C) floating point (float32, float64, bfloat16, float16), k >= 1.
        backend: ``None`` (the C++ kernel for float32 CPU inputs, else the reference: other
            dtypes, as under autocast, other devices, traced code),
            ``"reference"`` or ``"cpu"``.

    Returns:
        ``(values (n, C), index (n, C) int64)``.

    Raises:
        TypeError / ValueError: wrong dtype or shape.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    check_tensor("x", x, shape="(n, k, C)", ndim=3,
                 dtypes=(torch.float32, torch.float64, torch.bfloat16, torch.float16))
    if x.shape[1] < 1:
        raise ValueError(f"x must have at least one slot (n, k >= 1, C), got shape {tuple(x.shape)}")
    unsupported = None if x.dtype == torch.float32 else f"the kernel needs float32 input, got {x.dtype}"
    if backend is None and torch.compiler.is_compiling():  # traced code: torch.max
        backend = "reference"
    chosen = resolve_backend("slot_max", backend, x.device, _kernel_available, _CHOICES, unsupported)
    if chosen == "reference":
        return _reference.slot_max(x)
    if torch.is_grad_enabled() and x.requires_grad:
        return _SlotMax.apply(x)
    return torch.ops.lidarreg.slot_max(x)
