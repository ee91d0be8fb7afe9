"""Plain-PyTorch reference of :func:`lidarreg_ops.zero_rows`."""

from __future__ import annotations

import torch

__all__ = ["zero_rows"]


def zero_rows(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``x`` (..., C) with exact zeros in the rows where ``mask`` (...) is False: a select
    (``torch.where``), so NaN and infinities there go too, and autograd gives the backward."""
    return torch.where(mask.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))
