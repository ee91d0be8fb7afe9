"""``zero_rows``: the rows of a tensor where a mask is False set to exact zeros.

Every layer of a projection-based network keeps empty pixels out of its sums by zeroing their
features and coordinates (:func:`lidarreg.layers.helpers.zero_invalid`): some 130 times in a
registration of the bundled network. PyTorch's ``torch.where`` does it element by element
without vectorising, six times slower than a product on 64 channels and slower still on
three; a product is no select (``NaN * 0`` is NaN, ``-1 * 0`` is ``-0``). The C++ kernel moves
each element's bit pattern ANDed with all ones or with zero, branch-free and vectorised, so it
is the select bit for bit. Differentiable: the gradient is the same op on the incoming
gradient. The reference (:mod:`lidarreg_ops.reference`, ``torch.where``) is the fallback, the
GPU path, what ``torch.compile`` traces, and the test oracle.
"""

from __future__ import annotations

import torch

from . import _library  # noqa: F401  (the schemas)
from ._backend import resolve_kernel_backend
from ._validate import check_same_device, check_tensor
from .reference import zero_rows as _reference

__all__ = ["zero_rows"]


class _ZeroRows(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, mask):
        ctx.save_for_backward(mask)
        return torch.ops.lidarreg.zero_rows(x, mask)

    @staticmethod
    def backward(ctx, grad):
        (mask,) = ctx.saved_tensors
        return _ZeroRows.apply(grad, mask), None


def zero_rows(x: torch.Tensor, mask: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
    """``x`` with exact zeros (``+0``) in the rows where ``mask`` is False.

    Args:
        x: (..., C) tensor of any dtype of 1, 2, 4 or 8 bytes an element.
        mask: (...) bool, the shape of ``x`` less its last dimension.
        backend: ``None`` (the C++ kernel for CPU inputs, else the reference), ``"reference"``
            or ``"cpu"``.

    Returns:
        (..., C), contiguous, the dtype of ``x``; differentiable in ``x``.

    Raises:
        TypeError / ValueError: wrong dtype, shape or device.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    if not isinstance(x, torch.Tensor) or x.dim() < 1:
        raise ValueError(f"x must be a tensor (..., C), got {type(x).__name__}"
                         f"{'' if not isinstance(x, torch.Tensor) else ' of shape ' + str(tuple(x.shape))}")
    check_tensor("mask", mask, shape="(...)", ndim=x.dim() - 1, dtypes=(torch.bool,))
    if tuple(mask.shape) != tuple(x.shape[:-1]):
        raise ValueError(f"mask must have the shape of x less its last dimension, {tuple(x.shape[:-1])}, "
                         f"got {tuple(mask.shape)}")
    device = check_same_device(x=x, mask=mask)
    chosen = resolve_kernel_backend("zero_rows", backend, device)
    if chosen == "reference" or x.element_size() not in (1, 2, 4, 8) or x.is_complex():
        return _reference.zero_rows(x, mask)
    if x.requires_grad and torch.is_grad_enabled():
        return _ZeroRows.apply(x, mask)
    return torch.ops.lidarreg.zero_rows(x, mask)
