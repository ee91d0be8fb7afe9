"""range_columns: the C++ kernel against the reference, bit for bit, on real KITTI scans, on points
placed at the column boundaries, the range limits and the origin, on non-finite points, and bad
input; and the columns against the azimuth formula."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg_ops import range_columns

from .conftest import kitti_scan, needs_cpu_kernels


def _geometry(xyz):
    from lidarreg.layers.projection import _scan_angles

    return _scan_angles(xyz)


def _both(xyz, width=1792, min_range=1.0, max_range=120.0):
    x, finite, az, elev = _geometry(xyz)
    kw = dict(width=width, min_range=min_range, max_range=max_range)
    got = range_columns(x, finite, az, elev, backend="cpu", **kw)
    want = range_columns(x, finite, az, elev, backend="reference", **kw)
    for a, b, dtype in zip(got, want, (torch.float32, torch.int64, torch.int8, torch.float64)):
        assert a.dtype == dtype and a.shape == (xyz.shape[0],)
        assert torch.equal(a, b)
    return got


def test_real_kitti_scans_bit_for_bit():
    needs_cpu_kernels()
    for frame in (0, 3, 5):
        key, col, code, elev = _both(torch.from_numpy(kitti_scan(frame)[:, :3]))
        assert int(col.min()) >= 0 and int(col.max()) < 1792
        assert float((code == 0).float().mean()) > 0.95  # nearly every KITTI point is kept
        lo, hi = torch.quantile(elev[code == 0], torch.tensor([0.01, 0.99], dtype=torch.float64)).tolist()
        assert -26.0 < lo < -20.0 and 0.0 < hi < 3.5  # the HDL-64's field of view (+2 to -25 degrees)


def test_boundaries_limits_and_bad_points():
    needs_cpu_kernels()
    W = 8
    az = torch.arange(-W, W + 1, dtype=torch.float64) * (math.pi / W)  # every column boundary, +-pi included
    pts = [torch.stack([torch.cos(az), torch.sin(az), torch.zeros_like(az)], 1) * 5.0]
    pts.append(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0],
                             [120.0, 0.0, 0.0], [120.0, 1e-6, 0.0], [math.nan, 1.0, 1.0],
                             [math.inf, 0.0, 0.0], [-5.0, -0.0, 0.0], [-5.0, 0.0, 0.0]], dtype=torch.float64))
    xyz = torch.cat(pts)
    key, col, code, elev = _both(xyz.float(), width=W)
    _both(xyz, width=W)
    n = az.numel()
    # column = floor(W (1 - az / pi) / 2) mod W: az = pi (and -pi) at column 0
    x, finite, a, _ = _geometry(xyz)
    want = torch.remainder(torch.floor(0.5 * (1.0 - a / math.pi) * W).long(), W)
    assert torch.equal(col, want) and int(col[0]) == 0 and int(col[n - 1]) == 0
    # the origin, the z axis (r2 > 0: kept as far as the range goes), within min_range, at the limit
    assert code[n:].tolist() == [2, 0, 2, 2, 0, 3, 1, 1, 0, 0]
    assert float(key[n + 1]) == 9.0


def test_bad_input_is_named():
    x, finite = torch.zeros(3, 4, dtype=torch.float64), torch.ones(4, dtype=torch.bool)
    a = torch.zeros(4, dtype=torch.float64)
    kw = dict(width=8, min_range=1.0, max_range=10.0)
    with pytest.raises(TypeError, match="x"):
        range_columns(x.float(), finite, a, a, **kw)
    with pytest.raises(ValueError, match=r"\(3, N\)"):
        range_columns(x[:2], finite, a, a, **kw)
    with pytest.raises(ValueError, match="az must have 4"):
        range_columns(x, finite, a[:3], a, **kw)
    with pytest.raises(TypeError, match="finite"):
        range_columns(x, finite.float(), a, a, **kw)
    with pytest.raises(ValueError, match="width"):
        range_columns(x, finite, a, a, width=0, min_range=1.0, max_range=10.0)
    with pytest.raises(ValueError, match="backend"):
        range_columns(x, finite, a, a, backend="cuda", **kw)
