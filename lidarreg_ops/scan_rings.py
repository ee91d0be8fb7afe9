"""``scan_rings``: the laser of every point of a scan stored laser by laser (KITTI ``.bin``).

:func:`lidarreg.layers.projection.recover_rings` finds the rows of a range image from the order
of the points when a scan carries no ring channel: the scan sweeps the circle of azimuths once
per laser, so the azimuth steps between consecutive points, unwrapped into a phase, grow by
2 pi per laser, and every boundary then moves to the elevation jump between two lasers. It
runs for both scans of every registration of such files. The reference
(:mod:`lidarreg_ops.reference`) does it in a dozen passes over the points (``diff``,
``remainder``, ``cumsum``, ``cummax``, a gather of the candidates around every boundary); the
C++ kernel does it in one sequential pass, in float64 alike, so both give the same rings bit
for bit. The reference is the fallback, the GPU path and the test oracle. No gradient.
"""

from __future__ import annotations

import torch

from . import _library  # noqa: F401  (the schemas)
from ._backend import resolve_kernel_backend
from ._validate import check_same_device, check_tensor
from .reference import scan_rings as _reference

__all__ = ["scan_rings"]


def scan_rings(az: torch.Tensor, elev: torch.Tensor, *, max_jump: float, reach: int = 4,
               backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Rings of the points of a scan in their stored order, laser after laser.

    With ``s_i = remainder(az[i + 1] - az[i] + pi, 2 pi) - pi`` the azimuth steps (float64),
    taken with the sign of their median (the scan's direction of rotation), the phase of point
    ``i`` is ``sum_{j < i} s_j`` and its ring ``max_{j <= i} floor(phase_j / 2 pi)``. Every
    boundary between rings then moves to the largest elevation jump ``|elev[c] - elev[c - 1]|``
    of the points ``c`` within ``reach`` of it (the first largest; ``c`` clamped to ``[1, n)``),
    the moved boundaries kept in order, and the ring of a point is the number of boundaries at
    or before it.

    Args:
        az: (n,) float64 azimuths (radians) of the usable points, in their stored order.
        elev: (n,) float64 finite elevations (any unit), same order.
        max_jump: steps larger than this (radians) count as jumps (``stats[0]``).
        reach: points a boundary may move (>= 0).
        backend: ``None`` (the C++ kernel for CPU inputs, else the reference), ``"reference"``
            or ``"cpu"``.

    Returns:
        ``(ring (n,) int64, stats (2,) int64)``: the ring of every point, from 0, and ``(the
        number of steps larger than max_jump, the number of turns of the phase)``; a scan
        stored otherwise has many jumps.

    Raises:
        TypeError / ValueError: wrong dtype, shape, device, fewer than two points or a negative
            reach.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    check_tensor("az", az, shape="(n,)", ndim=1, dtypes=(torch.float64,))
    check_tensor("elev", elev, shape="(n,)", ndim=1, dtypes=(torch.float64,))
    if elev.shape != az.shape:
        raise ValueError(f"elev must have the shape of az {tuple(az.shape)}, got {tuple(elev.shape)}")
    if az.shape[0] < 2:
        raise ValueError(f"scan_rings needs at least two points, got {az.shape[0]}")
    if isinstance(reach, bool) or not isinstance(reach, int) or reach < 0:
        raise ValueError(f"reach must be an int >= 0, got {reach!r}")
    device = check_same_device(az=az, elev=elev)
    chosen = resolve_kernel_backend("scan_rings", backend, device)
    with torch.no_grad():
        if chosen == "reference":
            return _reference.scan_rings(az, elev, float(max_jump), int(reach))
        return torch.ops.lidarreg.scan_rings(az, elev, float(max_jump), int(reach))
