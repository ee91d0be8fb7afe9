"""``shift_overlap``: overlap counts of sparse masks with an image over a window of shifts.

The yaw-and-translation search of :class:`lidarreg.BEVPoseSearch` scores every candidate yaw
by how many of the source's structure cells, rotated by that yaw, land on structure cells of
the target's map, for every shift of up to ``S`` cells. A dense convolution spends
``(2S + 1)^2 H W`` multiply-adds per yaw whatever the maps hold; the C++ kernel visits the set
cells of each mask only (a rotated structure map is about a tenth set) and adds, per cell, one
contiguous row of ``2S + 1`` shifts of bytes at a time into 16-bit counters. The reference
(:mod:`lidarreg_ops.reference`) is the dense convolution: the fallback, the GPU path and the
test oracle. Counts are integers, so every backend gives the same values. The op has no
gradient.
"""

from __future__ import annotations

import torch

from . import _build, _library  # noqa: F401
from ._backend import resolve_backend
from ._validate import check_same_device, check_tensor
from .reference import shift_overlap as _reference

__all__ = ["shift_overlap"]

_CHOICES = ("reference", "cpu")
_MAX_SHIFT = 512  # the kernel's row of shifts (2S + 1 counters) lives on the stack


def _kernel_available(backend: str) -> str | None:
    return _build.kernel_unavailable_reason("shift_overlap", backend)


def shift_overlap(
    image: torch.Tensor,
    kernels: torch.Tensor,
    max_shift: int,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """``out[b, y, S + di, S + dj] = #{(u, v): kernels[b, y, u, v] and image[b, u + di, v + dj]}``.

    For every shift ``|di|, |dj| <= S = max_shift``, the image being false outside its H x W
    cells: the cross-correlation of 0 / 1 maps (``torch.nn.functional.conv2d`` of the
    zero-padded image), as exact counts.

    Args:
        image: (B, H, W) bool.
        kernels: (B, Y, H, W) bool: Y masks per image, best sparse (the kernel's cost grows
            with their set cells).
        max_shift: S >= 0, in cells (the C++ kernel takes S <= 512).
        backend: ``None`` (the C++ kernel for CPU inputs it takes, else the reference),
            ``"reference"`` or ``"cpu"``.

    Returns:
        (B, Y, 2S + 1, 2S + 1) int32, without gradient.

    Raises:
        TypeError / ValueError: wrong dtype, shape, device or shift.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    check_tensor("image", image, shape="(B, H, W)", ndim=3, dtypes=(torch.bool,))
    check_tensor("kernels", kernels, shape="(B, Y, H, W)", ndim=4, dtypes=(torch.bool,))
    if kernels.shape[0] != image.shape[0] or kernels.shape[2:] != image.shape[1:]:
        raise ValueError(f"kernels (B, Y, H, W) must match image (B, H, W), got {tuple(kernels.shape)} and "
                         f"{tuple(image.shape)}")
    if isinstance(max_shift, bool) or not isinstance(max_shift, int) or max_shift < 0:
        raise ValueError(f"max_shift must be a non-negative int, got {max_shift!r}")
    device = check_same_device(image=image, kernels=kernels)
    if backend is not None and backend not in _CHOICES:
        raise ValueError(f"shift_overlap: backend must be None or one of {_CHOICES}, got {backend!r}")
    if max_shift > _MAX_SHIFT:
        if backend == "cpu":
            raise ValueError(f"shift_overlap: backend='cpu' takes max_shift <= {_MAX_SHIFT}, got {max_shift}")
        chosen = "reference"
    else:
        chosen = resolve_backend("shift_overlap", backend, device, _kernel_available, _CHOICES)
    with torch.no_grad():
        if chosen == "reference":
            return _reference.shift_overlap(image, kernels, max_shift)
        return torch.ops.lidarreg.shift_overlap(image, kernels, max_shift)
