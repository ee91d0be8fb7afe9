"""lidarreg.layers.refinement: AttentiveCostVolume, SetUpConv, PWCPoseRefiner (RegFormer++ Sec. 3.7).

The layers are compared with naive per-pixel implementations written here (brute-force
window search, python loops), the warp / re-projection with a synthetic pair whose true
pose is known, and the whole refiner is run forward and backward on a real KITTI pair.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import lidarreg
from lidarreg.geometry import quat_normalize, se3_from_qt, se3_inverse, transform_points
from lidarreg.layers.pose import PoseHead
from lidarreg.layers.cost_volume import AttentiveCostVolume
from lidarreg.layers.pyramid import PyramidLevel
from lidarreg.layers.refinement import PWCPoseRefiner, SetUpConv, estimate_row_elevation, source_lattice
from lidarreg.sensors import Sensor

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


# ------------------------------------------------------------------------------ fixtures
def centre_grid(B: int, h: int, w: int, fov_up: float, fov_down: float, gen: torch.Generator,
                invalid: float = 0.1, dtype=torch.float64):
    """Points exactly at the centre (elevation bin, azimuth column) of every pixel.

    Returns xyz (B, h, w, 3) (0 at invalid pixels), mask (B, h, w) and the (h,) row
    elevations in degrees. ``reproject`` maps each point back to its own pixel exactly.
    """
    elev = fov_up - (torch.arange(h, dtype=torch.float64) + 0.5) * (fov_up - fov_down) / h
    az = math.pi * (1 - 2 * (torch.arange(w, dtype=torch.float64) + 0.5) / w)
    e, a = torch.meshgrid(torch.deg2rad(elev), az, indexing="ij")
    rng = 5 + 35 * torch.rand(B, h, w, generator=gen, dtype=torch.float64)
    xyz = rng[..., None] * torch.stack([torch.cos(e) * torch.cos(a), torch.cos(e) * torch.sin(a), torch.sin(e)], -1)
    mask = torch.rand(B, h, w, generator=gen) >= invalid
    return (xyz * mask[..., None]).to(dtype), mask, elev


def axis_angle(axis, deg, dtype=torch.float64):
    axis = torch.as_tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    a = math.radians(deg)
    return torch.cat([torch.tensor([math.cos(a / 2)], dtype=torch.float64), math.sin(a / 2) * axis]).to(dtype)


def stride_pyramid(xyz, mask, feat_fn, row_elev, steps):
    """Levels by stride sampling ``xyz[:, ::sh, ::sw]``; feat_fn(level, xyz, mask) -> features."""
    out = []
    for lv, (sh, sw) in enumerate(steps):
        x, m = xyz[:, ::sh, ::sw], mask[:, ::sh, ::sw]
        re = None if row_elev is None else row_elev[:, ::sh]
        out.append(PyramidLevel(x, feat_fn(lv, x, m), m, re))
    return out


def random_feat(channels, seed):
    g = torch.Generator().manual_seed(seed)

    def fn(lv, x, m):
        f = torch.randn(*x.shape[:3], channels[lv], generator=g, dtype=x.dtype)
        return f * m[..., None]

    return fn


SMALL_STEPS = [(1, 1), (2, 2), (4, 4), (4, 8)]  # 8x64 -> 8x64, 4x32, 2x16, 2x8


def small_pair(B=2, dtype=torch.float32, channels=(6, 8, 10, 12), seed=0, pose=None, steps=None):
    """A small synthetic source / target pyramid pair (8x64 scans), target = pose(source).

    ``steps``: the (row, column) strides of levels 0..3 (default ``SMALL_STEPS``)."""
    steps = SMALL_STEPS if steps is None else steps
    g = torch.Generator().manual_seed(seed)
    xyz_t, mask_t, elev = centre_grid(B, 8, 64, 2.0, -24.8, g)
    if pose is None:
        pose = (axis_angle([0.1, 0.05, 1.0], 4.0), torch.tensor([0.6, -0.3, 0.05], dtype=torch.float64))
    q, t = pose
    T = se3_from_qt(q, t)
    src_pts = transform_points(se3_inverse(T), xyz_t.reshape(B, -1, 3))
    src_pts = torch.where(mask_t.reshape(B, -1, 1), src_pts, 0.0)
    sensor = Sensor(8, 64, 2.0, -24.8, 120.0, rows="elevation", name="test8")
    proj = lidarreg.RangeProjection(sensor)([src_pts[b][mask_t[b].reshape(-1)] for b in range(B)])
    re = proj.row_elevation.to(dtype)
    re_t = elev.to(dtype).expand(B, -1).clone()
    ch = channels[:3]
    src = stride_pyramid(proj.xyz.to(dtype), proj.mask, random_feat(ch, seed + 1), re, steps[:3])
    tgt = stride_pyramid(xyz_t.to(dtype), mask_t, random_feat(ch, seed + 2), re_t, steps[:3])
    sh, sw = steps[3]
    x3, m3 = proj.xyz.to(dtype)[:, ::sh, ::sw], proj.mask[:, ::sh, ::sw]
    g3 = torch.Generator().manual_seed(seed + 3)
    me3 = torch.randn(*x3.shape[:3], channels[3], generator=g3, dtype=dtype) * m3[..., None]
    coarse = PyramidLevel(x3, me3, m3)
    return src, tgt, coarse, (q.to(dtype), t.to(dtype))


def small_refiner(channels=(6, 8, 10, 12), **kw):
    torch.manual_seed(0)
    args = dict(windows_target=(3, 7), cost_mlp1=(16, 8), cost_mlp2=(12, 8), upconv_window=(3, 5),
                upconv_mlp=(16, 8), upconv_mlp2=(8,), embedding_mlp=(16, 8), head_mlp=(12, 8))
    args.update(kw)
    return PWCPoseRefiner(channels, **args)


def randomise_heads(refiner, seed=5):
    """FC weights of a trained size: the residual poses then depend on the inputs (for the
    Procrustes residual: random confidences and match logits)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        if refiner.residual == "procrustes":
            layers = [h.confidence for h in refiner.head] + [c.match_logit for c in refiner.cost]
        else:
            layers = [fc for head in refiner.head for fc in (head.fc_q, head.fc_t)]
        for fc in layers:
            fc.weight.copy_(0.3 * torch.randn(fc.weight.shape, generator=g, dtype=fc.weight.dtype))


