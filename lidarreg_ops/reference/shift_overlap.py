"""Plain-PyTorch reference of :func:`lidarreg_ops.shift_overlap`."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["shift_overlap"]


def shift_overlap(image: torch.Tensor, kernels: torch.Tensor, max_shift: int) -> torch.Tensor:
    """Overlap counts of every kernel with its image over the shifts ``|di|, |dj| <= max_shift``.

    One dense convolution of 0 / 1 values per batch element (a grouped convolution over the
    batch takes a slow path on the CPU), in float32 where every count is exact (below
    ``2**24`` cells), else in float64.

    Args:
        image: (B, H, W) bool.
        kernels: (B, Y, H, W) bool.
        max_shift: S >= 0.

    Returns:
        (B, Y, 2S + 1, 2S + 1) int32: ``out[b, y, S + di, S + dj]`` counts the cells ``(u, v)``
        set in ``kernels[b, y]`` whose shifted cell ``image[b, u + di, v + dj]`` is set (false
        outside the image).
    """
    S = max_shift
    dtype = torch.float32 if image.shape[1] * image.shape[2] < 2**24 else torch.float64
    padded = F.pad(image[:, None].to(dtype), (S, S, S, S))  # (B, 1, H + 2S, W + 2S)
    k = kernels.to(dtype)
    out = torch.stack([F.conv2d(padded[b:b + 1], k[b][:, None])[0] for b in range(image.shape[0])])
    return out.round_().to(torch.int32)
