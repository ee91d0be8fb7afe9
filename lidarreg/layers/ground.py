"""The ground plane of a vehicle-mounted scan, and the rotation that levels the scan by it.

A scanner on a vehicle sees the road around it in every scan. Two scans' roll and pitch
relative to each other are, to a fraction of a degree, the rotation between their ground
planes, which a least-squares plane through the lowest point of each grid cell gives far
more precisely than a network regresses it from pooled features (LeGO-LOAM takes roll, pitch
and height from ground points for the same reason). :func:`ground_plane` fits that plane
robustly:

1. each cell of a ``cell``-sized grid within ``r_min .. r_max`` of the sensor keeps its lowest
   point's height (walls, cars and trunks stand on the ground, so the lowest return of a cell
   is mostly ground; the grid weighs far and near road alike);
2. a plane ``z = a x + b y + c`` starts level at a low quantile of those heights and is
   refitted by least squares to the cells within a shrinking band of it (0.5, 0.25, 0.12 m);
3. two last fits go through the mean of each cell's points within 0.1 m of the plane (a
   cell's lowest point lies below the road by the range noise, the mean does not).

The passes over the points run as :func:`lidarreg_ops.cell_lowest_z` and
:func:`lidarreg_ops.cell_plane_sums` (C++ kernels, plain-PyTorch references). A point is in the
ring where ``r_min^2 <= x^2 + y^2 < r_max^2``. :func:`level_rotation` is the smallest rotation
that turns a plane normal into ``+z``. No parameters, no gradient.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from lidarreg_ops import cell_lowest_z, cell_plane_sums

from .checks import check_mask, check_tensor

__all__ = ["GroundPlane", "ground_plane", "level_rotation"]

#: inlier bands (m) of the successive least-squares fits
_BANDS = (0.5, 0.25, 0.12, 0.12)
#: the band (m) around the plane of the points whose cell means give the final fit
_FINAL_BAND = 0.1


class GroundPlane(NamedTuple):
    """``(normal, height, valid)``: the ground ``{p : normal . p = height}`` of each scan."""

    normal: Tensor
    """(B, 3) unit normal, pointing up (z > 0)."""
    height: Tensor
    """(B,) signed distance of the plane from the sensor along the normal (negative below it)."""
    valid: Tensor
    """(B,) bool: enough ground cells for a fit (else normal = +z and height = 0)."""


def ground_plane(xyz: Tensor, mask: Tensor, *, cell: float = 1.0, r_min: float = 2.0, r_max: float = 20.0,
                 min_cells: int = 30, start_quantile: float = 0.1) -> GroundPlane:
    """Fit the ground plane of every scan of a batch (see the module docstring).

    Args:
        xyz: (B, N, 3) points in the sensor frame (z up).
        mask: (B, N) bool, the valid points.
        cell: grid cell (m) whose lowest point is a ground candidate.
        r_min, r_max: horizontal distances (m) of the cells used (the vehicle itself is
            within ``r_min``).
        min_cells: fewer ground cells than this leave the scan without a plane (``valid``
            False).
        start_quantile: the level starting plane lies at this quantile of the cell heights.

    Returns:
        :class:`GroundPlane` ``(normal (B, 3), height (B,), valid (B,))``.
    """
    check_tensor(xyz, "xyz", "(B, N, 3)", ndim=3, last=3, floating=True)
    check_mask(mask, "mask", xyz.shape[:2], dims="(B, N)")
    if cell <= 0 or not 0 <= r_min < r_max:
        raise ValueError(f"ground_plane needs cell > 0 and 0 <= r_min < r_max, got cell={cell}, "
                         f"r_min={r_min}, r_max={r_max}")
    B = xyz.shape[0]
    p = xyz.detach().float()
    ring = dict(cell=cell, r_min=r_min, r_max=r_max)
    z = cell_lowest_z(p, mask, **ring)  # (B, G * G) the lowest point of every cell of the ring
    G = math.isqrt(z.shape[1])
    has = torch.isfinite(z)
    axis = (torch.arange(G, device=p.device, dtype=torch.float32) + 0.5) * cell - r_max
    x = axis[:, None].expand(G, G).reshape(-1)[None].expand(B, -1)
    y = axis[None, :].expand(G, G).reshape(-1)[None].expand(B, -1)
    z0 = torch.where(has, z, torch.zeros_like(z))
    start = torch.nanquantile(torch.where(has, z, torch.full_like(z, math.nan)), start_quantile, dim=1)
    coef = torch.zeros(B, 3, device=p.device)  # a, b, c of z = a x + b y + c
    coef[:, 2] = torch.nan_to_num(start, nan=0.0)
    design = torch.stack([x, y, torch.ones_like(x)], -1)  # (B, C, 3)
    count = has.sum(1)

    def fit(design: Tensor, z: Tensor, w: Tensor, coef: Tensor) -> tuple[Tensor, Tensor]:
        count = w.sum(1)
        lhs = torch.einsum("bc,bci,bcj->bij", w, design, design) + 1e-6 * torch.eye(3, device=p.device)
        rhs = torch.einsum("bc,bci,bc->bi", w, design, z)
        return torch.where((count >= 3)[:, None], torch.linalg.solve(lhs, rhs[..., None])[..., 0], coef), count

    for band in _BANDS:  # robust fits to the cells' lowest points
        res = z0 - (design @ coef[..., None])[..., 0]
        coef, count = fit(design, z0, (has & (res.abs() < band)).float(), coef)
    # then to the mean of each cell's points near the plane: the lowest point of a cell lies
    # below the road by its noise, the mean does not
    for _ in range(2):
        sums, n_pts = cell_plane_sums(p, mask, coef, band=_FINAL_BAND, **ring)
        n_pts = n_pts.to(sums.dtype)
        mean = sums / n_pts.clamp_min(1.0)[..., None]
        cells = torch.stack([mean[..., 0], mean[..., 1], torch.ones_like(n_pts)], -1)
        coef, count = fit(cells, mean[..., 2], (n_pts > 0).float(), coef)
    valid = count >= min_cells
    n = torch.stack([-coef[:, 0], -coef[:, 1], torch.ones_like(coef[:, 0])], -1)
    norm = n.norm(dim=-1)
    normal = torch.where(valid[:, None], n / norm[:, None], torch.tensor([0.0, 0.0, 1.0], device=p.device))
    height = torch.where(valid, coef[:, 2] / norm, torch.zeros_like(norm))
    return GroundPlane(normal, height, valid)


def level_rotation(normal: Tensor) -> Tensor:
    """(B, 3, 3) the smallest rotation taking each (B, 3) unit ``normal`` to ``+z`` (Rodrigues)."""
    check_tensor(normal, "normal", "(B, 3)", ndim=2, last=3, floating=True)
    n = normal / normal.norm(dim=-1, keepdim=True)
    ez = torch.zeros_like(n)
    ez[:, 2] = 1.0
    v = torch.cross(n, ez, dim=-1)  # axis * sin
    c = n[:, 2]
    K = torch.zeros(n.shape[0], 3, 3, dtype=n.dtype, device=n.device)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K = K - K.transpose(1, 2)
    eye = torch.eye(3, dtype=n.dtype, device=n.device).expand_as(K)
    return eye + K + (K @ K) / (1.0 + c).clamp_min(1e-9)[:, None, None]
