"""Plain-PyTorch reference of :func:`lidarreg_ops.slot_max`."""

from __future__ import annotations

import torch

__all__ = ["slot_max"]


def slot_max(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.max(x, dim=1)`` of an (n, k, C) tensor: values (n, C) and the first winning
    slot (n, C) int64 (a NaN is the maximum). Differentiable (autograd sends the gradient to
    the winning slot)."""
    out = torch.max(x, dim=1)
    return out.values, out.indices
