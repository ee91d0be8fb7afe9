"""Tests for lidarreg.layers.embedding.KernelPatchEmbedding (Sec. 3.3)."""

from __future__ import annotations

import pytest
import torch

from lidarreg.layers.embedding import KernelPatchEmbedding

DT = torch.float64


def random_scan(B=2, H=8, W=16, p=0.7, seed=0, F=0):
    """A smooth-ish xyz image (neighbouring pixels are close in 3D) with holes."""
    g = torch.Generator().manual_seed(seed)
    rows = torch.arange(H, dtype=DT)[:, None].expand(H, W)
    cols = torch.arange(W, dtype=DT)[None, :].expand(H, W)
    az = cols / W * 2 * torch.pi
    r = 5 + torch.rand(B, H, W, dtype=DT, generator=g)
    xyz = torch.stack([r * torch.cos(az), r * torch.sin(az), 0.3 * rows.expand(B, H, W)], dim=-1) * 0.2
    mask = torch.rand(B, H, W, generator=g) < p
    xyz = xyz * mask[..., None]
    feats = torch.randn(B, H, W, F, dtype=DT, generator=g) * mask[..., None] if F else None
    return xyz, mask, feats


def naive_embedding(emb: KernelPatchEmbedding, xyz, mask, feats=None):
    """Loop over centres and window pixels: rows clipped, columns wrapped, valid pixels
    closer than max_dist, the k nearest (ties: lower flat index), MLP, max over them."""
    B, H, W, _ = xyz.shape
    sh, sw = emb.stride
    kh, kw = emb.kernel
    h, w = -(-H // sh), -(-W // sw)
    out = torch.zeros(B, h, w, emb.out_dim, dtype=xyz.dtype)
    for b in range(B):
        for i in range(h):
            for j in range(w):
                cy, cx = i * sh, j * sw
                if not mask[b, cy, cx]:
                    continue
                c = xyz[b, cy, cx]
                cand = []
                for dy in range(-(kh // 2), kh // 2 + 1):
                    for dx in range(-(kw // 2), kw // 2 + 1):
                        y = cy + dy
                        x = (cx + dx) % W if emb.wrap_columns else cx + dx
                        if not (0 <= y < H and 0 <= x < W) or not mask[b, y, x]:
                            continue
                        d2 = float(((xyz[b, y, x] - c) ** 2).sum())
                        if emb.max_dist is None or d2 < emb.max_dist**2:
                            cand.append((d2, y * W + x, y, x))
                cand = sorted(set(cand))[: emb.k]
                rows = []
                for _, _, y, x in cand:
                    v = xyz[b, y, x] - c
                    if feats is not None:
                        v = torch.cat([v, feats[b, y, x]])
                    rows.append(emb.mlp(v))
                out[b, i, j] = torch.stack(rows).amax(dim=0)
    return out


def test_hand_checked_tiny_case():
    """One centre, known neighbours, identity MLP: the max of ReLU(p - c) by hand."""
    emb = KernelPatchEmbedding(stride=(4, 8), kernel=(3, 3), k=3, max_dist=1.0, mlp=(3,)).to(DT)
    with torch.no_grad():
        emb.mlp[0].weight.copy_(torch.eye(3, dtype=DT))
        emb.mlp[0].bias.zero_()
    xyz = torch.zeros(1, 4, 8, 3, dtype=DT)
    c = torch.tensor([10.0, 0.0, 0.0], dtype=DT)
    xyz[0, 0, 0] = c  # the centre
    xyz[0, 0, 1] = c + torch.tensor([0.5, -0.2, 0.1], dtype=DT)  # d = 0.548
    xyz[0, 1, 0] = c + torch.tensor([-0.3, 0.4, 0.0], dtype=DT)  # d = 0.5
    xyz[0, 1, 1] = c + torch.tensor([0.0, 0.0, 0.9], dtype=DT)  # d = 0.9: 4th nearest, cut by k=3
    xyz[0, 0, 7] = c + torch.tensor([0.0, 0.2, 0.7], dtype=DT)  # wraps in, d = 0.728
    xyz[0, 1, 7] = c + torch.tensor([2.0, 0.0, 0.0], dtype=DT)  # beyond max_dist
    feat, cxyz, cmask = emb(xyz)
    # neighbours: centre (0,0,0), (0.5,-0.2,0.1), (-0.3,0.4,0) -> ReLU max = (0.5, 0.4, 0.1)
    torch.testing.assert_close(feat[0, 0, 0], torch.tensor([0.5, 0.4, 0.1], dtype=DT))
    assert cmask.tolist() == [[[True]]] and torch.equal(cxyz[0, 0, 0], c)
    # with k=4 the wrapped pixel (0, 7) joins: z max becomes 0.7
    emb.k = 4
    torch.testing.assert_close(emb(xyz)[0][0, 0, 0], torch.tensor([0.5, 0.4, 0.7], dtype=DT))


@pytest.mark.parametrize("wrap", [True, False])
def test_matches_naive(wrap):
    torch.manual_seed(0)
    emb = KernelPatchEmbedding(stride=(2, 4), kernel=(3, 7), k=6, max_dist=0.4, mlp=(5, 7), wrap_columns=wrap).to(DT)
    xyz, mask, _ = random_scan()
    with torch.no_grad():
        got = emb(xyz, mask)[0]
        want = naive_embedding(emb, xyz, mask)
    torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    assert (got[~mask[:, ::2, ::4]] == 0).all() and (got != 0).any()


def test_extra_features_and_norm():
    torch.manual_seed(0)
    emb = KernelPatchEmbedding(stride=(2, 4), kernel=(3, 5), k=4, mlp=(6, 5), in_features=2,
                               norm_layer=torch.nn.LayerNorm).to(DT)
    xyz, mask, feats = random_scan(F=2)
    assert isinstance(emb.mlp[1], torch.nn.LayerNorm)
    with torch.no_grad():
        torch.testing.assert_close(emb(xyz, mask, feats)[0], naive_embedding(emb, xyz, mask, feats), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="features"):
        emb(xyz, mask)


def test_defaults_and_shapes():
    emb = KernelPatchEmbedding()
    assert (emb.stride, emb.kernel, emb.k, emb.max_dist, emb.out_dim) == ((4, 8), (9, 15), 32, 0.75, 16)
    assert [m.out_features for m in emb.mlp if isinstance(m, torch.nn.Linear)] == [8, 8, 16]


def test_invalid_pixels_are_ignored():
    torch.manual_seed(0)
    emb = KernelPatchEmbedding(stride=(2, 4), kernel=(3, 7), k=6, mlp=(5, 7), in_features=1).to(DT)
    xyz, mask, feats = random_scan(F=1)
    g = torch.Generator().manual_seed(3)
    xyz2, feats2 = xyz.clone(), feats.clone()
    xyz2[~mask] = 5 * torch.randn(xyz2[~mask].shape, dtype=DT, generator=g)  # near real points
    feats2[~mask] = torch.randn(feats2[~mask].shape, dtype=DT, generator=g)
    with torch.no_grad():
        a = emb(xyz, mask, feats)
        b = emb(xyz2, mask, feats2)
    for u, v in zip(a, b):
        assert torch.equal(u, v)


def test_lonely_invalid_and_empty_centres():
    emb = KernelPatchEmbedding(stride=(2, 2), kernel=(3, 3), k=4, max_dist=0.5, mlp=(4,)).to(DT)
    xyz = torch.zeros(1, 4, 4, 3, dtype=DT)
    xyz[0, 0, 0] = torch.tensor([1.0, 2.0, 3.0])  # a centre with no neighbour but itself
    xyz[0, 0, 1] = torch.tensor([9.0, 2.0, 3.0])  # too far
    xyz[0, 3, 3] = torch.tensor([4.0, 4.0, 4.0])  # not a centre pixel
    feat, cxyz, cmask = emb(xyz)
    with torch.no_grad():
        alone = torch.relu(emb.mlp[0].bias)  # MLP(0)
    torch.testing.assert_close(feat[0, 0, 0], alone)
    assert cmask[0].tolist() == [[True, False], [False, False]]
    assert (feat[0][~cmask[0]] == 0).all() and (cxyz[0][~cmask[0]] == 0).all()
    feat, _, cmask = emb(torch.zeros(2, 4, 4, 3, dtype=DT))
    assert torch.isfinite(feat).all() and (feat == 0).all() and not cmask.any()


def test_non_multiple_sizes():
    """6 x 20 with stride (4, 8): centres (0|4, 0|8|16), i.e. ceil sizes; without the column
    wrap this is the image padded with invalid pixels; with it, the true seam is kept."""
    torch.manual_seed(0)
    xyz, mask, _ = random_scan(H=6, W=20)
    for wrap in (True, False):
        emb = KernelPatchEmbedding(kernel=(3, 7), k=5, max_dist=None, mlp=(4,), wrap_columns=wrap).to(DT)
        with torch.no_grad():
            got, cxyz, cmask = emb(xyz, mask)
            assert got.shape == (2, 2, 3, 4)
            torch.testing.assert_close(got, naive_embedding(emb, xyz, mask), atol=1e-12, rtol=0)
            if not wrap:
                pad = torch.nn.functional.pad
                got_pad = emb(pad(xyz, (0, 0, 0, 4, 0, 2)), pad(mask, (0, 4, 0, 2), value=False))[0]
                torch.testing.assert_close(got, got_pad)
        assert torch.equal(cmask, mask[:, ::4, ::8])


def test_gradcheck_xyz():
    torch.manual_seed(0)
    emb = KernelPatchEmbedding(stride=(2, 4), kernel=(3, 5), k=15, max_dist=None, mlp=(4, 3)).to(DT)
    xyz, mask, _ = random_scan(B=1, H=4, W=8, p=0.8, seed=2)
    xyz = xyz.detach().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: emb(p, mask)[0], (xyz,), eps=1e-6, atol=1e-6)
    # and the gradient is not trivially zero
    emb(xyz, mask)[0].sum().backward()
    assert xyz.grad[mask].abs().sum() > 0 and (xyz.grad[~mask] == 0).all()


def test_bad_inputs():
    emb = KernelPatchEmbedding()
    with pytest.raises(ValueError, match=r"xyz must have shape \(B, H, W, 3\)"):
        emb(torch.zeros(1, 8, 16, 4))
    with pytest.raises(TypeError, match="xyz"):
        emb(torch.zeros(1, 8, 16, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="mask"):
        emb(torch.zeros(1, 8, 16, 3), torch.zeros(1, 8, 15, dtype=torch.bool))
    with pytest.raises(TypeError, match="mask"):
        emb(torch.zeros(1, 8, 16, 3), torch.zeros(1, 8, 16))
    with pytest.raises(ValueError, match="kernel"):
        KernelPatchEmbedding(kernel=(8, 15))
    with pytest.raises(ValueError, match="features"):
        emb(torch.zeros(1, 8, 16, 3), None, torch.zeros(1, 8, 16, 1))


@pytest.mark.real_data
def test_real_scan_forward_backward():
    from tests.conftest import kitti_scan

    import lidarreg

    img = lidarreg.RangeProjection("hdl64")(kitti_scan(0))
    assert img.xyz.shape == (1, 64, 1792, 3)
    torch.manual_seed(0)
    emb = KernelPatchEmbedding(in_features=1)
    xyz = img.xyz.clone().requires_grad_(True)
    feat, cxyz, cmask = emb(xyz, img.mask, img.features)
    assert feat.shape == (1, 16, 224, 16)
    assert torch.equal(cmask, img.mask[:, ::4, ::8]) and torch.equal(cxyz, img.xyz[:, ::4, ::8])
    assert torch.isfinite(feat).all() and (feat[~cmask] == 0).all()
    assert (feat[cmask].abs().sum(-1) > 0).float().mean() > 0.5
    (feat * torch.randn_like(feat)).sum().backward()
    for name, p in emb.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert torch.isfinite(xyz.grad).all() and xyz.grad.abs().sum() > 0
    assert (xyz.grad[~img.mask] == 0).all()
