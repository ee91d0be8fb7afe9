"""shift_overlap: the sparse C++ kernel against the dense-convolution reference (bit for bit),
hand-counted cases, real KITTI structure maps and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg.layers.bev_search import bev_structure_map
from lidarreg_ops import shift_overlap
from lidarreg_ops.reference import shift_overlap as reference

from .conftest import kitti_scan


def _masks(B, Y, H, W, frac, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, H, W, generator=g) < frac, torch.rand(B, Y, H, W, generator=g) < frac


@pytest.mark.parametrize("B,Y,H,W,S,frac", [
    (1, 240, 80, 80, 16, 0.1),   # the BEV search's maps
    (2, 5, 13, 17, 4, 0.5),      # non-square, a batch
    (1, 3, 9, 11, 0, 0.5),       # no shift
    (2, 4, 21, 19, 7, 0.3),      # 15 shifts: one byte vector of 64
    (1, 3, 30, 30, 31, 0.4),     # 63 shifts: one vector, shifts past the maps
    (1, 2, 12, 10, 32, 0.6),     # 65 shifts: two vectors
    (1, 3, 60, 60, 40, 0.3),     # 81 shifts: two vectors (the far search's +-40 cells)
    (1, 2, 12, 10, 70, 0.6),     # 141 shifts: the general path
    (1, 2, 40, 40, 5, 1.0),      # full masks: 1600 cells, the 8-bit counters flushed six times
    (2, 3, 16, 16, 3, 0.0),      # empty masks
])
def test_kernel_matches_reference_bit_for_bit(B, Y, H, W, S, frac):
    image, kernels = _masks(B, Y, H, W, frac, seed=H * W + S)
    out = shift_overlap(image, kernels, S, backend="cpu")
    assert out.dtype == torch.int32 and out.shape == (B, Y, 2 * S + 1, 2 * S + 1)
    assert torch.equal(out, reference.shift_overlap(image, kernels, S))
    assert torch.equal(out, shift_overlap(image, kernels, S))  # the default backend


def test_hand_counts():
    # full maps overlap in (H - |di|)(W - |dj|) cells at a shift (di, dj)
    H, W, S = 6, 9, 4
    out = shift_overlap(torch.ones(1, H, W, dtype=torch.bool), torch.ones(1, 1, H, W, dtype=torch.bool), S,
                        backend="cpu")[0, 0]
    d = torch.arange(-S, S + 1)
    assert torch.equal(out, ((H - d.abs()).clamp(min=0)[:, None] * (W - d.abs()).clamp(min=0)[None]).int())
    # one set kernel cell reads the image around it: out[S + di, S + dj] = image[u + di, v + dj]
    g = torch.Generator().manual_seed(1)
    image = torch.rand(1, H, W, generator=g) < 0.5
    kernel = torch.zeros(1, 1, H, W, dtype=torch.bool)
    u, v = 2, 3
    kernel[0, 0, u, v] = True
    out = shift_overlap(image, kernel, S, backend="cpu")[0, 0]
    for di in range(-S, S + 1):
        for dj in range(-S, S + 1):
            inside = 0 <= u + di < H and 0 <= v + dj < W
            assert int(out[S + di, S + dj]) == (int(image[0, u + di, v + dj]) if inside else 0)


def test_real_kitti_structure_maps_rotated():
    maps = []
    for frame in (0, 5):
        xyz = torch.from_numpy(kitti_scan(frame)[:, :3].copy())[None]
        maps.append(bev_structure_map(xyz, torch.ones(xyz.shape[:2], dtype=torch.bool)) > 0)
    G = maps[0].shape[-1]
    # the source map rotated by 36 yaws (nearest-cell resampling of the cell centres)
    ii, jj = torch.nonzero(maps[0][0], as_tuple=True)
    x, y = ii.float() + 0.5 - G / 2, jj.float() + 0.5 - G / 2
    kernels = torch.zeros(36, G, G, dtype=torch.bool)
    for k in range(36):
        a = 2 * math.pi * k / 36
        ri = torch.floor(math.cos(a) * x - math.sin(a) * y + G / 2).long()
        rj = torch.floor(math.sin(a) * x + math.cos(a) * y + G / 2).long()
        ok = (ri >= 0) & (ri < G) & (rj >= 0) & (rj < G)
        kernels[k, ri[ok], rj[ok]] = True
    out = shift_overlap(maps[1], kernels[None], 16, backend="cpu")
    assert torch.equal(out, reference.shift_overlap(maps[1], kernels[None], 16))
    # the same scan's map finds itself at zero shift and zero yaw, and nowhere better
    self_out = shift_overlap(maps[0], kernels[None, :1], 16, backend="cpu")[0, 0]
    assert int(self_out[16, 16]) == int(maps[0].sum()) == int(self_out.max())


def test_bad_input_errors():
    image, kernels = _masks(1, 2, 8, 8, 0.5, seed=0)
    with pytest.raises(TypeError, match="image must have dtype bool"):
        shift_overlap(image.float(), kernels, 2)
    with pytest.raises(TypeError, match="kernels must have dtype bool"):
        shift_overlap(image, kernels.float(), 2)
    with pytest.raises(ValueError, match=r"kernels must have shape \(B, Y, H, W\)"):
        shift_overlap(image, kernels[0], 2)
    with pytest.raises(ValueError, match="must match image"):
        shift_overlap(image, kernels[..., :7], 2)
    with pytest.raises(ValueError, match="max_shift must be a non-negative int"):
        shift_overlap(image, kernels, -1)
    with pytest.raises(ValueError, match="max_shift must be a non-negative int"):
        shift_overlap(image, kernels, 2.0)
    with pytest.raises(ValueError, match="backend must be None or one of"):
        shift_overlap(image, kernels, 2, backend="cuda")
    with pytest.raises(ValueError, match="takes max_shift <= 512"):
        shift_overlap(image, kernels, 513, backend="cpu")
    assert torch.equal(shift_overlap(image, kernels, 513)[0, :, 513, 513], (kernels & image[:, None]).sum((2, 3))[0].int())
