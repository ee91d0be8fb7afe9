"""Plain-PyTorch reference of :func:`lidarreg_ops.group_median`."""

from __future__ import annotations

import math

import torch

__all__ = ["group_median"]


def group_median(values: torch.Tensor, groups: torch.Tensor, num_groups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The lower median of the values of every group, by one stable sort on values, then groups.

    Args:
        values: (n,) float32 or float64 (NaN sorts above every number, as in ``torch.sort``).
        groups: (n,) int64 group of every value, in ``[0, num_groups)``.
        num_groups: G.

    Returns:
        ``(median (G,), count (G,) int64)``: the ``(count - 1) // 2``-th smallest value of each
        group (NaN for an empty group) and the number of values in it.
    """
    count = torch.bincount(groups, minlength=num_groups)
    median = values.new_full((num_groups,), math.nan)
    if values.numel() == 0:
        return median, count
    order = torch.argsort(values, stable=True)
    order = order[torch.argsort(groups[order], stable=True)]
    start = torch.cumsum(count, 0) - count
    present = count > 0
    pick = (start + torch.div(count - 1, 2, rounding_mode="floor"))[present]
    median[present] = values[order[pick]]
    return median, count
