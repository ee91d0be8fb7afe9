"""Plain-PyTorch references of :func:`lidarreg_ops.cell_lowest_z` and :func:`lidarreg_ops.cell_plane_sums`."""

from __future__ import annotations

import math

import torch

__all__ = ["cell_lowest_z", "cell_plane_sums", "ring_cells"]


def ring_cells(xyz: torch.Tensor, mask: torch.Tensor, cell: float, r_min: float, r_max: float,
               grid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The points of the ring and their cells: ``(sel (n,) flat point index b * N + i, in order;
    lin (n,) flat cell b * G * G + i * G + j)``. See :func:`lidarreg_ops.cell_lowest_z`."""
    B, N, _ = xyz.shape
    x, y, z = xyz.unbind(-1)
    rr = x * x + y * y
    ok = mask & (rr >= r_min * r_min) & (rr < r_max * r_max) & torch.isfinite(z)  # rr < r_max^2: x, y finite
    sel = ok.reshape(-1).nonzero().squeeze(1)
    ij = torch.floor((xyz.reshape(-1, 3).index_select(0, sel)[:, :2] + r_max) / cell).long().clamp(0, grid - 1)
    lin = torch.div(sel, N, rounding_mode="floor") * (grid * grid) + ij[:, 0] * grid + ij[:, 1]
    return sel, lin


def cell_lowest_z(xyz: torch.Tensor, mask: torch.Tensor, cell: float, r_min: float, r_max: float,
                  grid: int) -> torch.Tensor:
    """The lowest z of every cell, by one ``scatter_reduce``. See :func:`lidarreg_ops.cell_lowest_z`."""
    B = xyz.shape[0]
    sel, lin = ring_cells(xyz, mask, cell, r_min, r_max, grid)
    z = xyz[..., 2].reshape(-1).index_select(0, sel)
    low = torch.full((B * grid * grid,), math.inf, device=xyz.device).scatter_reduce(0, lin, z, "amin")
    return low.view(B, grid * grid)


def cell_plane_sums(xyz: torch.Tensor, mask: torch.Tensor, coef: torch.Tensor, cell: float, r_min: float,
                    r_max: float, grid: int, band: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The sums and counts of every cell's points near the plane, by ``index_add_`` and
    ``bincount``. See :func:`lidarreg_ops.cell_plane_sums`."""
    B = xyz.shape[0]
    sel, lin = ring_cells(xyz, mask, cell, r_min, r_max, grid)
    pts = xyz.reshape(-1, 3).index_select(0, sel)
    c = coef.index_select(0, torch.div(lin, grid * grid, rounding_mode="floor"))
    plane = pts[:, 0] * c[:, 0] + pts[:, 1] * c[:, 1] + c[:, 2]
    near = ((pts[:, 2] - plane).abs() < band).nonzero().squeeze(1)
    cell_of, near_pts = lin.index_select(0, near), pts.index_select(0, near)
    # per-cell sums, a coordinate at a time (a 1-D index_add runs 2x faster than one of rows)
    sums = torch.stack([torch.zeros(B * grid * grid, device=xyz.device).index_add_(0, cell_of, near_pts[:, i].contiguous())
                        for i in range(3)], -1).view(B, grid * grid, 3)
    count = torch.bincount(cell_of, minlength=B * grid * grid).view(B, grid * grid)
    return sums, count
