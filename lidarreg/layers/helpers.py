"""Small building blocks shared by the layers: masked softmax, the shared MLP, masking and
flattening of channels-last images, the pixel grid, the k nearest valid points.

>>> import torch
>>> from lidarreg.layers.helpers import masked_softmax
>>> masked_softmax(torch.zeros(1, 3), torch.tensor([[True, True, False]]), dim=1)
tensor([[0.5000, 0.5000, 0.0000]])
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lidarreg_ops import gather_points, knn_points, zero_rows

__all__ = [
    "ValidRows",
    "flatten_image",
    "flatten_pixels",
    "SharedMLP",
    "ThinLinear",
    "thin_linear",
    "add_thin_linear_",
    "make_mlp",
    "masked_knn",
    "masked_softmax",
    "pixel_grid",
    "zero_invalid",
]


def masked_softmax(logits: Tensor, valid: Tensor, dim: int) -> Tensor:
    """Softmax of ``logits`` over ``dim`` restricted to ``valid`` entries.

    Invalid entries get weight exactly 0 (whatever their logits, NaN included); a slice
    without any valid entry gets all zeros (not NaN), with zero gradients.

    Args:
        logits: (..., C) or any shape.
        valid: bool, broadcastable to ``logits``.
        dim: the dimension to normalise over.
    """
    # the shortcuts ask the data (cheap on the CPU: no device sync); traced code takes the
    # general path, whose shape does not depend on the values
    eager_cpu = logits.device.type == "cpu" and not torch.compiler.is_compiling()
    if eager_cpu and bool(valid.all()):  # nothing to mask
        return torch.softmax(logits, dim)
    some = valid.any(dim, keepdim=True)
    # invalid entries at -inf get exp(-inf) = 0; a slice without a valid entry is evaluated
    # at its zeroed logits (a uniform softmax) and zeroed after, so that neither its weights
    # nor its gradients are NaN. torch.softmax is one fused pass forward and one backward;
    # the masks are combined on their own (broadcast) shape, not on the logits'.
    x = logits.masked_fill(~valid & some, float("-inf"))
    # on the CPU, where asking costs no device sync, skip the passes for empty slices if there are none
    if eager_cpu and bool(some.all()):
        return torch.softmax(x, dim)
    return torch.softmax(x.masked_fill(~some, 0.0), dim).masked_fill(~some, 0.0)


#: input channels up to which :func:`thin_linear` computes the weight gradient as ``(x^T g)^T``
THIN_INPUT = 16


class _ThinLinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:  # noqa: D102
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return F.linear(x, weight, bias)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: D102
        x, weight = ctx.saved_tensors
        g2 = grad.reshape(-1, grad.shape[-1])
        gx = grad.matmul(weight) if ctx.needs_input_grad[0] else None
        gw = (x.reshape(-1, x.shape[-1]).t() @ g2).t() if ctx.needs_input_grad[1] else None
        gb = g2.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return gx, gw, gb


def thin_linear(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """``F.linear`` for few input channels (positions, distances): the same function and
    gradients, with the weight gradient computed as ``(x^T g)^T`` on the CPU.

    Autograd's ``g^T x`` of a (n, out) gradient with an (n, 3..10) input runs at a few
    GFLOP/s in MKL, the transposed product 3-4x faster (a (130190, 10) input with 64
    outputs: 24 against 6 ms on two cores).
    """
    if (weight.shape[1] <= THIN_INPUT and x.device.type == "cpu" and torch.is_grad_enabled() and weight.requires_grad
            and not torch.is_autocast_enabled("cpu")):
        return _ThinLinear.apply(x, weight, bias)
    return F.linear(x, weight, bias)


def add_thin_linear_(out: Tensor, x: Tensor, weight: Tensor) -> Tensor:
    """``out += x W^T`` in place, for a fresh ``out`` (..., m) and few input channels ``x``
    (..., k), ``k <= THIN_INPUT``: ``out.add_(thin_linear(x, weight))``. Without a gradient to
    compute it is one ``addmm_`` into ``out`` (no (..., m) temporary: 0.31 against 0.85 ms for
    BAT's (112, 112, 128) pair features on two cores); with one, :func:`thin_linear`'s."""
    if torch.is_grad_enabled() and (out.requires_grad or x.requires_grad or weight.requires_grad):
        return out.add_(thin_linear(x, weight))
    out.view(-1, out.shape[-1]).addmm_(x.reshape(-1, x.shape[-1]), weight.t())
    return out


class ThinLinear(nn.Linear):
    """``nn.Linear`` (same parameters and state dict) evaluated by :func:`thin_linear`."""

    def forward(self, x: Tensor) -> Tensor:  # noqa: D102
        return thin_linear(x, self.weight, self.bias)


class SharedMLP(nn.Sequential):
    """``Linear`` + ``LeakyReLU`` layers applied to the last dimension of a (..., C) tensor.

    The input is flattened to (n, C) first, so that the in-place activations act on the
    matrix products' own outputs: on an N-d view of them autograd would record a
    copy-slices node per activation that copies the whole tensor again in the backward
    (30 % of an MLP's forward + backward on the refiner's (B, h, w, k, C) neighbourhoods).
    A ``nn.Sequential``: its layers, parameters and state-dict keys are those of one.
    """

    def forward(self, x: Tensor) -> Tensor:  # noqa: D102
        return self.forward_from(x, 0)

    def forward_from(self, x: Tensor, start: int) -> Tensor:
        """The layers ``start:`` only, on a (..., C) input (for a caller that evaluated the
        first layers itself, e.g. an affine first layer before a gather)."""
        lead = x.shape[:-1]
        y = x.reshape(-1, x.shape[-1])
        for layer in list(self)[start:]:
            y = layer(y)
        return y.view(*lead, y.shape[-1])


def make_mlp(in_channels: int, widths: Sequence[int], *, last_activation: bool = True,
             negative_slope: float = 0.1) -> SharedMLP:
    """Shared (per-point) MLP: ``Linear`` + ``LeakyReLU`` per layer, on channels-last tensors.

    No normalisation layer: batch statistics over padded range images would mix in the
    empty pixels (PWCLO-Net's 1x1 convolutions use BatchNorm over all points).

    Args:
        in_channels: input channels.
        widths: output channels of each layer.
        last_activation: False leaves the last layer linear (for attention logits).
    """
    layers: list[nn.Module] = []
    c = in_channels
    for i, w in enumerate(widths):
        layers.append(ThinLinear(c, w) if c <= THIN_INPUT else nn.Linear(c, w))
        if last_activation or i < len(widths) - 1:
            layers.append(nn.LeakyReLU(negative_slope, inplace=True))
        c = w
    return SharedMLP(*layers)


def zero_invalid(x: Tensor, mask: Tensor) -> Tensor:
    """``x`` (..., C) with exact zeros where ``mask`` (...) is False (NaN-safe: a select, not a
    product; :func:`lidarreg_ops.zero_rows`, or ``torch.where`` for a mask that broadcasts)."""
    if mask.shape == x.shape[:-1]:
        return zero_rows(x, mask)
    return torch.where(mask.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))


def flatten_pixels(x: Tensor) -> Tensor:
    """A channels-last image (B, h, w, C) as a point set (B, h * w, C), row-major."""
    return x.reshape(x.shape[0], -1, x.shape[-1])


def flatten_image(xyz: Tensor, feat: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """An image level as a point set: ``(xyz (B, n, 3), feat (B, n, C), mask (B, n))``, ``n = h * w``."""
    return flatten_pixels(xyz), flatten_pixels(feat), mask.reshape(mask.shape[0], -1)


class ValidRows:
    """The valid pixels of a (B, h, w) mask as rows of the flattened batch, for layers that
    compute per-neighbour MLPs on the valid pixels only (the others would be zeroed anyway).

    ``rows``: (n,) int64 indices into ``B * h * w``. :meth:`take` selects them from a
    (B, h, w, ...) tensor, :meth:`neighbours` turns per-image neighbour indices (-1 padded)
    into indices into the flattened batch of the neighbour image, :meth:`gather` reads
    neighbour rows, :meth:`scatter` writes (n, C) results back into a zero (B, h, w, C) image.
    All differentiable where their inputs are (``index_select`` / ``index_copy``).
    """

    def __init__(self, mask: Tensor) -> None:
        self.shape = tuple(mask.shape)
        self.mask = mask
        # traced code (torch.compile / export) keeps every row: a selection by value has a
        # data-dependent size; :meth:`scatter` then zeroes the invalid rows instead
        self.all_rows = torch.compiler.is_compiling()
        flat = mask.reshape(-1)
        self.rows = torch.arange(flat.numel(), device=mask.device) if self.all_rows else flat.nonzero().squeeze(1)

    def take(self, x: Tensor) -> Tensor:
        """(B, h, w, *rest) -> (n, *rest)."""
        flat = x.reshape(-1, *x.shape[3:])
        return flat if self.all_rows else flat.index_select(0, self.rows)

    def neighbours(self, idx: Tensor, pixels_per_image: int) -> Tensor:
        """(B, h, w, k) indices into each image's ``pixels_per_image`` pixels -> (n, k) into the batch."""
        offset = torch.arange(idx.shape[0], device=idx.device).view(-1, 1, 1, 1) * pixels_per_image
        return self.take(torch.where(idx >= 0, idx + offset, -1))

    @staticmethod
    def gather(table: Tensor, idx: Tensor) -> Tensor:
        """Rows of a (B, m, C) or (B * m, C) table at (n, k) batch indices -> (n, k, C), 0 at -1
        (:func:`lidarreg_ops.gather_points` without its range check: the indices come from the
        layers' own neighbour searches)."""
        flat = table.reshape(1, -1, table.shape[-1])
        return gather_points(flat, idx.unsqueeze(0), check_range=False).squeeze(0)

    def scatter(self, values: Tensor) -> Tensor:
        """(n, C) values of the valid pixels -> (B, h, w, C), exactly 0 elsewhere."""
        if self.all_rows:
            return zero_invalid(values.view(*self.shape, values.shape[-1]), self.mask)
        out = values.new_zeros(self.shape[0] * self.shape[1] * self.shape[2], values.shape[-1])
        return out.index_copy(0, self.rows, values).view(*self.shape, values.shape[-1])


def pixel_grid(B: int, h: int, w: int, device: torch.device | str) -> Tensor:
    """(B, h, w, 2) int64 (row, col) of every pixel (the window centres of a stride-1 search)."""
    r = torch.arange(h, device=device).view(h, 1).expand(h, w)
    c = torch.arange(w, device=device).view(1, w).expand(h, w)
    return torch.stack([r, c], -1).unsqueeze(0).expand(B, h, w, 2)


def masked_knn(query: Tensor, query_mask: Tensor, ref: Tensor, ref_mask: Tensor, k: int, *,
               backend: str | None = None) -> Tensor:
    """``(B, n, k)`` int64 indices of the ``k`` nearest valid ``ref`` points of each valid query.

    Invalid points are made NaN, which :func:`lidarreg_ops.knn_points` never returns (as a
    reference) and answers with all -1 (as a query). Not differentiable (indices only).

    Args:
        query: (B, n, 3); query_mask: (B, n) bool.
        ref: (B, m, 3); ref_mask: (B, m) bool.
        k: neighbours.
        backend: of :func:`lidarreg_ops.knn_points`.
    """
    qd = query.detach()
    if qd.dtype not in (torch.float32, torch.float64):
        qd = qd.float()
    rd = ref.detach().to(qd.dtype)
    nan = torch.full((), float("nan"), dtype=qd.dtype, device=qd.device)
    q = torch.where(query_mask.unsqueeze(-1), qd, nan).contiguous()
    r = torch.where(ref_mask.unsqueeze(-1), rd, nan).contiguous()
    idx, _ = knn_points(q, r, k, backend=backend)
    return idx
