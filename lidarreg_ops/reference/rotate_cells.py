"""Plain-PyTorch reference of :func:`lidarreg_ops.rotate_cells`."""

from __future__ import annotations

import torch

__all__ = ["rotate_cells"]


def rotate_cells(cells: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                 centre: torch.Tensor | None) -> torch.Tensor:
    """Every set cell of each (G, G) map moved to the cell its rotated centre falls in.

    Args:
        cells: (B, G, G) bool.
        cos, sin: (B, Y) float32, the rotations of each map.
        centre: (B, 2) int64 whole cells added to every rotated (row, column), or None.

    Returns:
        (B, Y, G, G) bool; what falls outside the map is dropped.
    """
    B, G = cells.shape[0], cells.shape[-1]
    Y = cos.shape[1]
    axis = torch.arange(G, device=cells.device, dtype=torch.float32) + 0.5 - 0.5 * G  # cell centres, in cells
    b_idx, ii, jj = torch.nonzero(cells, as_tuple=True)
    x, y = axis[ii], axis[jj]
    cp, sp = cos[b_idx], sin[b_idx]  # (P, Y)
    ri = torch.floor(cp * x[:, None] - sp * y[:, None] + 0.5 * G).long()
    rj = torch.floor(sp * x[:, None] + cp * y[:, None] + 0.5 * G).long()
    if centre is not None:
        ri, rj = ri + centre[b_idx, 0:1], rj + centre[b_idx, 1:2]
    inside = (ri >= 0) & (ri < G) & (rj >= 0) & (rj < G)
    k = (b_idx[:, None] * Y + torch.arange(Y, device=cells.device)[None]).expand_as(ri)
    rotated = torch.zeros(B * Y * G * G + 1, dtype=torch.bool, device=cells.device)  # the last takes what falls outside
    rotated[torch.where(inside, k * G * G + ri * G + rj, B * Y * G * G)] = True
    return rotated[:-1].view(B, Y, G, G)
