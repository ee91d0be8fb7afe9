"""Plain-PyTorch reference of :func:`lidarreg_ops.neighbour_mlp_max`."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from ..gather import gather_points

__all__ = ["neighbour_mlp_max"]


def neighbour_mlp_max(points: torch.Tensor, centers: torch.Tensor, idx: torch.Tensor,
                      weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor]) -> torch.Tensor:
    """Max over the valid neighbours of a ReLU MLP of their offsets (and features).

    Differentiable (autograd) with respect to everything; materialises the (B, S, k, C)
    activations of every layer.

    Args:
        points: (B, N, D) float, xyz first.
        centers: (B, S, 3).
        idx: (B, S, k) int64, -1 padded.
        weights: ``nn.Linear`` layout, (C_l, C_{l-1}) per layer.
        biases: (C_l,) per layer.

    Returns:
        (B, S, C_L), 0 at centres without a valid neighbour.
    """
    x = gather_points(points, idx)  # (B, S, k, D), 0 at padding
    x = torch.cat([x[..., :3] - centers.unsqueeze(-2), x[..., 3:]], -1)
    for w, b in zip(weights, biases):
        x = F.relu(F.linear(x, w, b))
    valid = (idx >= 0).unsqueeze(-1)
    out = x.masked_fill(~valid, float("-inf")).amax(-2)
    return torch.where(valid.any(-2), out, torch.zeros((), dtype=out.dtype, device=out.device))