# ------------------------------------------------------------------ naive implementations
def naive_window_knn(ref_xyz, ref_mask, center, query, kernel, k, max_dist, wrap=True):
    """Flat indices of the k nearest valid pixels of a window, ties by flat index (brute force)."""
    H, W = ref_mask.shape
    kh, kw = kernel
    r0, c0 = int(center[0]), int(center[1])
    cand = []
    for dr in range(-(kh // 2), kh // 2 + 1):
        r = r0 + dr
        if not 0 <= r < H:
            continue
        for dc in range(-(kw // 2), kw // 2 + 1):
            c = c0 + dc
            if wrap:
                c %= W
            elif not 0 <= c < W:
                continue
            if not ref_mask[r, c]:
                continue
            d = ref_xyz[r, c] - query
            d2 = float((d * d).sum())
            if max_dist is None or d2 < max_dist ** 2:
                cand.append((d2, r * W + c))
    cand.sort()
    return [i for _, i in cand[:k]]


def pos_enc(p, nbrs):
    diff = nbrs - p
    return torch.cat([p.expand_as(nbrs), nbrs, diff, diff.norm(dim=-1, keepdim=True)], -1)


def naive_cost_volume(m: AttentiveCostVolume, source, target, warped, pixels):
    """Point-to-patch then patch-to-patch, one pixel at a time (batch element 0..B-1)."""
    B, h, w, _ = source.xyz.shape
    C = m.out_channels
    out = torch.zeros(B, h, w, C, dtype=warped.dtype)
    for b in range(B):
        txyz, tfeat = target.xyz[b].reshape(-1, 3), target.feat[b].reshape(-1, target.channels)
        cost = torch.zeros(h, w, C, dtype=warped.dtype)
        for r in range(h):
            for c in range(w):
                if not source.mask[b, r, c] or pixels[b, r, c, 0] < 0:
                    continue
                p = warped[b, r, c]
                nb = naive_window_knn(target.xyz[b], target.mask[b], pixels[b, r, c], p, m.kernel_target,
                                      m.k_target, None, m.wrap)
                if not nb:
                    continue
                e = pos_enc(p, txyz[nb])
                f = source.feat[b, r, c].expand(len(nb), -1)
                hk = m.mlp1(torch.cat([e, f, tfeat[nb]], -1))
                a = torch.softmax(m.attn_a(torch.cat([m.enc_a(e), hk], -1)), dim=0)
                cost[r, c] = (a * hk).sum(0)
        wflat, cflat = warped[b].reshape(-1, 3), cost.reshape(-1, C)
        for r in range(h):
            for c in range(w):
                if not source.mask[b, r, c]:
                    continue
                nb = naive_window_knn(source.xyz[b], source.mask[b], (r, c), source.xyz[b, r, c], m.kernel_source,
                                      m.k_source, m.max_dist_source, m.wrap)
                assert nb and nb[0] == r * w + c  # the point itself is its nearest neighbour
                e = pos_enc(warped[b, r, c], wflat[nb])
                f = source.feat[b, r, c].expand(len(nb), -1)
                att = torch.softmax(m.attn_b(torch.cat([m.enc_b(e), f, cflat[nb]], -1)), dim=0)
                out[b, r, c] = (att * cflat[nb]).sum(0)
    return out


def naive_set_upconv(m: SetUpConv, cxyz, cfeat, cmask, fxyz, ffeat, fmask, stride):
    B, hf, wf, _ = fxyz.shape
    hc, wc = cmask.shape[1:]
    out = torch.zeros(B, hf, wf, m.out_channels, dtype=fxyz.dtype)
    for b in range(B):
        cx, cf = cxyz[b].reshape(-1, 3), cfeat[b].reshape(-1, cfeat.shape[-1])
        for r in range(hf):
            for c in range(wf):
                if not fmask[b, r, c]:
                    continue
                centre = (min(r // stride[0], hc - 1), min(c // stride[1], wc - 1))
                nb = naive_window_knn(cxyz[b], cmask[b], centre, fxyz[b, r, c], m.kernel, m.k, m.max_dist, m.wrap)
                if nb:
                    hmax = m.mlp(torch.cat([cf[nb], cx[nb] - fxyz[b, r, c]], -1)).amax(0)
                else:
                    hmax = torch.zeros(m.mlp[-2].out_features, dtype=fxyz.dtype)
                x = torch.cat([hmax, ffeat[b, r, c]]) if m.fine_channels else hmax
                out[b, r, c] = m.mlp2(x)
    return out


def tiny_level(B, h, w, C, gen, invalid=0.25, dtype=torch.float64, scale=3.0):
    xyz = (torch.rand(B, h, w, 3, generator=gen, dtype=dtype) - 0.5) * 2 * scale
    mask = torch.rand(B, h, w, generator=gen) >= invalid
    feat = torch.randn(B, h, w, C, generator=gen, dtype=dtype)
    return PyramidLevel(xyz * mask[..., None], feat * mask[..., None], mask)


# ----------------------------------------------------------------------- cost volume
def test_cost_volume_matches_naive():
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    src = tiny_level(2, 4, 10, 3, g)
    tgt = tiny_level(2, 5, 12, 3, g)
    m = AttentiveCostVolume(3, kernel_target=(3, 5), k_target=3, kernel_source=(3, 3), k_source=2,
                            max_dist_source=2.0, mlp1=(8, 6), mlp2=(7, 6)).double()
    warped = src.xyz + 0.1 * torch.randn(src.xyz.shape, generator=g, dtype=torch.float64)
    pixels = torch.stack([torch.randint(0, 5, (2, 4, 10), generator=g), torch.randint(0, 12, (2, 4, 10), generator=g)],
                         -1)
    pixels[0, 1, 3] = -1  # a point that could not be re-projected finds nothing
    with torch.no_grad():
        out = m(src, tgt, warped, pixels)
        ref = naive_cost_volume(m, src, tgt, warped * src.mask[..., None], pixels)
    assert out.shape == (2, 4, 10, 6)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-12)
    assert float(out[~src.mask].abs().max()) == 0.0
    assert float(out[src.mask].abs().sum(-1).min()) > 0  # every valid point has at least itself
    # the neighbour lookup alone
    idx, d2 = m.target_neighbours(src, tgt, warped, pixels)
    assert bool((idx[0, 1, 3] == -1).all()) and bool((idx[~src.mask] == -1).all())


def test_cost_volume_gradcheck():
    g = torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    src = tiny_level(1, 3, 6, 2, g)
    tgt = tiny_level(1, 3, 6, 2, g)
    m = AttentiveCostVolume(2, kernel_target=(3, 3), k_target=3, kernel_source=(3, 3), k_source=2,
                            max_dist_source=None, mlp1=(5, 4), mlp2=(4,)).double()
    warped = (src.xyz + 0.05).requires_grad_(True)
    pixels = torch.stack(torch.meshgrid(torch.arange(3), torch.arange(6), indexing="ij"), -1)[None]
    sf = src.feat.clone().requires_grad_(True)
    tf = tgt.feat.clone().requires_grad_(True)

    def fn(wx, a, b):
        return m(PyramidLevel(src.xyz, a, src.mask), PyramidLevel(tgt.xyz, b, tgt.mask), wx, pixels)

    assert torch.autograd.gradcheck(fn, (warped, sf, tf))


# --------------------------------------------------------------------------- set upconv
@pytest.mark.parametrize("explicit_stride", [False, True])
def test_set_upconv_matches_naive(explicit_stride):
    g = torch.Generator().manual_seed(2)
    torch.manual_seed(2)
    fine = tiny_level(2, 4, 12, 3, g)
    coarse = tiny_level(2, 2, 4, 5, g)
    m = SetUpConv(5, 3, kernel=(3, 3), k=3, max_dist=2.5, mlp=(8, 6), mlp2=(7,),
                  stride=(2, 3) if explicit_stride else None).double()
    assert m.resolve_stride((2, 4), (4, 12)) == (2, 3)
    with torch.no_grad():
        out = m(coarse.xyz, coarse.feat, coarse.mask, fine.xyz, fine.feat, fine.mask)
    ref = naive_set_upconv(m, coarse.xyz, coarse.feat, coarse.mask, fine.xyz, fine.feat, fine.mask, (2, 3))
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-12)
    assert float(out[~fine.mask].abs().max()) == 0.0
    # without fine features and without MLP2: the max-pooled features themselves
    m0 = SetUpConv(5, 0, kernel=(3, 3), k=3, max_dist=2.5, mlp=(8, 6), mlp2=()).double()
    assert m0.out_channels == 6
    out0 = m0(coarse.xyz, coarse.feat, coarse.mask, fine.xyz, None, fine.mask)
    torch.testing.assert_close(out0, naive_set_upconv(m0, coarse.xyz, coarse.feat, coarse.mask, fine.xyz, None,
                                                      fine.mask, (2, 3)), rtol=1e-10, atol=1e-12)


def test_set_upconv_gradients_match_naive_and_neighbours_can_be_shared():
    """The first Linear evaluated before the gather is the same function with the same
    gradients (features, coarse points and every parameter); a search done once and passed
    as ``neighbours`` gives the same output; a wrong one is refused."""
    g = torch.Generator().manual_seed(5)
    torch.manual_seed(5)
    fine = tiny_level(2, 4, 12, 3, g)
    coarse = tiny_level(2, 2, 4, 5, g)
    m = SetUpConv(5, 3, kernel=(3, 3), k=3, max_dist=2.5, mlp=(8, 6), mlp2=(7,)).double()
    feat = coarse.feat.clone().requires_grad_()
    cxyz = coarse.xyz.clone().requires_grad_()
    w = torch.randn(2, 4, 12, 7, generator=g, dtype=torch.float64)

    def grads(fn):
        m.zero_grad()
        feat.grad = cxyz.grad = None
        (fn() * w).sum().backward()
        return [feat.grad.clone(), cxyz.grad.clone()] + [p.grad.clone() for p in m.parameters()]

    got = grads(lambda: m(cxyz, feat, coarse.mask, fine.xyz, fine.feat, fine.mask))
    ref = grads(lambda: naive_set_upconv(m, cxyz, feat, coarse.mask, fine.xyz, fine.feat, fine.mask, (2, 3)))
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    nbrs = m.neighbours(coarse.xyz, coarse.mask, fine.xyz, fine.mask)
    assert nbrs.shape == (2, 4, 12, 3) and bool((nbrs[~fine.mask] == -1).all())
    with torch.no_grad():
        a = m(coarse.xyz, coarse.feat, coarse.mask, fine.xyz, fine.feat, fine.mask)
        b = m(coarse.xyz, coarse.feat, coarse.mask, fine.xyz, fine.feat, fine.mask, neighbours=nbrs)
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="neighbours must be int64 of shape"):
        m(coarse.xyz, coarse.feat, coarse.mask, fine.xyz, fine.feat, fine.mask, neighbours=nbrs[..., :2])


def test_set_upconv_gradcheck():
    g = torch.Generator().manual_seed(3)
    torch.manual_seed(3)
    fine = tiny_level(1, 2, 6, 2, g)
    coarse = tiny_level(1, 1, 3, 3, g, invalid=0.0)
    m = SetUpConv(3, 2, kernel=(1, 3), k=2, mlp=(4,), mlp2=(3,)).double()
    args = [t.clone().requires_grad_(True) for t in (coarse.xyz, coarse.feat, fine.xyz, fine.feat)]
    assert torch.autograd.gradcheck(lambda cx, cf, fx, ff: m(cx, cf, coarse.mask, fx, ff, fine.mask), args)


def test_set_upconv_bad_input():
    m = SetUpConv(5, 3)
    g = torch.Generator().manual_seed(0)
    fine = tiny_level(1, 4, 12, 3, g, dtype=torch.float32)
    coarse = tiny_level(1, 3, 5, 5, g, dtype=torch.float32)
    with pytest.raises(ValueError, match="cannot infer the stride"):
        m(coarse.xyz, coarse.feat, coarse.mask, fine.xyz, fine.feat, fine.mask)
    with pytest.raises(ValueError, match=r"coarse_feat must have shape \(1, 3, 5, 5\)"):
        m(coarse.xyz, coarse.feat[..., :4], coarse.mask, fine.xyz, fine.feat, fine.mask)
    with pytest.raises(ValueError, match="fine_mask must be bool"):
        m(coarse.xyz, coarse.feat, coarse.mask, fine.xyz, fine.feat, fine.mask.float())
    with pytest.raises(ValueError, match="kernel must hold odd positive sizes"):
        SetUpConv(5, 3, kernel=(4, 5))
    with pytest.raises(ValueError, match="max_dist"):
        SetUpConv(5, 3, max_dist=-1.0)


# ------------------------------------------------------------- warping: known true pose
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_warp_with_true_pose_finds_identical_points(dtype):
    """Target = points at pixel centres; source = the inverse pose applied to them.

    Warping the source with the true pose puts every source point onto its target point;
    ``reproject`` gives exactly that point's pixel, and the cost volume's point-to-patch
    lookup finds it at distance 0 as nearest neighbour, for every valid source point.
    """
    B, H, W = 2, 16, 224
    g = torch.Generator().manual_seed(7)
    xyz_t, mask_t, elev = centre_grid(B, H, W, 2.0, -24.8, g)
    q = axis_angle([0.05, -0.02, 1.0], 12.0)
    t = torch.tensor([1.2, -0.6, 0.08], dtype=torch.float64)
    T = se3_from_qt(q, t)
    flat_t = xyz_t.reshape(B, -1, 3)
    clouds, owners = [], []
    for b in range(B):
        idx = torch.nonzero(mask_t[b].reshape(-1)).flatten()
        clouds.append(transform_points(se3_inverse(T), flat_t[b, idx][None])[0])
        owners.append(idx)
    sensor = Sensor(H, W, 2.0, -24.8, 120.0, rows="elevation", name="test16")
    proj = lidarreg.RangeProjection(sensor)(clouds)
    assert proj.row_mode == "elevation"
    mask_s = proj.mask
    assert int(mask_s.sum()) > 0.6 * int(mask_t.sum())  # some points leave the FOV or collide
    # the target pixel each source pixel's point came from
    true_flat = torch.stack([torch.where(proj.index[b] >= 0, owners[b][proj.index[b].clamp(min=0)], -1)
                             for b in range(B)])

    refiner = small_refiner()
    src_xyz = proj.xyz.to(dtype)
    warped = refiner.warp(src_xyz, mask_s, q.to(dtype).expand(B, 4), t.to(dtype).expand(B, 3))
    # the clouds coincide
    expect = torch.stack([flat_t[b][true_flat[b].clamp(min=0)] for b in range(B)]).to(dtype)
    tol = 1e-9 if dtype == torch.float64 else 2e-5
    err = (warped - expect).norm(dim=-1)[mask_s]
    assert float(err.max()) < tol
    # reproject is exact on this sensor
    row_elev = proj.row_elevation.to(dtype)
    torch.testing.assert_close(row_elev[0].double(), elev, rtol=0, atol=1e-5)
    pixels = lidarreg.reproject(warped.reshape(B, -1, 3), row_elev, W).reshape(B, H, W, 2)
    assert torch.equal(pixels[mask_s], torch.stack([true_flat // W, true_flat % W], -1)[mask_s])
    # the point-to-patch lookup finds the identical point at distance 0
    C = 4
    src = PyramidLevel(src_xyz, torch.zeros(B, H, W, C, dtype=dtype), mask_s, row_elev)
    tgt = PyramidLevel(xyz_t.to(dtype), torch.zeros(B, H, W, C, dtype=dtype), mask_t, row_elev)
    cv = AttentiveCostVolume(C, kernel_target=(5, 15), k_target=6).to(dtype)
    idx, d2 = cv.target_neighbours(src, tgt, warped, pixels)
    assert torch.equal(idx[..., 0][mask_s], true_flat[mask_s])
    assert float(d2[..., 0][mask_s].max()) < tol ** 2 * 4
    assert bool((idx[..., 1:][mask_s] != true_flat[mask_s][:, None]).all())  # no duplicates
    # the test is discriminative: without the warp most points are far from their match
    ident = refiner.warp(src_xyz, mask_s, torch.tensor([1.0, 0, 0, 0], dtype=dtype).expand(B, 4),
                         torch.zeros(B, 3, dtype=dtype))
    pix0 = lidarreg.reproject(ident.reshape(B, -1, 3), row_elev, W).reshape(B, H, W, 2)
    _, d2_0 = cv.target_neighbours(src, tgt, ident, pix0)
    assert float((d2_0[..., 0][mask_s] > 0.01).double().mean()) > 0.9
    # the row elevations estimated from the target's own points are the bin centres
    torch.testing.assert_close(estimate_row_elevation(xyz_t, mask_t)[0], elev, rtol=0, atol=1e-9)


# -------------------------------------------------------------------------------- refiner
def test_refiner_outputs_unit_finite_and_shapes():
    src, tgt, coarse, _ = small_pair()
    refiner = small_refiner()
    randomise_heads(refiner)
    q3 = quat_normalize(torch.tensor([[1.0, 0.02, -0.01, 0.03], [0.9, 0.0, 0.1, -0.2]]))
    t3 = torch.tensor([[0.5, -0.2, 0.0], [0.1, 0.3, -0.1]])
    with torch.no_grad():
        poses, emb = refiner(src, tgt, coarse, q3, t3)
    assert len(poses) == len(emb) == 4
    assert poses[3][0] is q3 and poses[3][1] is t3 and emb[3] is coarse.feat
    for lv, (q, t) in enumerate(poses):
        assert q.shape == (2, 4) and t.shape == (2, 3)
        assert torch.isfinite(q).all() and torch.isfinite(t).all()
        torch.testing.assert_close(q.norm(dim=-1), torch.ones(2), rtol=0, atol=1e-5)
    for lv in range(3):
        assert emb[lv].shape == (*src[lv].xyz.shape[:3], 8)
        assert float(emb[lv][~src[lv].mask].abs().max()) == 0.0
    # the residuals are not trivially zero: the poses move between levels
    assert float((poses[0][1] - poses[3][1]).abs().max()) > 1e-3


def test_refiner_identity_residuals_keep_the_pose():
    src, tgt, coarse, (q, t) = small_pair()
    refiner = small_refiner()
    with torch.no_grad():
        for head in refiner.head:
            head.fc_q.weight.zero_()
            head.fc_t.weight.zero_()
    q3, t3 = q.expand(2, 4), t.expand(2, 3)
    poses, _ = refiner(src, tgt, coarse, q3, t3)
    for qq, tt in poses:
        assert torch.equal(qq, q3) and torch.equal(tt, t3)


def fixed_residuals(refiner, residual):
    """Set every level's head to output the residual ``{level: (dq, dt)}`` whatever its input
    (FC weights 0, the residual as the biases); returns a start ``(q3 (2, 4), t3 (2, 3))``."""
    with torch.no_grad():
        for lv, (dq, dt) in residual.items():
            head = refiner.head[lv]
            head.fc_q.weight.zero_()
            head.fc_t.weight.zero_()
            head.fc_q.bias.copy_(dq.float())
            head.fc_t.bias.copy_(torch.tensor(dt))
    return axis_angle([0.3, 0.2, 1.0], 25.0).float().expand(2, 4), torch.tensor([2.0, -1.0, 0.3]).expand(2, 3)


def test_refiner_composes_residuals_as_eq_17_18():
    """Fixed residuals per level (FC weights 0, chosen biases): the poses follow Eq. 16-17."""
    src, tgt, coarse, _ = small_pair()
    refiner = small_refiner()
    residual = {2: (axis_angle([0, 0, 1], 3.0), [1.0, 0.0, 0.0]),
                1: (axis_angle([1, 0, 0], -2.0), [0.0, 0.5, 0.0]),
                0: (axis_angle([0, 1, 1], 1.0), [0.0, 0.0, -0.2])}
    q3, t3 = fixed_residuals(refiner, residual)
    poses, _ = refiner(src, tgt, coarse, q3, t3)
    T = se3_from_qt(q3.double(), t3.double())
    for lv in (2, 1, 0):
        dq, dt = residual[lv]
        T = se3_from_qt(dq, torch.tensor(dt, dtype=torch.float64)) @ T
        torch.testing.assert_close(se3_from_qt(*poses[lv]).double(), T, rtol=0, atol=1e-5)


def test_max_step_keeps_the_start_of_a_level_whose_residual_leaves_the_trust_region():
    """In inference a residual past ``max_step`` (metres, degrees) is not applied; the others
    are, as Eq. 16-17 say; in training every residual is applied."""
    src, tgt, coarse, _ = small_pair()
    residual = {2: (axis_angle([0, 0, 1], 3.0), [0.5, 0.0, 0.0]),  # turns 3 deg: past 2.5
                1: (axis_angle([1, 0, 0], -2.0), [0.0, 0.5, 0.0]),
                0: (axis_angle([0, 1, 1], 1.0), [0.0, 0.0, -0.9])}  # moves 0.9 m: past 0.8
    refiner = small_refiner(max_step=(0.8, 2.5))
    q3, t3 = fixed_residuals(refiner, residual)
    T3 = se3_from_qt(q3.double(), t3.double())
    for training, applied in ((False, (1,)), (True, (2, 1, 0))):
        refiner.train(training)
        with torch.no_grad():
            poses, _ = refiner(src, tgt, coarse, q3, t3)
        T = T3
        for lv in (2, 1, 0):
            if lv in applied:
                dq, dt = residual[lv]
                T = se3_from_qt(dq, torch.tensor(dt, dtype=torch.float64)) @ T
            torch.testing.assert_close(se3_from_qt(*poses[lv]).double(), T, rtol=0, atol=1e-5)
    refiner.eval()
    with torch.no_grad():  # within the trust region: the same poses as without one, bit for bit
        refiner.max_step = (10.0, 10.0)
        a = refiner(src, tgt, coarse, q3, t3).poses
        refiner.max_step = None
        b = refiner(src, tgt, coarse, q3, t3).poses
    assert all(torch.equal(x, y) for pa, pb in zip(a, b) for x, y in zip(pa, pb))
    for bad, err in (((1.0,), TypeError), ((0.0, 2.0), ValueError), ("far", TypeError)):
        with pytest.raises(err, match="max_step"):
            small_refiner(max_step=bad)


def garbage_copy(level: PyramidLevel, gen, nan: bool) -> PyramidLevel:
    inv = ~level.mask
    xyz, feat = level.xyz.clone(), level.feat.clone()
    xyz[inv] = torch.randn(int(inv.sum()), 3, generator=gen) * 30
    feat[inv] = torch.randn(int(inv.sum()), feat.shape[-1], generator=gen) * 1e3
    if nan:
        xyz.view(-1, 3)[torch.nonzero(inv.reshape(-1)).flatten()[::2]] = float("nan")
        feat.view(-1, feat.shape[-1])[torch.nonzero(inv.reshape(-1)).flatten()[1::2]] = float("inf")
    return PyramidLevel(xyz, feat, level.mask, level.row_elevation)


@pytest.mark.parametrize("residual", ["regression", "procrustes"])
@pytest.mark.parametrize("nan", [False, True])
def test_refiner_ignores_invalid_pixels(nan, residual):
    src, tgt, coarse, (q, t) = small_pair()
    refiner = small_refiner(residual=residual)
    randomise_heads(refiner)
    q3, t3 = q.expand(2, 4), t.expand(2, 3)
    logits = torch.randn(*coarse.feat.shape) * coarse.mask[..., None]
    poses, emb = refiner(src, tgt, coarse, q3, t3, coarse_logits=logits)
    g = torch.Generator().manual_seed(11)
    src2 = [garbage_copy(lv, g, nan) for lv in src]
    tgt2 = [garbage_copy(lv, g, nan) for lv in tgt]
    coarse2 = garbage_copy(coarse, g, nan)
    logits2 = logits.clone()
    logits2[~coarse.mask] = 1e4
    for lv in src2 + tgt2 + [coarse2]:
        lv.feat.requires_grad_(True)
    poses2, emb2 = refiner(src2, tgt2, coarse2, q3, t3, coarse_logits=logits2)
    for (qa, ta), (qb, tb) in zip(poses, poses2):
        torch.testing.assert_close(qb, qa, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(tb, ta, rtol=1e-6, atol=1e-7)
    for lv in range(3):
        m = src[lv].mask
        torch.testing.assert_close(emb2[lv][m], emb[lv][m], rtol=1e-6, atol=1e-7)
        assert float(emb2[lv].detach()[~m].abs().max()) == 0.0
    loss = sum(qq.sum() + tt.sum() for qq, tt in poses2[:3])
    loss.backward()
    for lv in src2 + tgt2 + [coarse2]:
        assert torch.isfinite(lv.feat.grad).all()
        assert float(lv.feat.grad[~lv.mask].abs().max()) == 0.0


@pytest.mark.parametrize("residual", ["regression", "procrustes"])
def test_source_keep_runs_the_level_on_its_lattice_alone(residual):
    """``source_keep=(n, 1, 1)`` is the same refiner given a level-0 source mask with the
    pixels off the lattice cleared: the same poses, and the dropped pixels' points and
    features change nothing. A lattice that drops pixels changes the level-0 pose."""
    src, tgt, coarse, (q, t) = small_pair()
    q3, t3 = q.expand(2, 4), t.expand(2, 3)
    full = small_refiner(residual=residual)
    randomise_heads(full)
    kept = small_refiner(residual=residual, source_keep=(2, 1, 1))
    kept.load_state_dict(full.state_dict())
    assert kept.source_keep == (2, 1, 1) and full.source_keep == (1, 1, 1)
    lattice = source_lattice(*src[0].mask.shape[1:], 2)
    masked = [PyramidLevel(src[0].xyz, src[0].feat, src[0].mask & lattice, src[0].row_elevation)] + list(src[1:])
    with torch.no_grad():
        want, _ = full(masked, tgt, coarse, q3, t3)
        got, emb = kept(src, tgt, coarse, q3, t3)
        dense, _ = full(src, tgt, coarse, q3, t3)
        g = torch.Generator().manual_seed(3)
        off = src[0].mask & ~lattice
        xyz, feat = src[0].xyz.clone(), src[0].feat.clone()
        xyz[off] = torch.randn(int(off.sum()), 3, generator=g) * 30
        feat[off] = torch.randn(int(off.sum()), feat.shape[-1], generator=g) * 1e3
        scrambled = [PyramidLevel(xyz, feat, src[0].mask, src[0].row_elevation)] + list(src[1:])
        again, _ = kept(scrambled, tgt, coarse, q3, t3)
    for (qa, ta), (qb, tb), (qc, tc) in zip(want, got, again):
        assert torch.equal(qa, qb) and torch.equal(ta, tb)
        torch.testing.assert_close(qc, qb, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(tc, tb, rtol=1e-6, atol=1e-7)
    assert float(emb[0][off].abs().max()) == 0.0
    assert float((dense[0][1] - got[0][1]).abs().max()) > 1e-5  # the lattice is not a no-op
    for lv in (1, 2):  # the coarser levels are the dense refiner's
        assert torch.equal(dense[lv][1], got[lv][1])


def test_source_lattice_keeps_one_pixel_in_n_of_every_row_and_column():
    for n in (1, 2, 4):
        keep = source_lattice(16, 224, n)
        assert keep.dtype == torch.bool and keep.shape == (16, 224)
        assert bool((keep.sum(1) == 224 // n).all())
        if n <= 16:
            assert bool((keep.sum(0) >= 16 // n).all())
        assert bool(keep[0, 0]) and bool(keep[1, n - 1]) and (n == 1 or not bool(keep[0, 1]))
    with pytest.raises(ValueError, match="source_keep"):
        small_refiner(source_keep=(0, 1, 1))


# ------------------------------------------------------------ the Procrustes residual
FULL_STEPS = [(1, 1)] * 4  # every level at full resolution: every target point is a candidate


def offset_pose(q, t, metres, degrees):
    """(q, t) followed by a small motion: a rotation of ``degrees`` about a tilted axis and a
    translation of ``metres``."""
    dq = axis_angle([0.2, -0.1, 1.0], degrees, q.dtype)
    dt = torch.tensor([0.8, -0.6, 0.0], dtype=q.dtype) * metres
    T = se3_from_qt(dq, dt) @ se3_from_qt(q, t)
    from lidarreg.geometry import se3_to_qt

    return se3_to_qt(T)


def test_procrustes_residual_recovers_the_true_pose_from_exact_matches():
    """Target = pose(source). Started a few centimetres and a tenth of a degree off (less than
    the points' spacing), sharp matches find every warped point's own target point, and the
    Procrustes residual of level 2 lands on the true pose; levels 1 and 0 keep it."""
    src, tgt, coarse, (q, t) = small_pair(dtype=torch.float64, steps=FULL_STEPS)
    refiner = small_refiner(residual="procrustes", match_radius=None).double()
    with torch.no_grad():
        for cv, head in zip(refiner.cost, refiner.head):
            cv.log_beta.fill_(math.log(1e6))  # per m^2: one-hot on the nearest target point
            head.log_prior.fill_(-40.0)  # no pull towards the identity rotation
    q0, t0 = offset_pose(q, t, 0.03, 0.1)
    T = se3_from_qt(q, t)
    T0 = se3_from_qt(q0, t0)
    assert float((T0[:3, 3] - T[:3, 3]).norm()) > 0.02
    with torch.no_grad():
        poses, _ = refiner(src, tgt, coarse, q0.expand(2, 4), t0.expand(2, 3))
    for lv in (2, 1, 0):
        torch.testing.assert_close(se3_from_qt(*poses[lv]), T.expand(2, 4, 4), rtol=0, atol=1e-7)
    # the regression residual, untrained, keeps the offset start
    reg = small_refiner().double()
    with torch.no_grad():
        poses_r, _ = reg(src, tgt, coarse, q0.expand(2, 4), t0.expand(2, 3))
    assert float((se3_from_qt(*poses_r[0])[:, :3, 3] - T[:3, 3]).norm(dim=-1).min()) > 0.02


def test_cost_volume_matches_are_soft_nearest_neighbours():
    """With zero match logits and the whole in-plane part (gain 1, the default), the correspondence is
    ``Σ_k softmax_k(-beta d^2) q_k`` over the point-to-patch neighbours: the nearest one for
    a large beta, their mean for a tiny one; a point needs 3 neighbours."""
    src, tgt, _, (q, t) = small_pair(dtype=torch.float64, steps=FULL_STEPS)
    q0, t0 = offset_pose(q, t, 0.4, 1.0)
    refiner = small_refiner(residual="procrustes", match_radius=None).double()
    lvl_s, lvl_t = src[0], tgt[0]
    B, h, w, _ = lvl_s.xyz.shape
    warped = refiner.warp(lvl_s.xyz, lvl_s.mask, q0.expand(B, 4), t0.expand(B, 3))
    pixels = lidarreg.reproject(warped.reshape(B, -1, 3), lvl_t.row_elevation, w).reshape(B, h, w, 2)
    cv = refiner.cost[0]
    idx, d2 = cv.target_neighbours(lvl_s, lvl_t, warped, pixels)
    flat_t = lvl_t.xyz.reshape(B, -1, 3)
    nbr = torch.stack([flat_t[b][idx[b].clamp(min=0)] for b in range(B)])  # (B, h, w, k, 3)
    ok = idx >= 0
    for beta in (1e8, 1e-12):
        with torch.no_grad():
            cv.log_beta.fill_(math.log(beta))
            out = cv(lvl_s, lvl_t, warped, pixels)
        has = ok.sum(-1) >= 3
        assert torch.equal(out.has_match, has & lvl_s.mask)
        assert bool((out.mass[has] >= 0).all() and (out.mass[has] <= 1).all()) and float(out.mass[~has].abs().max()) == 0
        if beta > 1:
            expect = nbr[..., 0, :]
        else:
            expect = (nbr * ok[..., None]).sum(-2) / ok.sum(-1, keepdim=True).clamp(min=1)
        torch.testing.assert_close(out.corr[has], expect[has], rtol=1e-9, atol=1e-8)
        assert float(out.corr[~has].abs().max()) == 0.0
        assert out.cost.shape == (B, h, w, cv.out_channels)


def test_point_matches_in_inference_equal_the_general_path():
    """Point matches (gain 1) skip the plane in inference: the same correspondences and masses."""
    src, tgt, _, (q, t) = small_pair(steps=FULL_STEPS)
    refiner = small_refiner(residual="procrustes")
    lvl_s, lvl_t = src[0], tgt[0]
    B, h, w, _ = lvl_s.xyz.shape
    q0, t0 = offset_pose(q.double(), t.double(), 0.4, 1.0)
    warped = refiner.warp(lvl_s.xyz, lvl_s.mask, q0.float().expand(B, 4), t0.float().expand(B, 3))
    pixels = lidarreg.reproject(warped.reshape(B, -1, 3), lvl_t.row_elevation, w).reshape(B, h, w, 2)
    cv = refiner.cost[0]
    general = cv(lvl_s, lvl_t, warped, pixels)  # gradients on: the general path
    with torch.no_grad():
        fast = cv(lvl_s, lvl_t, warped, pixels)
    assert torch.equal(fast.has_match, general.has_match) and bool(general.has_match.any())
    torch.testing.assert_close(fast.corr, general.corr.detach(), rtol=0, atol=1e-5)
    torch.testing.assert_close(fast.mass, general.mass.detach(), rtol=0, atol=1e-6)


def test_cost_volume_matches_lie_on_the_target_plane():
    """With an in-plane gain near 0, a match is the foot of the warped point on the plane of
    its target neighbours: on a planar target the match moves the point along the normal only,
    onto the plane, whatever the in-plane offset; neighbours beyond match_radius do not count."""
    B, h, w = 1, 8, 64
    u, v = torch.meshgrid(torch.linspace(-6, 6, h, dtype=torch.float64), torch.linspace(-12, 12, w, dtype=torch.float64),
                          indexing="ij")
    wall = torch.stack([torch.full_like(u, 10.0), v, u], -1)[None]  # the plane x = 10
    mask = torch.ones(B, h, w, dtype=torch.bool)
    feat = torch.zeros(B, h, w, 4, dtype=torch.float64)
    shift = torch.tensor([0.3, 0.2, -0.1], dtype=torch.float64)  # 0.3 m off the wall, 0.22 m along it
    src = PyramidLevel(wall - shift, feat, mask)
    tgt = PyramidLevel(wall, feat, mask)
    pixels = torch.stack(torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij"), -1)[None]
    cv = AttentiveCostVolume(4, kernel_target=(5, 7), k_target=8, matches=True, match_tangent=1e-9).double()
    out = cv(src, tgt, src.xyz, pixels)
    assert bool(out.has_match.all())
    inner = (slice(None), slice(2, -2), slice(3, -3))  # full windows
    torch.testing.assert_close(out.corr[inner][..., 0], torch.full((h - 4, w - 6), 10.0, dtype=torch.float64)[None],
                               rtol=0, atol=1e-6)  # on the plane
    torch.testing.assert_close(out.corr[inner][..., 1:], src.xyz[inner][..., 1:], rtol=0, atol=1e-6)  # no in-plane move
    assert float(out.mass[inner].min()) > 0.1  # planar neighbourhoods weigh
    near = AttentiveCostVolume(4, kernel_target=(5, 7), k_target=8, matches=True, match_radius=0.05).double()
    assert not bool(near(src, tgt, src.xyz, pixels).has_match.any())  # every neighbour beyond 5 cm


def test_procrustes_residual_with_own_points_as_matches_keeps_the_start():
    """A cost volume that matches every point to itself carries no motion: every level keeps the start."""
    from lidarreg.layers.cost_volume import CostVolumeOutput

    src, tgt, coarse, (q, t) = small_pair()
    refiner = small_refiner(residual="procrustes")
    randomise_heads(refiner)
    for cv in refiner.cost:
        cv.register_forward_hook(lambda m, args, out: CostVolumeOutput(out.cost, args[2] * out.has_match[..., None],
                                                                       out.has_match, out.mass))
    q0, t0 = offset_pose(q, t, 0.5, 2.0)
    with torch.no_grad():
        poses, _ = refiner(src, tgt, coarse, q0.expand(2, 4), t0.expand(2, 3))
    for qq, tt in poses[:3]:
        torch.testing.assert_close(se3_from_qt(qq, tt), se3_from_qt(q0, t0).expand(2, 4, 4), rtol=0, atol=1e-4)


def test_refiner_residual_must_be_known():
    with pytest.raises(ValueError, match="residual"):
        small_refiner(residual="icp")


def test_refiner_row_elevation_fallback():
    """Without target row elevations the refiner estimates them from the target's points."""
    src, tgt, coarse, (q, t) = small_pair()
    refiner = small_refiner()
    randomise_heads(refiner)
    q3, t3 = q.expand(2, 4), t.expand(2, 3)
    poses, emb = refiner(src, tgt, coarse, q3, t3)
    tgt_none = [PyramidLevel(lv.xyz, lv.feat, lv.mask, None) for lv in tgt]
    poses2, emb2 = refiner(src, tgt_none, coarse, q3, t3)
    for (qa, ta), (qb, tb) in zip(poses, poses2):
        torch.testing.assert_close(qb, qa)
        torch.testing.assert_close(tb, ta)


@pytest.mark.parametrize("detach", [False, True])
def test_refiner_detach_pose(detach):
    src, tgt, coarse, (q, t) = small_pair()
    refiner = small_refiner(detach_pose=detach)
    randomise_heads(refiner)
    q3 = q.expand(2, 4).clone().requires_grad_(True)
    t3 = t.expand(2, 3).clone().requires_grad_(True)
    poses, _ = refiner(src, tgt, coarse, q3, t3)
    (poses[0][0].sum() + poses[0][1].sum()).backward()
    if detach:
        assert q3.grad is None and t3.grad is None
    else:
        assert float(q3.grad.abs().sum()) > 0 and float(t3.grad.abs().sum()) > 0


def test_refiner_without_embedding_mask_and_per_level_settings():
    src, tgt, coarse, (q, t) = small_pair()
    refiner = small_refiner(embedding_mask=False, k_target=(4, 3, 2), max_dist_source=None,
                            windows_target=((3, 9), (3, 7), (3, 5)), strides=((2, 2), (2, 2), (1, 2)))
    assert refiner.mask_upconv is None
    assert [c.kernel_target for c in refiner.cost] == [(3, 9), (3, 7), (3, 5)]
    assert [c.k_target for c in refiner.cost] == [4, 3, 2]
    poses, _ = refiner(src, tgt, coarse, q.expand(2, 4), t.expand(2, 3))
    assert all(torch.isfinite(p).all() for pose in poses for p in pose)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU")
def test_refiner_on_cuda_matches_cpu():
    src, tgt, coarse, (q, t) = small_pair()
    refiner = small_refiner()
    randomise_heads(refiner)
    q3, t3 = q.expand(2, 4), t.expand(2, 3)
    poses, _ = refiner(src, tgt, coarse, q3, t3)
    dev = torch.device("cuda")
    poses_c, emb_c = refiner.to(dev)([lv.to(dev) for lv in src], [lv.to(dev) for lv in tgt], coarse.to(dev),
                                     q3.to(dev), t3.to(dev))
    assert emb_c[0].device.type == "cuda"
    for (qa, ta), (qb, tb) in zip(poses, poses_c):
        torch.testing.assert_close(qb.cpu(), qa, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(tb.cpu(), ta, rtol=1e-4, atol=1e-5)


def test_pyramid_level_to_dtype():
    src, _, _, _ = small_pair()
    d = src[0].to(dtype=torch.float64)
    assert d.xyz.dtype == d.feat.dtype == d.row_elevation.dtype == torch.float64 and d.mask.dtype == torch.bool
    torch.testing.assert_close(d.xyz.float(), src[0].xyz)


def test_refiner_defaults_follow_table_2():
    r = PWCPoseRefiner((16, 32, 64, 64))
    assert [c.kernel_target for c in r.cost] == [(11, 41), (7, 25), (5, 15)]
    assert [c.k_target for c in r.cost] == [10, 6, 6]
    assert [(c.kernel_source, c.k_source, c.max_dist_source) for c in r.cost] == [
        ((3, 5), 4, 1.0), ((3, 5), 4, 2.0), ((3, 5), 4, 4.5)]
    assert [(u.kernel, u.k, u.max_dist) for u in r.upconv] == [((7, 15), 8, 3.0), ((7, 15), 8, 6.0),
                                                                ((7, 15), 8, 9.0)]
    assert [lin.out_features for lin in r.cost[0].mlp1 if isinstance(lin, nn.Linear)] == [128, 64, 64]
    assert [lin.out_features for lin in r.cost[0].attn_a if isinstance(lin, nn.Linear)] == [128, 64]


def test_refiner_bad_input():
    src, tgt, coarse, (q, t) = small_pair()
    refiner = small_refiner()
    q3, t3 = q.expand(2, 4), t.expand(2, 3)
    with pytest.raises(ValueError, match="source must be a sequence of 3"):
        refiner(src[:2], tgt, coarse, q3, t3)
    with pytest.raises(ValueError, match=r"target\[1\].feat must have 8 channels"):
        refiner(src, [tgt[0], tgt[2], tgt[2]], coarse, q3, t3)
    with pytest.raises(ValueError, match=r"q3 must have shape \(2, 4\)"):
        refiner(src, tgt, coarse, q3[:, :3], t3)
    with pytest.raises(TypeError, match="coarse must be a PyramidLevel"):
        refiner(src, tgt, coarse.xyz, q3, t3)
    with pytest.raises(ValueError, match="coarse_logits"):
        refiner(src, tgt, coarse, q3, t3, coarse_logits=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="channels must be 4 positive ints"):
        PWCPoseRefiner((16, 32, 64))
    with pytest.raises(ValueError, match="head_mlp must end with embedding_mlp"):
        PWCPoseRefiner((16, 32, 64, 64), head_mlp=(128, 32))
    with pytest.raises(ValueError, match="k_target must be one value or a sequence of 3"):
        PWCPoseRefiner((16, 32, 64, 64), k_target=(6, 6))
    with pytest.raises(ValueError, match=r"windows_target\[1\] must hold odd positive sizes"):
        PWCPoseRefiner((16, 32, 64, 64), windows_target=((11, 41), (8, 25), (5, 15)))
    with pytest.raises(ValueError, match="mlp2 must end with mlp1"):
        AttentiveCostVolume(8, mlp1=(16, 8), mlp2=(16, 4))
    # PyramidLevel checks
    x = torch.zeros(1, 4, 8, 3)
    with pytest.raises(ValueError, match=r"PyramidLevel.xyz must have shape \(B, h, w, 3\)"):
        PyramidLevel(torch.zeros(1, 4, 8), torch.zeros(1, 4, 8, 2), torch.ones(1, 4, 8, dtype=torch.bool))
    with pytest.raises(TypeError, match="PyramidLevel.mask must be torch.bool"):
        PyramidLevel(x, torch.zeros(1, 4, 8, 2), torch.ones(1, 4, 8))
    with pytest.raises(ValueError, match=r"PyramidLevel.feat must have shape \(1, 4, 8, C\)"):
        PyramidLevel(x, torch.zeros(1, 4, 7, 2), torch.ones(1, 4, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"PyramidLevel.row_elevation must have shape \(1, 4\)"):
        PyramidLevel(x, torch.zeros(1, 4, 8, 2), torch.ones(1, 4, 8, dtype=torch.bool), torch.zeros(1, 8))


# ------------------------------------------------------------------------- real KITTI pair
def kitti(frame: int) -> np.ndarray:
    path = DATA / "kitti_hdl64_6frames" / f"{frame:06d}.bin"
    if not path.exists():
        pytest.skip(f"real data not found: {path} (the shared data folder sits beside the project root)")
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


KITTI_STEPS = [(4, 8), (8, 16), (16, 32), (16, 64)]  # 64x1792 -> 16x224, 8x112, 4x56, 4x28


@pytest.mark.real_data
def test_refiner_forward_backward_on_kitti():
    torch.manual_seed(0)
    proj = lidarreg.RangeProjection("hdl64")
    img = proj([torch.from_numpy(kitti(0)), torch.from_numpy(kitti(1))])
    assert img.shape == (64, 1792)
    channels = (16, 32, 64, 64)
    enc = nn.ModuleList([nn.Linear(4, c) for c in channels])  # tiny learned features per level

    def level(b, lv, with_elev=True):
        sh, sw = KITTI_STEPS[lv]
        xyz = img.xyz[b:b + 1, ::sh, ::sw]
        mask = img.mask[b:b + 1, ::sh, ::sw]
        x = torch.cat([xyz / 20.0, img.features[b:b + 1, ::sh, ::sw]], -1)
        feat = enc[lv](x) * mask[..., None]
        return PyramidLevel(xyz, feat, mask, img.row_elevation[b:b + 1, ::sh] if with_elev else None)

    src = [level(0, lv) for lv in range(3)]
    tgt = [level(1, lv) for lv in range(3)]
    assert [lv.shape for lv in src] == [(16, 224), (8, 112), (4, 56)]
    coarse = level(0, 3)
    assert coarse.shape == (4, 28)
    init = PoseHead(64, 0)
    q3, t3, logits = init(coarse.feat, None, coarse.mask, return_logits=True)
    refiner = PWCPoseRefiner(channels)  # the defaults of Table 2 / the reference code
    poses, emb = refiner(src, tgt, coarse, q3, t3, coarse_logits=logits)
    for q, t in poses:
        assert torch.isfinite(q).all() and torch.isfinite(t).all()
        torch.testing.assert_close(q.norm(dim=-1), torch.ones(1), rtol=0, atol=1e-5)
    for lv in range(3):
        assert emb[lv].shape == (1, *src[lv].shape, 64) and torch.isfinite(emb[lv]).all()
        assert float(emb[lv].detach()[src[lv].mask].abs().sum()) > 0
    # a pose loss at every level (the form of Eq. 18-20, ground truth: frames 0 -> 1 are ~0.9 m apart)
    q_gt = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    t_gt = torch.tensor([[0.9, 0.0, 0.0]])
    alpha = (1.6, 0.8, 0.4, 0.2)
    loss = sum(a * ((t - t_gt).abs().sum() + (q - q_gt).norm()) for a, (q, t) in zip(alpha, poses))
    loss.backward()
    modules = {"refiner": refiner, "init": init, "enc": enc}
    for mname, mod in modules.items():
        for name, p in mod.named_parameters():
            assert p.grad is not None, f"{mname}.{name} got no gradient"
            assert torch.isfinite(p.grad).all(), f"{mname}.{name} has a non-finite gradient"
    # every learned block of every level receives a signal
    for lv in range(3):
        for part in (refiner.cost[lv], refiner.upconv[lv], refiner.mask_upconv[lv], refiner.embed[lv],
                     refiner.head[lv]):
            assert sum(float(p.grad.abs().sum()) for p in part.parameters()) > 0


@pytest.mark.filterwarnings("ignore:RangeProjection")
def test_stop_level_computes_the_coarser_levels_alike():
    import recipes

    torch.manual_seed(0)
    full = recipes.create_model("regformer_pp_kitti", drop_path=0.0).eval()
    src = [torch.randn(3000, 3) * 10]
    tgt = [src[0] + torch.tensor([0.5, 0.0, 0.0])]
    with torch.no_grad():
        ref = full(src, tgt)
        for level in (1, 2, 3):
            short = recipes.RegFormer(full.config.override(output_level=level)).eval()
            short.load_state_dict(full.state_dict())
            out = short(src, tgt)
            assert torch.allclose(out.transform, ref.transforms[level], atol=1e-6)
            for lv in range(level):  # not computed: they repeat the output level
                assert torch.equal(out.transforms[lv], out.transforms[level])
