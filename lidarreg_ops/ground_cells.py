"""``cell_lowest_z`` and ``cell_plane_sums``: the ground candidates of every cell of a grid.

:func:`lidarreg.layers.ground.ground_plane` fits the ground of a scan to the lowest point of
every cell of a ring around the sensor, then twice to the mean of every cell's points near the
plane; it runs once for both scans of every registration, over their two hundred thousand
points. The references (:mod:`lidarreg_ops.reference`) select the ring's points and reduce
them with ``scatter_reduce``, ``index_add_`` and ``bincount``, some twenty passes over the
points; the C++ kernels visit every point once per call. Both compute in float32 alike and the
kernels add a cloud's points in their order, as ``index_add_`` does, so every backend gives the
same results bit for bit. The references are the fallback, the GPU path and the test oracle.
The ops have no gradient.

The ring and the grid, shared by both ops: a point ``(x, y, z)`` of cloud ``b`` takes part
when it is valid, ``r_min^2 <= x^2 + y^2 < r_max^2`` (float32) and ``z`` is finite; its cell is
``(i, j) = (floor((x + r_max) / cell), floor((y + r_max) / cell))`` (float32, clamped to
``[0, G)``), flat ``i * G + j``, on the ``G x G`` grid over ``[-r_max, r_max)^2`` with ``G =
ceil(2 r_max / cell)``.
"""

from __future__ import annotations

import math

import torch

from . import _library  # noqa: F401  (the schemas)
from ._backend import resolve_kernel_backend
from ._validate import check_same_device, check_tensor
from .reference import ground_cells as _reference

__all__ = ["cell_lowest_z", "cell_plane_sums"]


def _grid(cell: float, r_min: float, r_max: float) -> int:
    """``G = ceil(2 r_max / cell)``, the side of the grid, after checking the ring and the cell."""
    for name, value in (("cell", cell), ("r_min", r_min), ("r_max", r_max)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
    if not (cell > 0 and 0 <= r_min < r_max):
        raise ValueError(f"the ground cells need cell > 0 and 0 <= r_min < r_max, got cell={cell}, r_min={r_min}, "
                         f"r_max={r_max}")
    return int(math.ceil(2 * r_max / cell))


def _check_points(xyz: torch.Tensor, mask: torch.Tensor) -> None:
    check_tensor("xyz", xyz, shape="(B, N, 3)", ndim=3, last=3, dtypes=(torch.float32,))
    check_tensor("mask", mask, shape="(B, N)", ndim=2, dtypes=(torch.bool,))
    if mask.shape != xyz.shape[:2]:
        raise ValueError(f"mask must have shape {tuple(xyz.shape[:2])} (B, N) of xyz, got {tuple(mask.shape)}")


def cell_lowest_z(xyz: torch.Tensor, mask: torch.Tensor, *, cell: float, r_min: float, r_max: float,
                  backend: str | None = None) -> torch.Tensor:
    """The lowest z of the points of every cell of the ring (module docstring).

    Args:
        xyz: (B, N, 3) float32 points (x, y in the grid's plane, z up).
        mask: (B, N) bool, the valid points.
        cell: side of a cell (m, > 0).
        r_min, r_max: the ring of horizontal distances (m, ``0 <= r_min < r_max``).
        backend: ``None`` (the C++ kernel for CPU inputs, else the reference), ``"reference"``
            or ``"cpu"``.

    Returns:
        (B, G * G) float32, ``+inf`` for a cell without a point; without gradient.

    Raises:
        TypeError / ValueError: wrong dtype, shape, device or ring.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    _check_points(xyz, mask)
    G = _grid(cell, r_min, r_max)
    device = check_same_device(xyz=xyz, mask=mask)
    chosen = resolve_kernel_backend("cell_lowest_z", backend, device)
    with torch.no_grad():
        if chosen == "reference":
            return _reference.cell_lowest_z(xyz, mask, float(cell), float(r_min), float(r_max), G)
        return torch.ops.lidarreg.cell_lowest_z(xyz, mask, float(cell), float(r_min), float(r_max), G)


def cell_plane_sums(xyz: torch.Tensor, mask: torch.Tensor, coef: torch.Tensor, *, cell: float, r_min: float,
                    r_max: float, band: float, backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The sums and the count of every cell's points of the ring near their cloud's plane.

    A point takes part where ``|z - (a x + b y + c)| < band`` (float32, in this order) for its
    cloud's ``coef = (a, b, c)``.

    Args:
        xyz: (B, N, 3) float32 points; mask: (B, N) bool.
        coef: (B, 3) float32 planes ``z = a x + b y + c``.
        cell, r_min, r_max: as :func:`cell_lowest_z`.
        band: the largest vertical distance from the plane (m, > 0; not reached).
        backend: as :func:`cell_lowest_z`.

    Returns:
        ``(sums (B, G * G, 3) float32, count (B, G * G) int64)``: the sums of x, y and z of
        the points taken (each cloud's in its order) and how many there are; no gradient.

    Raises:
        TypeError / ValueError: wrong dtype, shape, device, ring or band.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    _check_points(xyz, mask)
    check_tensor("coef", coef, shape="(B, 3)", ndim=2, last=3, dtypes=(torch.float32,))
    if coef.shape[0] != xyz.shape[0]:
        raise ValueError(f"coef must have shape ({xyz.shape[0]}, 3), one plane per cloud, got {tuple(coef.shape)}")
    if isinstance(band, bool) or not isinstance(band, (int, float)) or not band > 0:
        raise ValueError(f"band must be a positive number, got {band!r}")
    G = _grid(cell, r_min, r_max)
    device = check_same_device(xyz=xyz, mask=mask, coef=coef)
    chosen = resolve_kernel_backend("cell_plane_sums", backend, device)
    with torch.no_grad():
        if chosen == "reference":
            return _reference.cell_plane_sums(xyz, mask, coef, float(cell), float(r_min), float(r_max), G, float(band))
        return torch.ops.lidarreg.cell_plane_sums(xyz, mask, coef, float(cell), float(r_min), float(r_max), G,
                                                  float(band))
