"""Tests for lidarreg.backbones: every registered backbone (RegFormer++ Table 10), and the
layers of the three ablation backbones against naive implementations written here."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

import lidarreg
from lidarreg.backbones import BACKBONES, DEFAULT_STRIDES, create_backbone, level_row_elevation
from lidarreg.backbones.point_transformer import PointTransformerLayer, image_neighbours
from lidarreg.backbones.range_cnn import RangeCNNBackbone, RangeConv
from lidarreg.backbones.set_abstraction import SetAbstraction, block_first_valid
from lidarreg.layers.masks import downsample_mask

NAMES = sorted(BACKBONES)
ABLATIONS = ["point_transformer", "pointnet2", "range_cnn"]  # first-valid / any pyramid
KITTI_BIN = Path(__file__).resolve().parents[1].parent / "shared/data/kitti_hdl64_6frames/000000.bin"

# train-mode tests: point_swin's stochastic depth would randomly skip blocks of a B=1 batch
TRAIN_KWARGS = {"point_swin": {"drop_path": 0.0}}
# non-default widths, to check that `channels` tells the truth
NARROW_KWARGS = {
    "point_swin": {"embed_mlp": (8, 8, 8)},
    "range_cnn": {"channels": (8, 16, 24, 40)},
    "pointnet2": {"channels": (8, 16, 24, 40)},
    "point_transformer": {"channels": (8, 16, 24, 40)},
}
NARROW_CHANNELS = {"point_swin": (8, 16, 32, 32)}


def build(name: str, seed: int = 0, **kwargs):
    torch.manual_seed(seed)
    return create_backbone(name, **kwargs)


def synthetic_scan(B: int, H: int, W: int, seed: int = 0, p_empty: float = 0.3, dtype=torch.float32,
                   sector: bool = True):
    """A range image with smooth surfaces, noise, random holes and an empty band of rows.

    Returns xyz (B, H, W, 3) (exactly 0 where empty), mask (B, H, W), row_elevation (B, H).
    """
    g = torch.Generator().manual_seed(seed)
    elev = torch.linspace(2.0, -24.8, H, dtype=torch.float64)
    az = math.pi * (1 - 2 * (torch.arange(W, dtype=torch.float64) + 0.5) / W)
    e, a = torch.meshgrid(torch.deg2rad(elev), az, indexing="ij")
    phase = torch.rand(B, 1, 1, generator=g, dtype=torch.float64) * 6.28
    noise = 0.05 * torch.randn(B, H, W, generator=g, dtype=torch.float64)
    r = 8 + 4 * torch.sin(3 * a + phase) + 2 * torch.cos(5 * e) + noise
    walls = torch.rand(B, 1, W, generator=g) < 0.1  # some columns hit something close
    r = torch.where(walls, 0.5 * r, r)
    xyz = torch.stack([r * torch.cos(e) * torch.cos(a), r * torch.cos(e) * torch.sin(a), r * torch.sin(e)], dim=-1)
    mask = torch.rand(B, H, W, generator=g) > p_empty
    mask[:, H // 3: H // 3 + 2] = False  # an empty band of rows
    if sector:
        mask[0, :, : W // 7] = False  # an empty sector
    xyz = (xyz * mask[..., None]).to(dtype)
    row_elev = elev.to(dtype).expand(B, H).contiguous()
    return xyz, mask, row_elev


def garbage_like(xyz: torch.Tensor, seed: int = 1) -> torch.Tensor:
    """Large random values, NaN and inf, for the invalid pixels."""
    g = torch.Generator().manual_seed(seed)
    junk = torch.randn(xyz.shape, generator=g, dtype=xyz.dtype) * 1e3
    u = torch.rand(xyz.shape, generator=g)
    junk[u < 0.05] = float("nan")
    junk[u > 0.95] = float("inf")
    return junk


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread for this module (restored after): on the shared 2-core machine
    two OpenMP threads competing with other jobs ran these tests up to 10x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def kitti():
    """The real KITTI frame 000000, projected with the HDL-64E preset."""
    if not KITTI_BIN.exists():
        pytest.skip(f"real KITTI scan not found: {KITTI_BIN} (the shared data folder sits beside the project root)")
    pts = np.fromfile(KITTI_BIN, dtype=np.float32).reshape(-1, 4)
    img = lidarreg.RangeProjection("hdl64")(pts)
    assert img.xyz.shape == (1, 64, 1792, 3)
    return img


# --------------------------------------------------------------------------- #
# naive references
# --------------------------------------------------------------------------- #
def naive_first_valid(xyz, mask, stride):
    B, H, W = mask.shape
    sh, sw = stride
    h, w = -(-H // sh), -(-W // sw)
    out = torch.zeros(B, h, w, 3, dtype=xyz.dtype)
    valid = torch.zeros(B, h, w, dtype=torch.bool)
    pix = torch.zeros(B, h, w, 2, dtype=torch.long)
    for b in range(B):
        for i in range(h):
            for j in range(w):
                pix[b, i, j] = torch.tensor([i * sh, j * sw])
                for y in range(i * sh, min(H, (i + 1) * sh)):
                    hit = [x for x in range(j * sw, min(W, (j + 1) * sw)) if mask[b, y, x]]
                    if hit:
                        out[b, i, j], valid[b, i, j] = xyz[b, y, hit[0]], True
                        pix[b, i, j] = torch.tensor([y, hit[0]])
                        break
    return out, valid, pix


def naive_window_knn(xyz, mask, b, cy, cx, query, kernel, k, max_dist, wrap=True):
    """Flat indices of the k nearest valid pixels in the window (ties: lower index)."""
    H, W = mask.shape[1:]
    kh, kw = kernel
    cand = []
    for dy in range(-(kh // 2), kh // 2 + 1):
        for dx in range(-(kw // 2), kw // 2 + 1):
            y, x = cy + dy, (cx + dx) % W if wrap else cx + dx
            if 0 <= y < H and 0 <= x < W and mask[b, y, x]:
                d2 = float(((xyz[b, y, x] - query) ** 2).sum())
                if max_dist is None or d2 < max_dist**2:
                    cand.append((d2, y * W + x))
    return [f for _, f in sorted(set(cand))[:k]]


# --------------------------------------------------------------------------- #
# every registered backbone
# --------------------------------------------------------------------------- #
def check_pyramid(bb, levels, xyz, mask, row_elev):
    B, H, W = mask.shape
    assert len(levels) == 4 == len(bb.strides) == len(bb.channels)
    assert tuple(bb.strides) == DEFAULT_STRIDES
    for lvl, (sh, sw), c in zip(levels, bb.strides, bb.channels):
        h, w = -(-H // sh), -(-W // sw)
        assert lvl.xyz.shape == (B, h, w, 3) and lvl.feat.shape == (B, h, w, c) and lvl.mask.shape == (B, h, w)
        assert lvl.feat.dtype == xyz.dtype and lvl.xyz.dtype == xyz.dtype and lvl.mask.dtype == torch.bool
        assert torch.isfinite(lvl.feat).all()
        inv = ~lvl.mask
        assert torch.equal(lvl.feat[inv], torch.zeros_like(lvl.feat[inv])), "features must be exactly 0 where invalid"
        assert torch.equal(lvl.xyz[inv], torch.zeros_like(lvl.xyz[inv]))
        torch.testing.assert_close(lvl.row_elevation, level_row_elevation(row_elev, sh, h))
        # every valid level point is a valid input point of its stride block
        pad = torch.nn.functional.pad
        blk_xyz = pad(xyz, (0, 0, 0, (-W) % sw, 0, (-H) % sh)).reshape(B, h, sh, w, sw, 3)
        blk_m = pad(mask, (0, (-W) % sw, 0, (-H) % sh)).reshape(B, h, sh, w, sw)
        same = (blk_xyz == lvl.xyz[:, :, None, :, None]).all(-1) & blk_m
        assert same.any(dim=(2, 4))[lvl.mask].all()
        assert lvl.mask.float().mean() > 0.5


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("size", [(1, 64, 1792), (2, 30, 200)], ids=["64x1792", "30x200"])
def test_levels_shapes_strides_and_zero_features(name, size):
    """Level shapes are ceil(H / s) x ceil(W / s) for the backbone's strides (also for a
    size that needs padding), channels as advertised, features exactly 0 where invalid."""
    xyz, mask, row_elev = synthetic_scan(*size, seed=3)
    bb = build(name).eval()
    with torch.no_grad():
        levels = bb(xyz, mask, row_elev)
    check_pyramid(bb, levels, xyz, mask, row_elev)
    if name in ABLATIONS:  # level masks: `any` over the block; points: first valid, level by level
        pts, valid = xyz, mask
        for lvl, (sh, sw), prev in zip(levels, bb.strides, [(1, 1), *bb.strides]):
            assert torch.equal(lvl.mask, downsample_mask(mask, (sh, sw), "any"))
            pts, valid, _ = block_first_valid(pts, valid, (sh // prev[0], sw // prev[1]))
            assert torch.equal(lvl.xyz, pts)


@pytest.mark.parametrize("name", NAMES)
def test_garbage_at_invalid_pixels_changes_nothing(name):
    """The projection mask's purpose: whatever invalid pixels hold (huge values, NaN, inf)
    never reaches an output (valid outputs identical, invalid ones still 0)."""
    xyz, mask, row_elev = synthetic_scan(2, 30, 200, seed=5)
    bb = build(name).eval()
    dirty = torch.where(mask[..., None], xyz, garbage_like(xyz))
    with torch.no_grad():
        clean_out, dirty_out = bb(xyz, mask, row_elev), bb(dirty, mask, row_elev)
    for a, b in zip(clean_out, dirty_out):
        assert torch.equal(a.mask, b.mask)
        torch.testing.assert_close(b.xyz, a.xyz, rtol=0, atol=1e-6)
        torch.testing.assert_close(b.feat, a.feat, rtol=0, atol=1e-6)


@pytest.mark.real_data
@pytest.mark.parametrize("name", NAMES)
def test_real_scan_forward_backward(name, kitti):
    """The real KITTI scan: finite outputs; a gradient for every parameter; the input
    gradient finite and exactly 0 at empty pixels; garbage there changes nothing."""
    bb = build(name, **TRAIN_KWARGS.get(name, {})).train()
    xyz = kitti.xyz.clone().requires_grad_(True)
    levels = bb(xyz, kitti.mask, kitti.row_elevation)
    check_pyramid(bb, levels, kitti.xyz, kitti.mask, kitti.row_elevation)
    g = torch.Generator().manual_seed(0)
    loss = sum((lvl.feat * torch.randn(lvl.feat.shape, generator=g)).sum() for lvl in levels)
    loss.backward()
    missing = [n for n, p in bb.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, f"parameters without gradient: {missing}"
    assert all(torch.isfinite(p.grad).all() for p in bb.parameters())
    assert torch.isfinite(xyz.grad).all()
    assert torch.equal(xyz.grad[~kitti.mask], torch.zeros_like(xyz.grad[~kitti.mask]))
    # the real scan's empty pixels filled with garbage: identical pyramid
    bb.eval()
    dirty = torch.where(kitti.mask[..., None], kitti.xyz, garbage_like(kitti.xyz))
    with torch.no_grad():
        clean_out, dirty_out = bb(kitti.xyz, kitti.mask), bb(dirty, kitti.mask)
    for a, b in zip(clean_out, dirty_out):
        torch.testing.assert_close(b.feat, a.feat, rtol=0, atol=1e-6)
        torch.testing.assert_close(b.xyz, a.xyz, rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_channels_attribute_is_honest(name):
    bb = build(name, **NARROW_KWARGS[name]).eval()
    expected = NARROW_CHANNELS.get(name, NARROW_KWARGS[name].get("channels"))
    assert tuple(bb.channels) == tuple(expected)
    xyz, mask, row_elev = synthetic_scan(1, 16, 128, seed=2)
    with torch.no_grad():
        levels = bb(xyz, mask, row_elev)
    assert [lvl.feat.shape[-1] for lvl in levels] == list(expected)


@pytest.mark.parametrize("name", NAMES)
def test_follows_input_dtype(name):
    """A float64 module on float64 input computes in float64 (no hard-coded dtype) and
    agrees with float32."""
    xyz, mask, row_elev = synthetic_scan(1, 20, 128, seed=4)
    bb = build(name).eval()
    with torch.no_grad():
        out32 = bb(xyz, mask, row_elev)
        out64 = bb.double()(xyz.double(), mask, row_elev.double())
    for a, b in zip(out32, out64):
        assert b.feat.dtype == torch.float64 and b.xyz.dtype == torch.float64
        assert torch.equal(a.mask, b.mask)
        torch.testing.assert_close(b.feat.float(), a.feat, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("name", NAMES)
def test_roll_equivariance_along_the_azimuth(name):
    """Columns wrap around 360 degrees: rolling the scan by a multiple of every level's
    stride (and window) rolls every level by the same angle, seam included."""
    xyz, mask, row_elev = synthetic_scan(1, 32, 512, seed=6, p_empty=0.2, sector=False)
    shift = 256
    bb = build(name).eval()
    with torch.no_grad():
        a = bb(xyz, mask, row_elev)
        b = bb(xyz.roll(shift, dims=2), mask.roll(shift, dims=2), row_elev)
    for la, lb, (_, sw) in zip(a, b, bb.strides):
        assert torch.equal(lb.mask, la.mask.roll(shift // sw, dims=2))
        torch.testing.assert_close(lb.xyz, la.xyz.roll(shift // sw, dims=2))
        torch.testing.assert_close(lb.feat, la.feat.roll(shift // sw, dims=2), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_bad_input_raises(name):
    bb = build(name)
    xyz, mask, _ = synthetic_scan(1, 16, 64)
    with pytest.raises(ValueError, match="xyz"):
        bb(xyz[..., :2], mask)
    with pytest.raises(TypeError, match="mask"):
        bb(xyz, mask.float())
    with pytest.raises(ValueError, match="mask"):
        bb(xyz, mask[:, :8])


def test_create_backbone_rejects_unknown_names():
    for name in ("range_cnn", "pointnet2", "point_transformer", "point_swin"):
        assert name in BACKBONES
    with pytest.raises(ValueError) as info:
        create_backbone("resnet50")
    msg = str(info.value)
    assert "resnet50" in msg and all(n in msg for n in BACKBONES)
    assert isinstance(create_backbone("range_cnn", channels=(8, 8, 8, 8)), RangeCNNBackbone)


# --------------------------------------------------------------------------- #
# the layers against naive implementations
# --------------------------------------------------------------------------- #
DT = torch.float64


@pytest.mark.parametrize("stride", [(4, 8), (2, 2), (1, 2), (3, 5)])
def test_block_first_valid_matches_loops(stride):
    xyz, mask, _ = synthetic_scan(2, 11, 23, seed=8, p_empty=0.6, dtype=DT)
    got = block_first_valid(xyz, mask, stride)
    want = naive_first_valid(xyz, mask, stride)
    for g, w in zip(got, want):
        assert torch.equal(g, w)


@pytest.mark.parametrize("stride,halo,wrap", [((2, 2), (1, 1), True), ((1, 2), (1, 2), True),
                                              ((1, 1), (1, 1), False), ((2, 2), (1, 1), False)])
def test_range_conv_matches_loops(stride, halo, wrap):
    """Block-aligned kernel, bottom/right padding to the stride, circular columns, zero rows."""
    torch.manual_seed(0)
    B, H, W, C, D = 2, 5, 7, 2, 3
    conv = RangeConv(C, D, stride, halo, wrap_columns=wrap).to(DT)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(B, H, W, C, generator=g, dtype=DT)
    mask = torch.rand(B, H, W, generator=g) < 0.7
    y, m = conv(torch.where(mask[..., None], x, garbage_like(x)), mask)
    sh, sw = stride
    hh, hw = halo
    Hp, Wp = H + (-H) % sh, W + (-W) % sw
    wt, bias = conv.conv.weight, conv.conv.bias  # (D, C, kh, kw)
    want = torch.zeros(B, -(-H // sh), -(-W // sw), D, dtype=DT)
    for b in range(B):
        for i in range(want.shape[1]):
            for j in range(want.shape[2]):
                if not mask[b, i * sh:(i + 1) * sh, j * sw:(j + 1) * sw].any():
                    continue
                acc = bias.clone()
                for a in range(wt.shape[2]):
                    for c in range(wt.shape[3]):
                        r, col = i * sh - hh + a, j * sw - hw + c
                        if not 0 <= r < Hp:
                            continue
                        if wrap:
                            col %= Wp
                        elif not 0 <= col < Wp:
                            continue
                        if r < H and col < W and mask[b, r, col]:
                            acc = acc + wt[:, :, a, c] @ x[b, r, col]
                want[b, i, j] = acc
    assert torch.equal(m, downsample_mask(mask, stride, "any"))
    torch.testing.assert_close(y, want)


@pytest.mark.parametrize("max_dist,normalize,in_ch", [(1.5, True, 0), (None, True, 4), (2.0, False, 3)])
def test_set_abstraction_matches_loops(max_dist, normalize, in_ch):
    torch.manual_seed(0)
    sa = SetAbstraction(in_ch, (6, 5), stride=(2, 3), kernel=(3, 7), k=5, max_dist=max_dist,
                        normalize_xyz=normalize).to(DT)
    xyz, mask, _ = synthetic_scan(2, 7, 20, seed=9, p_empty=0.4, dtype=DT)
    feat = torch.randn(2, 7, 20, in_ch, dtype=DT) if in_ch else None
    out, cxyz, cmask = sa(xyz, mask, feat)
    want_xyz, want_mask, pix = naive_first_valid(xyz, mask, (2, 3))
    assert torch.equal(cxyz, want_xyz) and torch.equal(cmask, want_mask)
    W = mask.shape[2]
    want = torch.zeros_like(out)
    scale = max_dist if (normalize and max_dist is not None) else 1.0
    for b in range(2):
        for i in range(out.shape[1]):
            for j in range(out.shape[2]):
                if not want_mask[b, i, j]:
                    continue
                cy, cx = pix[b, i, j].tolist()
                nbs = naive_window_knn(xyz, mask, b, cy, cx, want_xyz[b, i, j], sa.kernel, sa.k, max_dist)
                rows = []
                for f in nbs:
                    v = (xyz[b, f // W, f % W] - want_xyz[b, i, j]) / scale
                    if in_ch:
                        v = torch.cat([v, feat[b, f // W, f % W]])
                    rows.append(sa.mlp(v))
                want[b, i, j] = torch.stack(rows).amax(0)
    torch.testing.assert_close(out, want)


@pytest.mark.parametrize("share", [1, 4])
def test_point_transformer_layer_matches_loops(share):
    """Zhao et al. Eq. 3-4 written out per point: softmax_j(gamma(phi(x_i) - psi(x_j) +
    delta)) * (alpha(x_j) + delta), delta = theta(p_i - p_j), weights shared by channel groups."""
    torch.manual_seed(0)
    C = 8
    layer = PointTransformerLayer(C, kernel=(3, 5), k=6, share_channels=share).to(DT)
    xyz, mask, _ = synthetic_scan(2, 6, 12, seed=10, p_empty=0.4, dtype=DT)
    x = torch.randn(2, 6, 12, C, dtype=DT)
    out = layer(torch.where(mask[..., None], x, garbage_like(x)), xyz, mask)
    idx = image_neighbours(xyz, mask, (3, 5), 6)
    W = mask.shape[2]
    want = torch.zeros_like(out)
    for b in range(2):
        for i in range(6):
            for j in range(12):
                if not mask[b, i, j]:
                    assert (idx[b, i, j] == -1).all()
                    continue
                nbs = naive_window_knn(xyz, mask, b, i, j, xyz[b, i, j], (3, 5), 6, None)
                assert idx[b, i, j, : len(nbs)].tolist() == nbs and (idx[b, i, j, len(nbs):] == -1).all()
                logits, vals = [], []
                for f in nbs:
                    d = layer.theta(xyz[b, i, j] - xyz[b, f // W, f % W])
                    logits.append(layer.gamma(layer.phi(x[b, i, j]) - layer.psi(x[b, f // W, f % W]) + d))
                    vals.append(layer.alpha(x[b, f // W, f % W]) + d)
                w = torch.softmax(torch.stack(logits), dim=0).repeat(1, share)  # (k, C): channel c -> c % (C/s)
                want[b, i, j] = (w * torch.stack(vals)).sum(0)
    torch.testing.assert_close(out, want)
