"""``neighbour_mlp_max``: a ReLU MLP on every neighbour of a centre, max-pooled, fused.

The patch embedding of RegFormer (:class:`lidarreg.KernelPatchEmbedding`) runs a small
point-wise MLP (``3 -> 8 -> 8 -> 16`` channels) on the ``k = 32`` neighbours of every centre
and keeps the channel-wise maximum. In plain PyTorch that is a stack of (B, S, k, C) tensors,
each written and read again in the forward and the backward, for a few multiply-adds per
value. The C++ kernel evaluates the MLP on the k slots of a centre side by side (vectorised
over the slots) and keeps only the maximum and the slot it came from; its backward recomputes
the MLP for the slots that won a channel and back-propagates into the weights and biases. The reference (:mod:`lidarreg_ops.reference`)
is the plain-PyTorch version: the fallback and the test oracle.

Gradients: the kernel gives the gradients of the weights and biases. When ``points`` or
``centers`` need a gradient the op runs the reference (autograd differentiates it). A channel
whose maximum is reached by two neighbours at once sends its gradient to the first of them
(the reference splits it between them); past a ReLU, ties happen at 0 only, where the gradient
is 0 either way.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from . import _build, _library  # noqa: F401
from ._backend import resolve_backend
from ._validate import check_same_device, check_tensor
from .reference import neighbour_mlp_max as _reference

__all__ = ["neighbour_mlp_max"]

_CHOICES = ("reference", "cpu")


def _kernel_available(backend: str) -> str | None:
    return _build.kernel_unavailable_reason("neighbour_mlp_max", backend)


class _NeighbourMLPMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, centers, idx, *params):  # noqa: D102
        weights = [w.detach() for w in params[0::2]]
        biases = [b.detach() for b in params[1::2]]
        out, arg = torch.ops.lidarreg.neighbour_mlp_max(points, centers, idx, weights, biases)
        ctx.save_for_backward(points, centers, idx, arg, *weights, *biases)
        ctx.layers = len(weights)
        return out

    @staticmethod
    def backward(ctx, grad_out):  # noqa: D102
        points, centers, idx, arg, *rest = ctx.saved_tensors
        L = ctx.layers
        grads = torch.ops.lidarreg.neighbour_mlp_max_backward(points, centers, idx, arg, grad_out.contiguous(),
                                                              rest[:L], rest[L:])
        return (None, None, None, *grads)


def neighbour_mlp_max(
    points: torch.Tensor,
    centers: torch.Tensor,
    idx: torch.Tensor,
    weights: Sequence[torch.Tensor],
    biases: Sequence[torch.Tensor],
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """``out[b, s] = max_j ReLU-MLP([points[b, p_j, :3] - centers[b, s], points[b, p_j, 3:]])``.

    Over the valid slots ``p_j = idx[b, s, j] >= 0``; 0 at centres without one. The MLP is
    ``Linear + ReLU`` per layer (also after the last), with ``nn.Linear``'s weights.

    Args:
        points: (B, N, D) float32 / float64, x, y, z first (then any features, not centred).
        centers: (B, S, 3), same dtype: the offsets are taken from these.
        idx: (B, S, k) int64 indices into ``points[b]``, -1 for an empty slot.
        weights: per layer (C_l, C_{l-1}), with C_0 = D.
        biases: per layer (C_l,).
        backend: ``None`` (the C++ kernel for float32 CPU inputs whose points and centres need
            no gradient, else the reference), ``"reference"`` or ``"cpu"``.

    Returns:
        (B, S, C_L), differentiable with respect to the weights and biases (and, through the
        reference, the points and centres).

    Raises:
        TypeError / ValueError: wrong dtype, shape, device, or an index outside ``[-1, N)``.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    check_tensor("points", points, shape="(B, N, D)", ndim=3)
    check_tensor("centers", centers, shape="(B, S, 3)", ndim=3, last=3)
    check_tensor("idx", idx, shape="(B, S, k)", ndim=3, dtypes=(torch.int64,))
    if points.dtype not in (torch.float32, torch.float64) or centers.dtype != points.dtype:
        raise TypeError(f"points and centers must both be float32 or float64, got {points.dtype} and {centers.dtype}")
    B, N, D = points.shape
    if D < 3:
        raise ValueError(f"points must have at least 3 channels (x, y, z), got shape {tuple(points.shape)}")
    if centers.shape[0] != B or idx.shape[:2] != centers.shape[:2]:
        raise ValueError(f"centers (B, S, 3) and idx (B, S, k) must match points (B={B}), got "
                         f"{tuple(centers.shape)} and {tuple(idx.shape)}")
    weights, biases = list(weights), list(biases)
    if not weights or len(weights) != len(biases):
        raise ValueError(f"one weight and one bias per layer expected, got {len(weights)} and {len(biases)}")
    c = D
    for i, (w, b) in enumerate(zip(weights, biases)):
        if not isinstance(w, torch.Tensor) or w.dim() != 2 or w.shape[1] != c:
            raise ValueError(f"weights[{i}] must have shape (C_{i + 1}, {c}), got {getattr(w, 'shape', type(w))}")
        if not isinstance(b, torch.Tensor) or tuple(b.shape) != (w.shape[0],):
            raise ValueError(f"biases[{i}] must have shape ({w.shape[0]},), got {getattr(b, 'shape', type(b))}")
        if w.dtype != points.dtype or b.dtype != points.dtype:
            raise TypeError(f"weights[{i}] and biases[{i}] must have the dtype of points ({points.dtype})")
        c = w.shape[0]
    device = check_same_device(points=points, centers=centers, idx=idx, **{f"weights{i}": w for i, w in enumerate(weights)})
    if idx.numel() and not torch.compiler.is_compiling():
        lo, hi = int(idx.min()), int(idx.max())
        if lo < -1 or hi >= N:
            raise ValueError(f"idx values must be in [-1, {N}), got min {lo}, max {hi}")
    needs_input_grad = torch.is_grad_enabled() and (points.requires_grad or centers.requires_grad)
    unsupported = None
    if points.dtype != torch.float32 or needs_input_grad:
        unsupported = (f"the kernel needs float32 inputs whose points and centers need no gradient (got "
                       f"{points.dtype}, requires_grad={points.requires_grad or centers.requires_grad})")
    chosen = resolve_backend("neighbour_mlp_max", backend, device, _kernel_available, _CHOICES, unsupported)
    if chosen == "reference":
        return _reference.neighbour_mlp_max(points, centers, idx, weights, biases)
    params = [t for wb in zip(weights, biases) for t in wb]
    return _NeighbourMLPMax.apply(points.detach(), centers.detach(), idx, *params)
