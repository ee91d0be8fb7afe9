"""``window_moments``: the count, mean offset and covariance of the image points in a window
around every centre of a grid of blocks.

:func:`lidarreg.layers.surfels.block_planes` fits the plane of every point of a pyramid level
(one point per block of ``sh x sw`` pixels of the dense range image) to the image points of a
window around its block that lie within a radius of it. The reference
(:mod:`lidarreg_ops.reference`) unfolds every window of the image into one tensor and reduces
it in a dozen passes; the C++ kernel visits each window once per centre and accumulates the
moments in registers. Both compute in float64 (the offsets of float32 points from their
centre are exact), so they agree to the last bits of the sums and exactly in the counts. The
reference is the fallback, the GPU path and the test oracle. The op has no gradient.
"""

from __future__ import annotations

import torch

from . import _library  # noqa: F401  (the schemas)
from ._backend import resolve_kernel_backend
from ._validate import check_same_device, check_tensor
from .reference import window_moments as _reference

__all__ = ["window_moments"]


def _pair(value, name: str, minimum: int) -> tuple[int, int]:
    try:
        a, b = value
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a pair of ints, got {value!r}") from None
    if any(isinstance(v, bool) or not isinstance(v, int) or v < minimum for v in (a, b)):
        raise ValueError(f"{name} must be a pair of ints >= {minimum}, got {value!r}")
    return int(a), int(b)


def window_moments(
    image: torch.Tensor,
    mask: torch.Tensor,
    centres: torch.Tensor,
    radius: float,
    *,
    block: tuple[int, int],
    window: tuple[int, int],
    dilation: tuple[int, int] = (1, 1),
    offset: tuple[int, int] = (0, 0),
    wrap: bool = True,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Moments of the image points near every centre, over the centre's window of pixels.

    Centre ``(b, r, c)`` reads the ``kr x kc`` pixels ``(r sh - ph + a dh, c sw - pw + e dw)``
    (``a < kr``, ``e < kc``) of image ``b``: rows outside the image are empty; columns wrap
    around the block grid's width ``max(w sw, W)`` with ``wrap`` (a 360-degree scan), else
    those outside it are empty; columns of the grid past the image (the last block's padding)
    are empty. Of these, the valid pixels whose point lies within ``radius`` of the centre
    (``|p - centre|^2 <= radius^2``, in float64) take part.

    Args:
        image: (B, H, W, 3) float32 points; ignored where ``mask`` is False.
        mask: (B, H, W) bool.
        centres: (B, h, w, 3) float32, one per block.
        radius: metres (> 0).
        block: ``(sh, sw)`` pixels of a block.
        window: ``(kr, kc)`` pixels read per centre.
        dilation: ``(dh, dw)``: every ``dh``-th row and ``dw``-th column.
        offset: ``(ph, pw)``: the window starts this many pixels before the block.
        wrap: columns wrap around.
        backend: ``None`` (the C++ kernel for CPU inputs, else the reference), ``"reference"``
            or ``"cpu"``.

    Returns:
        ``(count (B, h, w) int32, mean (B, h, w, 3) float64, cov (B, h, w, 6) float64, rows
        (B, h, w) int32)``: the number of points taken, the mean of their offsets ``d`` from
        the centre, ``E[d d^T] - E[d] E[d]^T`` as (xx, xy, xz, yy, yz, zz) (zeros without a
        point) and how many of the ``kr`` rows read hold a point taken.

    Raises:
        TypeError / ValueError: wrong dtype, shape, device or setting.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    check_tensor("image", image, shape="(B, H, W, 3)", ndim=4, last=3, dtypes=(torch.float32,))
    check_tensor("mask", mask, shape="(B, H, W)", ndim=3, dtypes=(torch.bool,))
    check_tensor("centres", centres, shape="(B, h, w, 3)", ndim=4, last=3, dtypes=(torch.float32,))
    if mask.shape != image.shape[:3]:
        raise ValueError(f"mask must have shape {tuple(image.shape[:3])} (B, H, W) of image, got {tuple(mask.shape)}")
    if centres.shape[0] != image.shape[0]:
        raise ValueError(f"centres must have the batch size of image ({image.shape[0]}), got {tuple(centres.shape)}")
    if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not radius > 0:
        raise ValueError(f"radius must be a positive number, got {radius!r}")
    block, window = _pair(block, "block", 1), _pair(window, "window", 1)
    dilation, offset = _pair(dilation, "dilation", 1), _pair(offset, "offset", 0)
    device = check_same_device(image=image, mask=mask, centres=centres)
    chosen = resolve_kernel_backend("window_moments", backend, device)
    with torch.no_grad():
        if chosen == "reference":
            return _reference.window_moments(image, mask, centres, float(radius), block, window, dilation, offset,
                                             bool(wrap))
        return torch.ops.lidarreg.window_moments(image, mask, centres, float(radius), *block, *window, *dilation,
                                                 *offset, bool(wrap))
