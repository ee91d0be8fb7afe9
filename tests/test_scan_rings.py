"""scan_rings: the C++ kernel against the reference (bit for bit) on real KITTI scans, on synthetic
scans turning either way with jitter across the seam and dropped points, on shuffled points,
and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg_ops import scan_rings
from lidarreg_ops.reference import scan_rings as reference

from .conftest import kitti_scan, needs_cpu_kernels

MAX_JUMP = math.radians(5.0)


def _both(az, elev, reach=4):
    got = scan_rings(az, elev, max_jump=MAX_JUMP, reach=reach, backend="cpu")
    want = reference.scan_rings(az, elev, MAX_JUMP, reach)
    assert got[0].dtype == torch.int64 and got[0].shape == az.shape and got[1].shape == (2,)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    return got


def _synthetic(lasers, per_laser, sign, seed, drop=0.0):
    """A scan stored laser by laser: each laser sweeps the circle once from a random start, with
    azimuth jitter (back and forth across the +-pi seam), elevations a beam apart and noisy."""
    g = torch.Generator().manual_seed(seed)
    az, elev = [], []
    start = float(torch.rand((), generator=g)) * 2 * math.pi
    for laser in range(lasers):
        t = torch.linspace(0, 2 * math.pi, per_laser + 1, dtype=torch.float64)[:-1]
        a = start + sign * t + torch.randn(per_laser, generator=g, dtype=torch.float64) * 1e-3
        az.append(torch.remainder(a + math.pi, 2 * math.pi) - math.pi)
        elev.append(2.0 - 0.4 * laser + torch.randn(per_laser, generator=g, dtype=torch.float64) * 0.01)
    az, elev = torch.cat(az), torch.cat(elev)
    if drop:
        keep = torch.rand(az.shape, generator=g) > drop
        az, elev = az[keep], elev[keep]
    return az, elev


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("drop", [0.0, 0.3])
def test_synthetic_scans_bit_for_bit_and_their_lasers(sign, drop):
    needs_cpu_kernels()
    az, elev = _synthetic(16, 500, sign, seed=int(10 * drop) + (sign > 0), drop=drop)
    ring, stats = _both(az, elev)
    assert int(stats[1]) == 16 and int(stats[0]) <= 2  # (a run of dropped points can pass 5 degrees)
    # the boundaries land on the elevation jumps between lasers: every ring is one laser
    truth = torch.cumsum((elev.diff().abs() > 0.2).long(), 0)
    assert torch.equal(ring[1:], truth) and int(ring[0]) == 0


def test_real_kitti_scans_bit_for_bit():
    needs_cpu_kernels()
    from lidarreg.layers.projection import _scan_angles

    for frame in (0, 3, 5):
        x, finite, az, elev = _scan_angles(torch.from_numpy(kitti_scan(frame)[:, :3]))
        sel = (finite & ((x[0] != 0) | (x[1] != 0))).nonzero().squeeze(1)
        ring, stats = _both(az[sel], elev[sel])
        assert int(stats[1]) == 64 and int(ring.max()) == 63  # the HDL-64's lasers
        assert float(stats[0]) / (sel.numel() - 1) < 0.01


@pytest.mark.parametrize("reach", [0, 1, 4])
def test_shuffled_points_jump_and_any_reach_agrees(reach):
    needs_cpu_kernels()
    az, elev = _synthetic(8, 300, 1.0, seed=7)
    perm = torch.randperm(az.numel(), generator=torch.Generator().manual_seed(1))
    ring, stats = _both(az[perm], elev[perm], reach=reach)
    assert float(stats[0]) / (az.numel() - 1) > 0.5  # a shuffled scan is no scan order
    _both(az, elev, reach=reach)
    two = _both(az[:2], elev[:2], reach=reach)  # the smallest scan
    assert two[0].tolist() == [0, 0]


def test_bad_input_is_named():
    az, elev = torch.zeros(10, dtype=torch.float64), torch.zeros(10, dtype=torch.float64)
    with pytest.raises(TypeError, match="az"):
        scan_rings(az.float(), elev, max_jump=MAX_JUMP)
    with pytest.raises(ValueError, match="elev"):
        scan_rings(az, elev[:5], max_jump=MAX_JUMP)
    with pytest.raises(ValueError, match="two points"):
        scan_rings(az[:1], elev[:1], max_jump=MAX_JUMP)
    with pytest.raises(ValueError, match="reach"):
        scan_rings(az, elev, max_jump=MAX_JUMP, reach=-1)
    with pytest.raises(ValueError, match="backend"):
        scan_rings(az, elev, max_jump=MAX_JUMP, backend="cuda")
