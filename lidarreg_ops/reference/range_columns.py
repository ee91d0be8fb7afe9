"""Plain-PyTorch reference of :func:`lidarreg_ops.range_columns`."""

from __future__ import annotations

import math

import torch

__all__ = ["range_columns"]

# reason codes (lidarreg_ops.range_columns)
_OK, _NONFINITE, _ORIGIN, _RANGE = 0, 1, 2, 3


def range_columns(x: torch.Tensor, finite: torch.Tensor, az: torch.Tensor, elev: torch.Tensor, width: int,
                  min_range: float, max_range: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The squared range, image column, reason code and elevation in degrees of every point,
    one float64 operation after another.

    Args:
        x: (3, N) float64 coordinates as rows (zero where not finite).
        finite: (N,) bool.
        az, elev: (N,) float64 azimuth and elevation (radians).
        width, min_range, max_range: the image's columns and the kept ranges (metres).

    Returns:
        ``(key (N,) float32, col (N,) int64, code (N,) int8, elev (N,) float64)``.
    """
    r2 = x[0] * x[0] + x[1] * x[1]
    r2 = r2 + x[2] * x[2]
    rng = torch.sqrt(r2)
    code = torch.where(rng > max_range, _RANGE, _OK).to(torch.int8)
    code = torch.where((r2 == 0) | (rng <= min_range), _ORIGIN, code)
    code = torch.where(finite, code, _NONFINITE).to(torch.int8)
    col = torch.remainder(torch.floor(0.5 * (1.0 - az / math.pi) * width).long(), width)
    return r2.float(), col, code, torch.rad2deg(elev)
