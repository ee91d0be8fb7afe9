"""cell_height_span: the C++ kernel against the scatter_reduce reference (bit for bit), points on
cell borders and outside the grid, non-finite points, hand-made cells, real KITTI scans and bad
input."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg_ops import cell_height_span
from lidarreg_ops.reference import cell_height_span as reference

from .conftest import compiled_backends, kitti_scan, needs_cpu_kernels


def _cloud(B, N, spread, seed):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randn(B, N, 3, generator=g) * spread
    mask = torch.rand(B, N, generator=g) > 0.2
    # points exactly on cell borders, at the grid's edges, and non-finite ones
    xyz[:, :50, :2] = torch.randint(-12, 13, (B, 50, 2), generator=g).float() * 0.5
    xyz[:, 50:60, 2] = float("nan")
    xyz[:, 60:70, 0] = float("inf")
    xyz[:, 70:80, 1] = -float("inf")
    return xyz, mask


@pytest.mark.parametrize("B,N,spread,cell,extent", [
    (1, 5000, 10.0, 1.0, 40.0),    # the search's maps
    (2, 3000, 30.0, 1.0, 40.0),    # a batch, many points outside
    (1, 4000, 3.0, 0.5, 6.0),      # fine cells
    (3, 2000, 20.0, 2.0, 60.0),    # coarse cells, a wide grid
    (1, 1000, 5.0, 0.3, 5.0),      # a cell that does not divide the extent
])
def test_kernel_matches_reference_bit_for_bit(B, N, spread, cell, extent):
    needs_cpu_kernels()
    xyz, mask = _cloud(B, N, spread, seed=N + B)
    got = cell_height_span(xyz, mask, cell, extent, backend="cpu")
    want = reference.cell_height_span(xyz, mask, cell, extent)
    G = int(round(2 * extent / cell))
    assert got.shape == (B, G, G) and got.dtype == torch.float32
    assert torch.equal(got, want)
    assert torch.equal(got, cell_height_span(xyz, mask, cell, extent))  # the default backend


def test_hand_cells():
    xyz = torch.tensor([[[0.2, 0.3, 1.0], [0.7, 0.9, -0.5], [-0.1, 0.5, 4.0], [1.0, 0.0, 2.0],
                         [3.5, -4.0, 7.0], [0.5, 0.5, 9.0]]])
    mask = torch.tensor([[True, True, True, True, True, False]])
    for backend in ["reference"] + (["cpu"] if "cpu" in compiled_backends() else []):
        span = cell_height_span(xyz, mask, 1.0, 4.0, backend=backend)[0]  # 8 x 8 cells over [-4, 4)
        assert span.shape == (8, 8)
        assert float(span[4, 4]) == 1.5  # (0.2, 0.3) and (0.7, 0.9): 1.0 - (-0.5); the masked point is out
        assert float(span[3, 4]) == 0.0  # x = -0.1: one point
        assert float(span[5, 4]) == 0.0  # x = 1.0 lies in the next cell
        assert float(span[7, 0]) == 0.0  # (3.5, -4.0): the grid's first column
        assert int(torch.isfinite(span).sum()) == 4 and float(span[0, 0]) == -math.inf


def test_real_kitti_structure_maps():
    needs_cpu_kernels()
    from lidarreg.layers.bev_search import bev_structure_map

    scans = torch.stack([torch.from_numpy(kitti_scan(f)[:120000, :3]) for f in (0, 5)])
    mask = torch.ones(scans.shape[:2], dtype=torch.bool)
    for cell, extent in ((1.0, 40.0), (1.0, 60.0), (2.0, 60.0)):
        got = cell_height_span(scans, mask, cell, extent, backend="cpu")
        assert torch.equal(got, reference.cell_height_span(scans, mask, cell, extent))
    smap = bev_structure_map(scans, mask)
    assert 300 < int(smap[0].sum()) < 3000  # walls, poles and trunks of a street


def test_bad_input_is_named():
    xyz, mask = torch.zeros(1, 10, 3), torch.ones(1, 10, dtype=torch.bool)
    with pytest.raises(TypeError, match="xyz"):
        cell_height_span(xyz.double(), mask, 1.0, 4.0)
    with pytest.raises(ValueError, match="mask"):
        cell_height_span(xyz, mask[:, :5], 1.0, 4.0)
    with pytest.raises(ValueError, match="cell"):
        cell_height_span(xyz, mask, 0.0, 4.0)
    with pytest.raises(ValueError, match="no cell"):
        cell_height_span(xyz, mask, 10.0, 1.0)
    with pytest.raises(ValueError, match="backend"):
        cell_height_span(xyz, mask, 1.0, 4.0, backend="cuda")
