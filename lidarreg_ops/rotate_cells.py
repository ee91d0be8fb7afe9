"""``rotate_cells``: bird's-eye-view cell maps turned about their centre, many yaws at once.

The yaw search of :class:`lidarreg.BEVPoseSearch` and the rival search of
:class:`lidarreg.layers.confidence.PoseConfidence` turn a structure map by every candidate
yaw (240 and 120 of them on the bundled network's 80 x 80 maps) before counting overlaps
(:func:`lidarreg_ops.shift_overlap`). In plain PyTorch that is a dozen operations on
``cells x yaws`` arrays and a scatter; the C++ kernel lists the set cells of each map once and
writes the turned maps in parallel, with the reference's float32 arithmetic in its order, so
the maps are the same bit for bit. The reference (:mod:`lidarreg_ops.reference`) is the
fallback, the GPU path and the test oracle. The op has no gradient.
"""

from __future__ import annotations

import torch

from . import _build, _library  # noqa: F401
from ._backend import resolve_backend
from ._validate import check_same_device, check_tensor
from .reference import rotate_cells as _reference

__all__ = ["rotate_cells"]

_CHOICES = ("reference", "cpu")


def _kernel_available(backend: str) -> str | None:
    return _build.kernel_unavailable_reason("rotate_cells", backend)


def rotate_cells(
    cells: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    centre: torch.Tensor | None = None,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """Each (G, G) map turned by Y rotations: a set cell ``(i, j)``, centre
    ``(x, v) = (i + 1/2 - G/2, j + 1/2 - G/2)`` in cells, sets ``out[b, y, r, c]`` with
    ``r = floor(cos x - sin v + G/2) + centre[b, 0]``, ``c = floor(sin x + cos v + G/2) + centre[b, 1]``
    (nearest-cell resampling of the set cells' centres), where that is inside the map.

    Args:
        cells: (B, G, G) bool maps.
        cos, sin: (B, Y) float32: the cosines and sines of each map's Y yaws.
        centre: optional (B, 2) int64 whole cells added to every turned cell's (row, column).
        backend: ``None`` (the C++ kernel for CPU inputs, else the reference), ``"reference"``
            or ``"cpu"``.

    Returns:
        (B, Y, G, G) bool, without gradient.

    Raises:
        TypeError / ValueError: wrong dtype, shape or device.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    check_tensor("cells", cells, shape="(B, G, G)", ndim=3, dtypes=(torch.bool,))
    if cells.shape[1] != cells.shape[2]:
        raise ValueError(f"cells must be square maps (B, G, G), got {tuple(cells.shape)}")
    check_tensor("cos", cos, shape="(B, Y)", ndim=2, dtypes=(torch.float32,))
    check_tensor("sin", sin, shape="(B, Y)", ndim=2, dtypes=(torch.float32,))
    if cos.shape != sin.shape or cos.shape[0] != cells.shape[0]:
        raise ValueError(f"cos and sin must both be (B, Y) with B = {cells.shape[0]}, got {tuple(cos.shape)} and "
                         f"{tuple(sin.shape)}")
    tensors = dict(cells=cells, cos=cos, sin=sin)
    if centre is not None:
        check_tensor("centre", centre, shape="(B, 2)", ndim=2, dtypes=(torch.int64,))
        if tuple(centre.shape) != (cells.shape[0], 2):
            raise ValueError(f"centre must be ({cells.shape[0]}, 2), got {tuple(centre.shape)}")
        tensors["centre"] = centre
    device = check_same_device(**tensors)
    if backend is not None and backend not in _CHOICES:
        raise ValueError(f"rotate_cells: backend must be None or one of {_CHOICES}, got {backend!r}")
    chosen = resolve_backend("rotate_cells", backend, device, _kernel_available, _CHOICES)
    with torch.no_grad():
        if chosen == "reference":
            return _reference.rotate_cells(cells, cos, sin, centre)
        return torch.ops.lidarreg.rotate_cells(cells, cos, sin, centre)
