"""cell_lowest_z and cell_plane_sums: the C++ kernels against the references (bit for bit), points
on the ring's and the cells' borders, non-finite points, hand-made cells, real KITTI scans, the
ground plane they feed, and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg_ops import cell_lowest_z, cell_plane_sums
from lidarreg_ops.reference import ground_cells as reference

from .conftest import compiled_backends, kitti_scan, needs_cpu_kernels


def _cloud(B, N, spread, seed):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randn(B, N, 3, generator=g) * spread
    xyz[..., 2] = xyz[..., 2] * 0.05 - 1.7 + 0.02 * xyz[..., 0]  # a tilted road, under the sensor
    mask = torch.rand(B, N, generator=g) > 0.2
    # points on cell borders and on the ring's circles, and non-finite ones
    xyz[:, :50, :2] = torch.randint(-40, 41, (B, 50, 2), generator=g).float() * 0.5
    xyz[:, 50:60, 0], xyz[:, 50:60, 1] = 2.0, 0.0
    xyz[:, 60:70, 0], xyz[:, 60:70, 1] = 0.0, -20.0
    xyz[:, 70:80, 2] = float("nan")
    xyz[:, 80:90, 0] = float("inf")
    xyz[:, 90:100, 1] = -float("nan")
    return xyz, mask


CASES = [
    (1, 5000, 10.0, 1.0, 2.0, 20.0),   # the ground plane's ring
    (2, 4000, 15.0, 1.0, 2.0, 20.0),   # a batch (the pair of a registration)
    (3, 3000, 8.0, 0.5, 0.0, 12.0),    # fine cells, from the sensor on
    (1, 2000, 30.0, 3.0, 5.0, 40.0),   # a cell that does not divide the ring
]


@pytest.mark.parametrize("B,N,spread,cell,r_min,r_max", CASES)
def test_kernels_match_the_references_bit_for_bit(B, N, spread, cell, r_min, r_max):
    needs_cpu_kernels()
    xyz, mask = _cloud(B, N, spread, seed=N + B)
    ring = dict(cell=cell, r_min=r_min, r_max=r_max)
    G = int(math.ceil(2 * r_max / cell))
    low = cell_lowest_z(xyz, mask, **ring, backend="cpu")
    assert low.shape == (B, G * G) and low.dtype == torch.float32
    assert torch.equal(low, reference.cell_lowest_z(xyz, mask, cell, r_min, r_max, G))
    assert torch.equal(low, cell_lowest_z(xyz, mask, **ring))  # the default backend
    coef = torch.tensor([[0.02, 0.0, -1.7], [0.0, 0.01, -1.6], [0.5, -0.5, 3.0]])[:B].contiguous()
    for band in (0.1, 0.5, 100.0):
        sums, count = cell_plane_sums(xyz, mask, coef, **ring, band=band, backend="cpu")
        want_sums, want_count = reference.cell_plane_sums(xyz, mask, coef, cell, r_min, r_max, G, band)
        assert sums.shape == (B, G * G, 3) and count.dtype == torch.int64
        assert torch.equal(sums, want_sums) and torch.equal(count, want_count)
    assert 0 < int(count.sum()) < int(mask.sum())  # the wide band takes every point of the ring, no other


def test_hand_cells():
    # 4 x 4 cells over [-2, 2)^2, the ring 0.5 <= r < 2
    xyz = torch.tensor([[[0.6, 0.1, -1.0], [0.9, 0.9, -1.2], [0.7, 0.2, 0.5], [0.1, 0.1, -3.0],
                         [1.9, 0.0, -1.0], [0.0, 2.0, -1.0], [-1.5, -0.6, -0.9], [0.5, 0.0, -1.1],
                         [-1.2, 1.2, -1.0]]])
    mask = torch.tensor([[True, True, True, True, True, True, True, True, False]])
    coef = torch.tensor([[0.0, 0.0, -1.0]])
    for backend in ["reference"] + (["cpu"] if "cpu" in compiled_backends() else []):
        low = cell_lowest_z(xyz, mask, cell=1.0, r_min=0.5, r_max=2.0, backend=backend)[0].view(4, 4)
        assert float(low[2, 2]) == pytest.approx(-1.2)  # (0.6, 0.1), (0.9, 0.9), (0.7, 0.2) and (0.5, 0.0)
        assert float(low[3, 2]) == -1.0  # (1.9, 0.0)
        assert float(low[0, 1]) == pytest.approx(-0.9)  # (-1.5, -0.6)
        # (0.1, 0.1) is inside r_min, (0.0, 2.0) on r_max, the last point masked
        assert int(torch.isfinite(low).sum()) == 3
        sums, count = cell_plane_sums(xyz, mask, coef, cell=1.0, r_min=0.5, r_max=2.0, band=0.15, backend=backend)
        count = count[0].view(4, 4)
        assert int(count[2, 2]) == 2 and int(count[3, 2]) == 1 and int(count[0, 1]) == 1 and int(count.sum()) == 4
        assert torch.allclose(sums[0].view(4, 4, 3)[2, 2], torch.tensor([1.1, 0.1, -2.1]))  # (0.6, 0.1) and (0.5, 0)


def test_real_kitti_scans_and_their_ground():
    needs_cpu_kernels()
    from lidarreg.layers.ground import ground_plane

    scans = torch.stack([torch.from_numpy(kitti_scan(f)[:120000, :3]) for f in (0, 5)])
    mask = torch.ones(scans.shape[:2], dtype=torch.bool)
    low = cell_lowest_z(scans, mask, cell=1.0, r_min=2.0, r_max=20.0, backend="cpu")
    assert torch.equal(low, reference.cell_lowest_z(scans, mask, 1.0, 2.0, 20.0, 40))
    coef = torch.tensor([[0.0, 0.0, -1.73], [0.0, 0.0, -1.73]])
    got = cell_plane_sums(scans, mask, coef, cell=1.0, r_min=2.0, r_max=20.0, band=0.1, backend="cpu")
    want = reference.cell_plane_sums(scans, mask, coef, 1.0, 2.0, 20.0, 40, 0.1)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    plane = ground_plane(scans, mask)
    assert bool(plane.valid.all())
    assert torch.allclose(plane.height, torch.tensor([-1.73, -1.73]), atol=0.1)  # the HDL-64 is 1.73 m up
    assert float(plane.normal[:, 2].min()) > math.cos(math.radians(3.0))


def test_bad_input_is_named():
    xyz, mask, coef = torch.zeros(1, 10, 3), torch.ones(1, 10, dtype=torch.bool), torch.zeros(1, 3)
    ring = dict(cell=1.0, r_min=1.0, r_max=4.0)
    with pytest.raises(TypeError, match="xyz"):
        cell_lowest_z(xyz.double(), mask, **ring)
    with pytest.raises(ValueError, match="mask"):
        cell_lowest_z(xyz, mask[:, :5], **ring)
    with pytest.raises(ValueError, match="r_min < r_max"):
        cell_lowest_z(xyz, mask, cell=1.0, r_min=4.0, r_max=4.0)
    with pytest.raises(ValueError, match="cell"):
        cell_lowest_z(xyz, mask, cell=0.0, r_min=1.0, r_max=4.0)
    with pytest.raises(ValueError, match="coef"):
        cell_plane_sums(xyz, mask, torch.zeros(2, 3), **ring, band=0.1)
    with pytest.raises(ValueError, match="band"):
        cell_plane_sums(xyz, mask, coef, **ring, band=0.0)
    with pytest.raises(ValueError, match="backend"):
        cell_plane_sums(xyz, mask, coef, **ring, band=0.1, backend="cuda")
