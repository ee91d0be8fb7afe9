"""``cell_height_span``: the vertical span of the points of every cell of a bird's-eye-view grid.

The structure maps of :func:`lidarreg.layers.bev_search.bev_structure_map` (walls, poles, trunks:
cells whose points span more than a height) are drawn for every BEV search and every confidence
of a pose, up to eight times a registration, each over the hundred thousand points of a scan.
The reference (:mod:`lidarreg_ops.reference`) selects the points inside the grid and reduces
them twice by ``scatter_reduce`` (highest and lowest z); the C++ kernel keeps both of every cell
in one pass over the points. The cell of a point is computed in float32 alike and a maximum or
minimum rounds nothing, so every backend gives the same spans bit for bit. The reference is the
fallback, the GPU path and the test oracle. The op has no gradient.
"""

from __future__ import annotations

import torch

from . import _library  # noqa: F401  (the schemas)
from ._backend import resolve_kernel_backend
from ._validate import check_same_device, check_tensor
from .reference import cell_height_span as _reference

__all__ = ["cell_height_span"]


def cell_height_span(xyz: torch.Tensor, mask: torch.Tensor, cell: float, extent: float, *,
                     backend: str | None = None) -> torch.Tensor:
    """``span[b, i, j] = max z - min z`` of the valid points of cloud ``b`` in cell ``(i, j)``.

    Cell ``(i, j)`` holds the points with ``floor((x + extent) / cell) = i`` and
    ``floor((y + extent) / cell) = j`` (float32 arithmetic), ``0 <= i, j < G = round(2 extent /
    cell)``; points outside the grid, invalid ones and those with a non-finite coordinate take
    no part. A cell of one point spans 0; an empty cell ``-inf``.

    Args:
        xyz: (B, N, 3) float32 points (x, y in the grid's plane, z up).
        mask: (B, N) bool, the valid points.
        cell: side of a cell (> 0).
        extent: the grid covers ``[-extent, extent)`` in x and y (> 0).
        backend: ``None`` (the C++ kernel for CPU inputs, else the reference), ``"reference"``
            or ``"cpu"``.

    Returns:
        (B, G, G) float32, without gradient.

    Raises:
        TypeError / ValueError: wrong dtype, shape, device or grid.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    check_tensor("xyz", xyz, shape="(B, N, 3)", ndim=3, last=3, dtypes=(torch.float32,))
    check_tensor("mask", mask, shape="(B, N)", ndim=2, dtypes=(torch.bool,))
    if mask.shape != xyz.shape[:2]:
        raise ValueError(f"mask must have shape {tuple(xyz.shape[:2])} (B, N) of xyz, got {tuple(mask.shape)}")
    for name, value in (("cell", cell), ("extent", extent)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    G = int(round(2 * extent / cell))
    if G < 1:
        raise ValueError(f"the grid of 2 * extent / cell = {2 * extent / cell:g} cells has no cell")
    device = check_same_device(xyz=xyz, mask=mask)
    chosen = resolve_kernel_backend("cell_height_span", backend, device)
    with torch.no_grad():
        if chosen == "reference":
            return _reference.cell_height_span(xyz, mask, float(cell), float(extent))
        return torch.ops.lidarreg.cell_height_span(xyz, mask, float(cell), float(extent), G)
