"""rotate_cells: the C++ kernel against the reference (bit for bit), hand-placed cells, real
KITTI structure maps, the BEV search's turned maps and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg.layers.bev_search import bev_structure_map, rotate_structure_map
from lidarreg_ops import rotate_cells
from lidarreg_ops.reference import rotate_cells as reference

from .conftest import kitti_scan


def _case(B, Y, G, frac, seed, centre_reach=None):
    g = torch.Generator().manual_seed(seed)
    cells = torch.rand(B, G, G, generator=g) < frac
    psi = (torch.rand(B, Y, generator=g) * 2 - 1) * math.pi
    centre = None if centre_reach is None else torch.randint(-centre_reach, centre_reach + 1, (B, 2), generator=g)
    return cells, psi.cos(), psi.sin(), centre


@pytest.mark.parametrize("B,Y,G,frac,reach", [
    (1, 240, 80, 0.1, None),  # the BEV search's maps
    (1, 120, 80, 0.1, None),  # the confidence's rivals
    (13, 3, 120, 0.05, 30),   # the far search's refinement: a batch of candidates, shifted
    (2, 7, 9, 0.5, 4),        # odd size, shifts past the map
    (1, 5, 16, 1.0, None),    # a full map
    (2, 4, 12, 0.0, 2),       # empty maps
])
def test_kernel_matches_reference_bit_for_bit(B, Y, G, frac, reach):
    cells, cos, sin, centre = _case(B, Y, G, frac, seed=B * Y + G, centre_reach=reach)
    out = rotate_cells(cells, cos, sin, centre, backend="cpu")
    assert out.dtype == torch.bool and out.shape == (B, Y, G, G)
    assert torch.equal(out, reference.rotate_cells(cells, cos, sin, centre))
    assert torch.equal(out, rotate_cells(cells, cos, sin, centre))  # the default backend


def test_adversarial_rotations_on_cell_boundaries():
    # quarter turns and their neighbours in float32, where rotated centres fall on cell edges
    G = 10
    cells = torch.ones(1, G, G, dtype=torch.bool)
    psi = torch.tensor([[0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, 1e-7, -1e-7, 3 * math.pi]])
    cos, sin = psi.cos(), psi.sin()
    cos[0, -1], sin[0, -1] = float("nan"), float("nan")  # a NaN rotation lands nowhere
    out = rotate_cells(cells, cos, sin, backend="cpu")
    assert torch.equal(out, reference.rotate_cells(cells, cos, sin, None))
    assert torch.equal(out[0, 0], cells[0])  # no turn
    assert not out[0, -1].any()


def test_hand_placed_cells():
    # a cell's centre (x, v) in cells from the map's centre: a quarter turn takes (x, v) to (-v, x)
    G = 8
    cells = torch.zeros(1, G, G, dtype=torch.bool)
    cells[0, 6, 4] = True  # (x, v) = (2.5, 0.5)
    quarter = torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 0.0]])  # cos, sin of 90 and 0 degrees
    out = rotate_cells(cells, quarter[0], quarter[1], backend="cpu")[0]
    assert torch.nonzero(out[1]).tolist() == [[6, 4]]  # 0 degrees
    assert torch.nonzero(out[0]).tolist() == [[3, 6]]  # (-0.5, 2.5) -> row floor(3.5), column floor(6.5)
    shifted = rotate_cells(cells, quarter[0], quarter[1], torch.tensor([[1, -2]]), backend="cpu")[0]
    assert torch.nonzero(shifted[0]).tolist() == [[4, 4]]
    assert not rotate_cells(cells, quarter[0], quarter[1], torch.tensor([[0, 5]]), backend="cpu")[0, 0].any()


def test_real_kitti_structure_maps():
    xyz = torch.from_numpy(kitti_scan(0)[:, :3].copy())[None]
    smap = bev_structure_map(xyz, torch.ones(xyz.shape[:2], dtype=torch.bool))
    psi = torch.arange(240, dtype=torch.float32)[None] * (2 * math.pi / 240) - math.pi
    out = rotate_structure_map(smap, psi)
    assert torch.equal(out, reference.rotate_cells(smap > 0, psi.cos(), psi.sin(), None))
    # a turn moves cells, it does not make them: at most the map's cells, most of them kept
    counts = out.flatten(2).sum(-1)[0]
    assert int(counts.max()) <= int((smap > 0).sum())
    assert int(counts.min()) >= 0.8 * int((smap > 0).sum())
    assert torch.equal(out[0, 120], smap[0] > 0)  # the yaw 0 of the grid


def test_bad_input_errors():
    cells, cos, sin, _ = _case(1, 3, 8, 0.5, seed=0)
    with pytest.raises(TypeError, match="cells must have dtype bool"):
        rotate_cells(cells.float(), cos, sin)
    with pytest.raises(ValueError, match="square"):
        rotate_cells(cells[:, :, :7], cos, sin)
    with pytest.raises(TypeError, match="cos must have dtype"):
        rotate_cells(cells, cos.double(), sin)
    with pytest.raises(ValueError, match="cos and sin must both be"):
        rotate_cells(cells, cos, sin[:, :2])
    with pytest.raises(ValueError, match=r"centre must be \(1, 2\)"):
        rotate_cells(cells, cos, sin, torch.zeros(1, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="backend must be None or one of"):
        rotate_cells(cells, cos, sin, backend="cuda")
