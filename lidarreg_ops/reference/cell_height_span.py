"""Plain-PyTorch reference of :func:`lidarreg_ops.cell_height_span`."""

from __future__ import annotations

import math

import torch

__all__ = ["cell_height_span"]


def cell_height_span(xyz: torch.Tensor, mask: torch.Tensor, cell: float, extent: float) -> torch.Tensor:
    """The vertical span of every cell's points, by two ``scatter_reduce`` of the selected points.

    See :func:`lidarreg_ops.cell_height_span`.
    """
    B, N, _ = xyz.shape
    G = int(round(2 * extent / cell))
    v = (xyz[..., :2] + extent) / cell  # the cell is floor(v): inside the grid exactly when 0 <= v < G (not NaN)
    inside = (v >= 0) & (v < G)
    ok = mask & inside[..., 0] & inside[..., 1] & torch.isfinite(xyz[..., 2])
    sel = ok.reshape(-1).nonzero().squeeze(1)
    ij = torch.floor(v.reshape(-1, 2).index_select(0, sel)).long()
    lin = torch.div(sel, N, rounding_mode="floor") * (G * G) + ij[:, 0] * G + ij[:, 1]
    z = xyz[..., 2].reshape(-1).index_select(0, sel)
    hi = torch.full((B * G * G,), -math.inf, device=xyz.device).scatter_reduce(0, lin, z, "amax")
    lo = torch.full((B * G * G,), math.inf, device=xyz.device).scatter_reduce(0, lin, z, "amin")
    return (hi - lo).view(B, G, G)
