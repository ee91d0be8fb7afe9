"""``range_columns``: the per-point part of a cylindrical projection, in one pass.

:class:`lidarreg.RangeProjection` needs, for every point of a scan, its squared range (the
key of :func:`lidarreg_ops.range_scatter`: the nearest point wins a pixel), its image column
from the azimuth (RegFormer++ Eq. 1), a reason code for points it drops (non-finite, at the
origin or nearer than ``min_range``, beyond ``max_range``) and its elevation in degrees. In
plain PyTorch that is some twenty passes over the points of both scans of every
registration; the C++ kernel makes one, with the reference's float64 operations in its order,
so both give the same values bit for bit. The angles themselves (``atan2``) stay with
PyTorch. The reference (:mod:`lidarreg_ops.reference`) is the fallback, the GPU path and the
test oracle. No gradient.
"""

from __future__ import annotations

import torch

from . import _library  # noqa: F401  (the schemas)
from ._backend import resolve_kernel_backend
from ._validate import check_same_device, check_tensor
from .reference import range_columns as _reference

__all__ = ["range_columns"]


def range_columns(x: torch.Tensor, finite: torch.Tensor, az: torch.Tensor, elev: torch.Tensor, *, width: int,
                  min_range: float, max_range: float,
                  backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Squared range, column, reason code and elevation (degrees) of every point.

    With ``r2 = (x^2 + y^2) + z^2`` and ``r = sqrt(r2)`` in float64: the column is
    ``floor(W (1 - az / pi) / 2) mod W`` (azimuth ``pi`` at column 0, decreasing to the right);
    the reason code is 1 where ``finite`` is False, else 2 where ``r2 == 0`` or
    ``r <= min_range`` (at the origin), else 3 where ``r > max_range``, else 0 (kept).

    Args:
        x: (3, N) float64 coordinates as rows (zeroed where not finite).
        finite: (N,) bool: the point's coordinates are all finite.
        az, elev: (N,) float64 azimuth ``atan2(y, x)`` and elevation (radians), finite (the
            angles of finite coordinates; the kernel gives a non-finite azimuth column 0).
        width: W, the image's columns (> 0).
        min_range, max_range: metres.
        backend: ``None`` (the C++ kernel for CPU inputs, else the reference), ``"reference"``
            or ``"cpu"``.

    Returns:
        ``(key (N,) float32 r2, col (N,) int64 in [0, W), code (N,) int8, elev (N,) float64 degrees)``.

    Raises:
        TypeError / ValueError: wrong dtype, shape or device, or a width that is not positive.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    check_tensor("x", x, shape="(3, N)", ndim=2, dtypes=(torch.float64,))
    if x.shape[0] != 3:
        raise ValueError(f"x must be (3, N) (the coordinates as rows), got {tuple(x.shape)}")
    n = x.shape[1]
    check_tensor("finite", finite, shape="(N,)", ndim=1, dtypes=(torch.bool,))
    check_tensor("az", az, shape="(N,)", ndim=1, dtypes=(torch.float64,))
    check_tensor("elev", elev, shape="(N,)", ndim=1, dtypes=(torch.float64,))
    for name, t in (("finite", finite), ("az", az), ("elev", elev)):
        if t.shape[0] != n:
            raise ValueError(f"{name} must have {n} entries (the points of x), got {t.shape[0]}")
    if isinstance(width, bool) or not isinstance(width, int) or width <= 0:
        raise ValueError(f"width must be a positive int, got {width!r}")
    device = check_same_device(x=x, finite=finite, az=az, elev=elev)
    chosen = resolve_kernel_backend("range_columns", backend, device)
    with torch.no_grad():
        if chosen == "reference":
            return _reference.range_columns(x, finite, az, elev, width, float(min_range), float(max_range))
        return torch.ops.lidarreg.range_columns(x, finite, az, elev, width, float(min_range), float(max_range))
