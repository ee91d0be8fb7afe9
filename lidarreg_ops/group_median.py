"""``group_median``: the lower median of the values of every group.

:class:`lidarreg.RangeProjection` orders the rows of a ring image by the median elevation of
each laser's points, twice for every registration of scans with ring indices (recovered or
given). In plain PyTorch that is a sort of all the points by value and by group (or a padded
table and ``nanmedian``); the C++ kernel puts each group's values side by side with a counting
sort and selects the median of each with ``std::nth_element``, in the order of ``torch.sort``
(NaN above every number), so both return the same numbers. The reference
(:mod:`lidarreg_ops.reference`) is the fallback, the GPU path and the test oracle. No gradient.
"""

from __future__ import annotations

import torch

from . import _library  # noqa: F401  (the schemas)
from ._backend import resolve_kernel_backend
from ._validate import check_same_device, check_tensor
from .reference import group_median as _reference

__all__ = ["group_median"]


def group_median(values: torch.Tensor, groups: torch.Tensor, num_groups: int | None = None, *,
                 backend: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The lower median of every group: the ``(c - 1) // 2``-th smallest of its ``c`` values.

    Args:
        values: (n,) float32 or float64; NaN sorts above every number (as in ``torch.sort``).
        groups: (n,) int64 group of every value, in ``[0, num_groups)``.
        num_groups: G; None for ``groups.max() + 1`` (0 without values).
        backend: ``None`` (the C++ kernel for CPU inputs, else the reference), ``"reference"``
            or ``"cpu"``.

    Returns:
        ``(median (G,), count (G,) int64)``: the lower median of each group, in the dtype of
        ``values`` (NaN for an empty group), and the number of its values. ``-0.0`` and
        ``0.0`` are equal, so either may stand for the other.

    Raises:
        TypeError / ValueError: wrong dtype, shape or device, or a group outside ``[0, G)``.
        BackendUnavailableError: ``backend="cpu"`` where the kernel cannot run.
    """
    check_tensor("values", values, shape="(n,)", ndim=1, dtypes=(torch.float32, torch.float64))
    check_tensor("groups", groups, shape="(n,)", ndim=1, dtypes=(torch.int64,))
    if groups.shape != values.shape:
        raise ValueError(f"groups must have the shape of values {tuple(values.shape)}, got {tuple(groups.shape)}")
    device = check_same_device(values=values, groups=groups)
    if groups.numel():
        lo, hi = (int(v) for v in torch.aminmax(groups))
    else:
        lo, hi = 0, -1
    if num_groups is None:
        num_groups = hi + 1
    if isinstance(num_groups, bool) or not isinstance(num_groups, int) or num_groups < 0:
        raise ValueError(f"num_groups must be an int >= 0, got {num_groups!r}")
    if lo < 0 or hi >= num_groups:
        raise ValueError(f"groups must lie in [0, num_groups = {num_groups}), got values in [{lo}, {hi}]")
    chosen = resolve_kernel_backend("group_median", backend, device)
    with torch.no_grad():
        if chosen == "reference":
            return _reference.group_median(values, groups, num_groups)
        return torch.ops.lidarreg.group_median(values, groups, num_groups)
