"""group_median: the C++ kernel against the reference (the same numbers) and against a per-group
``torch.median``, on random groups, ties, NaN, empty and single-value groups, the rings of real
KITTI scans, and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg_ops import group_median
from lidarreg_ops.reference import group_median as reference

from .conftest import kitti_scan, needs_cpu_kernels


def _both(values, groups, num_groups=None):
    got = group_median(values, groups, num_groups, backend="cpu")
    want = group_median(values, groups, num_groups, backend="reference")
    G = int(groups.max()) + 1 if num_groups is None and groups.numel() else (num_groups or 0)
    assert got[0].dtype == values.dtype and got[0].shape == (G,) and got[1].dtype == torch.int64
    assert torch.equal(got[0].nan_to_num(7e7), want[0].nan_to_num(7e7)) and torch.equal(got[1], want[1])
    return got


def _per_group(values, groups, G):
    """The oracle: torch.median (the lower median) of each group's values, NaN where empty."""
    out = torch.full((G,), math.nan, dtype=values.dtype)
    for k in range(G):
        v = values[groups == k]
        if v.numel():
            out[k] = v.sort().values[(v.numel() - 1) // 2]
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("seed", [0, 1])
def test_random_groups_match_the_reference_and_a_per_group_median(dtype, seed):
    needs_cpu_kernels()
    g = torch.Generator().manual_seed(seed)
    n, G = 5000, 23
    values = torch.randn(n, generator=g, dtype=torch.float64).to(dtype)
    groups = torch.randint(0, G, (n,), generator=g)
    groups[groups == 5] = 6  # an empty group
    groups[0] = 11
    groups[groups == 11] = 12
    groups[0] = 11  # a group of one value
    median, count = _both(values, groups, G + 2)  # two empty groups at the end
    assert torch.equal(count, torch.bincount(groups, minlength=G + 2))
    want = _per_group(values, groups, G + 2)
    assert torch.equal(median.nan_to_num(7e7), want.nan_to_num(7e7))
    assert math.isnan(median[5]) and median[11] == values[0] and math.isnan(median[-1])


def test_ties_nan_and_even_counts():
    needs_cpu_kernels()
    values = torch.tensor([3.0, 1.0, 2.0, 2.0, math.nan, 5.0, math.nan, math.nan, 0.5, 0.5], dtype=torch.float64)
    groups = torch.tensor([0, 0, 0, 0, 1, 1, 2, 2, 3, 3])
    median, count = _both(values, groups)
    # group 0 {1, 2, 2, 3}: the lower median 2; group 1 {5, NaN}: NaN sorts last, so 5;
    # group 2 {NaN, NaN}: NaN; group 3 {0.5, 0.5}: 0.5
    assert median[0] == 2.0 and median[1] == 5.0 and math.isnan(median[2]) and median[3] == 0.5
    assert count.tolist() == [4, 2, 2, 2]


def test_empty_input_and_no_groups():
    needs_cpu_kernels()
    empty = torch.zeros(0, dtype=torch.float64)
    median, count = _both(empty, torch.zeros(0, dtype=torch.long), 3)
    assert torch.isnan(median).all() and count.tolist() == [0, 0, 0]
    median, count = group_median(empty, torch.zeros(0, dtype=torch.long))
    assert median.shape == (0,) and count.shape == (0,)


def test_the_rings_of_real_kitti_scans():
    needs_cpu_kernels()
    from lidarreg.layers.projection import _rings_from_order, _scan_angles

    for frame in (0, 5):
        geometry = _scan_angles(torch.from_numpy(kitti_scan(frame)[:, :3]))
        ring = _rings_from_order(geometry, 64)
        ok = ring >= 0
        elev = torch.rad2deg(geometry[3][ok])
        median, count = _both(elev, ring[ok])
        assert count.numel() == 64 and bool((count > 0).all())
        assert torch.equal(median, _per_group(elev, ring[ok], 64))
        # the HDL-64's lasers run from about +2 to -25 degrees
        assert 1.0 < float(median.max()) < 3.0 and -26.0 < float(median.min()) < -23.0


def test_bad_input_is_named():
    v, g = torch.zeros(4), torch.zeros(4, dtype=torch.long)
    with pytest.raises(TypeError, match="values"):
        group_median(v.long(), g)
    with pytest.raises(TypeError, match="groups"):
        group_median(v, g.int())
    with pytest.raises(ValueError, match="groups must have the shape"):
        group_median(v, g[:3])
    with pytest.raises(ValueError, match=r"\[0, num_groups = 2\)"):
        group_median(v, torch.tensor([0, 1, 2, 0]), 2)
    with pytest.raises(ValueError, match=r"\[0, num_groups"):
        group_median(v, torch.tensor([0, -1, 0, 0]))
    with pytest.raises(ValueError, match="num_groups"):
        group_median(v, g, -1)
    with pytest.raises(ValueError, match="backend"):
        group_median(v, g, backend="cuda")
