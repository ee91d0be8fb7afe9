"""Tests for lidarreg.layers.swin: WindowAttention, PointSwinBlock, PointSwinStage, PatchMerging."""

from __future__ import annotations

import itertools

import pytest
import torch
from timm.layers import DropPath

from lidarreg.layers.swin import (
    PatchMerging,
    PointSwinBlock,
    PointSwinStage,
    WindowAttention,
    effective_shift,
    relative_position_index,
)

DT = torch.float64


def make_block(dim=8, heads=2, ws=4, shift=False, cross=False, dtype=DT, **kw) -> PointSwinBlock:
    torch.manual_seed(1)
    blk = PointSwinBlock(dim, heads, ws, shift=shift, cross=cross, **kw).to(dtype).eval()
    with torch.no_grad():  # non-trivial norms and bias so that the test sees them
        for p in blk.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return blk


def random_inputs(B=2, H=8, W=16, C=8, p=0.6, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, H, W, C, dtype=DT, generator=g)
    mask = torch.rand(B, H, W, generator=g) < p
    mask[0, :4, :4] = False  # a fully empty window
    if B > 1 and H >= 8 and W >= 12:
        mask[1, 4:8, 8:12] = False
    return x, mask


# --------------------------------------------------------------------------- #
# the naive reference: explicit loops over windows
# --------------------------------------------------------------------------- #
def naive_block(blk: PointSwinBlock, x, mask, context=None, context_mask=None, shift=(0, 0), wrap=True):
    """Pre-norm window attention block with python loops over windows and queries.

    Shift by torch.roll; a query may attend to a key of its rolled window that did not
    come from the opposite image edge along the rows (nor the columns if not wrap); the
    softmax runs over the allowed *valid* keys, with the relative position bias looked up
    by hand in the table. A query with no allowed valid key: cross attention -> zero
    update; self attention -> uniform over the allowed keys (the query is invalid then).
    """
    B, H, W, C = x.shape
    wh, ww = blk.window_size
    nh = blk.num_heads
    d = C // nh
    attn = blk.attn
    x = x * mask[..., None]
    xn = blk.norm1(x)
    if context is None:
        kvn, kmask = xn, mask
    else:
        context = context * context_mask[..., None]
        kvn = (blk.norm_context or blk.norm1)(context)
        kmask = context_mask
    q = attn.q(xn).reshape(B, H, W, nh, d)
    kv = attn.kv(kvn).reshape(B, H, W, 2, nh, d)
    k, v = kv[..., 0, :, :], kv[..., 1, :, :]
    sh, sw = shift
    rows = torch.arange(H)[:, None].expand(H, W)
    cols = torch.arange(W)[None, :].expand(H, W)
    roll = lambda t: torch.roll(t, shifts=(-sh, -sw), dims=(-2, -1) if t.ndim == 2 else (1, 2))  # noqa: E731
    q, k, v, kmask_r = roll(q), roll(k), roll(v), roll(kmask)
    rows_r, cols_r = roll(rows), roll(cols)
    table = attn.relative_position_bias_table
    out = torch.zeros(B, H, W, nh, d, dtype=x.dtype)
    has_key = torch.ones(B, H, W, 1, dtype=x.dtype)
    for b in range(B):
        for wi in range(H // wh):
            for wj in range(W // ww):
                cells = [(wi * wh + r, wj * ww + c) for r in range(wh) for c in range(ww)]
                for (y, xq) in cells:
                    allowed = []
                    for (y2, x2) in cells:
                        same = rows_r[y, xq] - rows_r[y2, x2] == y - y2
                        if not wrap:
                            same = same and (cols_r[y, xq] - cols_r[y2, x2] == xq - x2)
                        if same:
                            allowed.append((y2, x2))
                    valid = [(y2, x2) for (y2, x2) in allowed if kmask_r[b, y2, x2]]
                    if not valid:
                        if context is not None:
                            has_key[b, y, xq] = 0  # zero update
                            continue
                        valid = allowed
                    for h in range(nh):
                        logits = []
                        for (y2, x2) in valid:
                            dy, dx = y % wh - y2 % wh, xq % ww - x2 % ww
                            bias = table[(dy + wh - 1) * (2 * ww - 1) + (dx + ww - 1), h]
                            logits.append((q[b, y, xq, h] * k[b, y2, x2, h]).sum() / d**0.5 + bias)
                        wgt = torch.softmax(torch.stack(logits), dim=0)
                        out[b, y, xq, h] = sum(wgt[i] * v[b, y2, x2, h] for i, (y2, x2) in enumerate(valid))
    upd = attn.proj(out.reshape(B, H, W, C)) * has_key
    x = x + torch.roll(upd, shifts=(sh, sw), dims=(1, 2))
    x = x + blk.mlp(blk.norm2(x))
    return x * mask[..., None]


# --------------------------------------------------------------------------- #
# brute force
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shift,cross", list(itertools.product([False, True], [False, True])))
def test_block_matches_naive(shift, cross, dtype):
    blk = make_block(shift=shift, cross=cross, dtype=dtype)
    x, mask = random_inputs()
    ctx, cmask = random_inputs(seed=5, p=0.4)
    cmask[0, 4:, :4] = False  # an empty key window under a non-empty query window
    x, ctx = x.to(dtype), ctx.to(dtype)
    args = (x, mask, ctx, cmask) if cross else (x, mask)
    with torch.no_grad():
        got = blk(*args)
        want = naive_block(blk, *args, shift=(2, 2) if shift else (0, 0))
    tol = 1e-10 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(got, want, atol=tol, rtol=tol)
    assert (got[~mask] == 0).all()


def test_block_matches_naive_no_column_wrap_rect_window():
    blk = make_block(ws=(2, 4), shift=True, wrap_columns=False)
    x, mask = random_inputs()
    with torch.no_grad():
        torch.testing.assert_close(blk(x, mask), naive_block(blk, x, mask, shift=(1, 2), wrap=False), atol=1e-10, rtol=0)


def test_single_window_row_still_shifts_along_columns():
    """4 x 56 with window 4: the shifted block rolls by (0, 2), so windows straddle the old borders."""
    assert effective_shift(4, 4, 56) == (0, 2)
    assert effective_shift(4, 8, 56) == (2, 2)
    assert effective_shift((4, 4), 4, 4) == (0, 0)
    blk = make_block(shift=True)
    assert blk.shift_size(4, 56) == (0, 2)
    x, mask = random_inputs(B=1, H=4, W=56)
    with torch.no_grad():
        got = blk(x, mask)
        torch.testing.assert_close(got, naive_block(blk, x, mask, shift=(0, 2)), atol=1e-10, rtol=0)
        # column 3 and column 4 are in different regular windows but one shifted window
        mask[0, :, 3:5] = True
        x2 = x.clone()
        x2[0, :, 4] += torch.randn(4, 8, dtype=DT)  # not a constant: LayerNorm removes those
        reg = make_block(shift=False)
        assert torch.equal(reg(x, mask)[0, :, 3], reg(x2, mask)[0, :, 3])
        assert not torch.allclose(blk(x, mask)[0, :, 3], blk(x2, mask)[0, :, 3])
        # the azimuth seam: columns 55 and 0 share a shifted window
        mask[0, :, 0] = mask[0, :, 55] = True
        x3 = x.clone()
        x3[0, :, 0] += torch.randn(4, 8, dtype=DT)
        assert not torch.allclose(blk(x, mask)[0, :, 55], blk(x3, mask)[0, :, 55])


def test_use_mask_false_is_plain_window_attention():
    blk = make_block(shift=True, use_mask=False)
    x, mask = random_inputs()
    ones = torch.ones_like(mask)
    with torch.no_grad():
        got = blk(x, mask)
        torch.testing.assert_close(got, naive_block(blk, x, ones, shift=(2, 2)), atol=1e-10, rtol=0)
        assert (got[~mask] != 0).any()  # not zeroed
        x2 = x.clone()
        x2[~mask] = torch.randn_like(x2[~mask])
        assert not torch.allclose(blk(x2, mask)[mask], got[mask])  # invalid pixels take part


# --------------------------------------------------------------------------- #
# masks: invalid pixels never matter
# --------------------------------------------------------------------------- #
def scramble(x, mask, seed=7):
    g = torch.Generator().manual_seed(seed)
    y = x.clone()
    y[~mask] = 100 * torch.randn(y[~mask].shape, dtype=y.dtype, generator=g)
    return y


@pytest.mark.parametrize("shift,cross", list(itertools.product([False, True], [False, True])))
def test_block_ignores_invalid_pixels(shift, cross):
    blk = make_block(shift=shift, cross=cross)
    x, mask = random_inputs()
    ctx, cmask = random_inputs(seed=3, p=0.5)
    with torch.no_grad():
        if cross:
            a = blk(x, mask, ctx, cmask)
            b = blk(scramble(x, mask), mask, scramble(ctx, cmask, seed=9), cmask)
        else:
            a, b = blk(x, mask), blk(scramble(x, mask), mask)
    assert torch.equal(a, b)
    assert (a[~mask] == 0).all()


def test_stage_and_merging_ignore_invalid_pixels():
    torch.manual_seed(0)
    stage = PointSwinStage(8, depth=2, num_heads=2).to(DT).eval()
    merge = PatchMerging(8).to(DT)
    stage2 = PointSwinStage(16, depth=2, num_heads=4).to(DT).eval()
    x, mask = random_inputs(H=16, W=32)
    xyz = torch.randn(*mask.shape, 3, dtype=DT)

    def run(x, xyz):
        y = stage(x, mask)
        y, m2, p2 = merge(y, mask, xyz)
        return stage2(y, m2), m2, p2

    with torch.no_grad():
        a, m2, p2 = run(x, xyz)
        b, _, q2 = run(scramble(x, mask), scramble(xyz, mask))
    assert torch.equal(a, b) and torch.equal(p2, q2)
    assert (a[~m2] == 0).all() and torch.isfinite(a).all()


def test_empty_windows_and_empty_image_are_finite():
    for shift, cross in itertools.product([False, True], [False, True]):
        blk = make_block(shift=shift, cross=cross)
        x, _ = random_inputs()
        empty = torch.zeros(x.shape[:3], dtype=torch.bool)
        some = empty.clone()
        some[:, 0, 0] = True
        with torch.no_grad():
            for m, cm in [(empty, empty), (some, empty), (empty, some)]:
                y = blk(x, m, x, cm) if cross else blk(x, m)
                assert torch.isfinite(y).all()
                assert (y[~m] == 0).all()
            if cross:  # a valid query with no valid key anywhere: only the MLP update
                y = blk(x, some, x, empty)
                x0 = x * some[..., None]
                torch.testing.assert_close(y[some], (x0 + blk.mlp(blk.norm2(x0)))[some])
    # gradients through an all-empty frame stay finite
    blk = make_block(shift=True, cross=True)
    x = torch.randn(1, 4, 8, 8, dtype=DT, requires_grad=True)
    m = torch.zeros(1, 4, 8, dtype=torch.bool)
    m[0, 1, 1] = True
    blk(x, m, x, torch.zeros_like(m)).sum().backward()
    assert torch.isfinite(x.grad).all()


# --------------------------------------------------------------------------- #
# padding
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("shift,cross", list(itertools.product([False, True], [False, True])))
def test_padding_equals_explicitly_padded_image(shift, cross):
    blk = make_block(shift=shift, cross=cross)
    x, mask = random_inputs(H=6, W=14)
    ctx, cmask = random_inputs(H=6, W=14, seed=4)
    pad = lambda t, v=0: torch.nn.functional.pad(t, (0, 0, 0, 2, 0, 2) if t.ndim == 4 else (0, 2, 0, 2), value=v)  # noqa: E731
    with torch.no_grad():
        if cross:
            got = blk(x, mask, ctx, cmask)
            want = blk(pad(x), pad(mask, False), pad(ctx), pad(cmask, False))
        else:
            got, want = blk(x, mask), blk(pad(x), pad(mask, False))
    assert got.shape == x.shape
    torch.testing.assert_close(got, want[:, :6, :14], atol=1e-12, rtol=0)
    # and the padded image agrees with the naive reference
    if not cross:
        with torch.no_grad():
            ref = naive_block(blk, pad(x), pad(mask, False), shift=(2, 2) if shift else (0, 0))
        torch.testing.assert_close(got, ref[:, :6, :14], atol=1e-10, rtol=0)


def test_single_row_padded_to_window():
    """3 x 10 with window 4 pads to 4 x 12: one window row, so the shift is (0, 2)."""
    blk = make_block(shift=True)
    assert blk.shift_size(3, 10) == (0, 2)
    x, mask = random_inputs(B=1, H=3, W=10)
    with torch.no_grad():
        y = blk(x, mask)
    assert torch.isfinite(y).all() and (y[~mask] == 0).all()


# --------------------------------------------------------------------------- #
# pieces
# --------------------------------------------------------------------------- #
def test_relative_position_bias_table_and_index():
    attn = WindowAttention(8, 2, (2, 3))
    assert attn.relative_position_bias_table.shape == ((2 * 2 - 1) * (2 * 3 - 1), 2)
    idx = relative_position_index((2, 3))
    # token 0 = (0, 0), token 5 = (1, 2): (dy, dx) = (-1, -2) -> (0) * 5 + 0; reverse -> (2) * 5 + 4
    assert idx[0, 5] == 0 and idx[5, 0] == 2 * 5 + 4 and idx[3, 3] == 1 * 5 + 2
    assert idx.unique().numel() == 15  # every offset used
    bias = attn.relative_position_bias()
    assert torch.equal(bias[1, 0, 5], attn.relative_position_bias_table[0, 1])
    # trunc-normal init, std 0.02 (Swin)
    torch.manual_seed(0)
    t = WindowAttention(64, 64, 8).relative_position_bias_table
    assert 0.017 < t.std() < 0.023 and t.abs().max() < 2.0


def test_drop_path_is_timm_and_per_sample():
    blk = PointSwinBlock(8, 2, drop_path=0.5)
    assert isinstance(blk.drop_path, DropPath)
    x = torch.randn(1, 4, 8, 8).expand(64, 4, 8, 8).contiguous()
    mask = torch.ones(64, 4, 8, dtype=torch.bool)
    blk.eval()
    with torch.no_grad():
        ref = blk(x, mask)
        assert torch.equal(ref[0], ref[63])
        # eval: identity drop path -> same as a block without drop path
        nodp = PointSwinBlock(8, 2, drop_path=0.0)
        nodp.load_state_dict(blk.state_dict())
        torch.testing.assert_close(nodp.eval()(x, mask), ref)
        blk.train()
        torch.manual_seed(0)
        y = blk(x, mask)
    distinct = {tuple(v.flatten().round(decimals=5).tolist()) for v in y}
    assert 2 <= len(distinct) <= 4  # per sample: each residual branch kept or dropped
    assert any(torch.allclose(v, x[0]) for v in y)  # some sample dropped both branches


def test_stage_alternates_shift_and_drop_path():
    st = PointSwinStage(16, depth=4, num_heads=2, drop_path=[0.0, 0.1, 0.2, 0.3])
    assert [b.shift for b in st.blocks] == [False, True, False, True]
    assert isinstance(st.blocks[0].drop_path, torch.nn.Identity)
    assert [b.drop_path.drop_prob for b in st.blocks[1:]] == [0.1, 0.2, 0.3]
    assert all(b.drop_path.drop_prob == 0.1 for b in PointSwinStage(16, 2, 2).blocks)  # Table 1 default
    with pytest.raises(ValueError, match="drop_path"):
        PointSwinStage(16, depth=2, num_heads=2, drop_path=[0.1])
    # the stage is its blocks in sequence
    x, mask = random_inputs(C=16)
    st = st.to(DT).eval()
    with torch.no_grad():
        y = x
        for b in st.blocks:
            y = b(y, mask)
        torch.testing.assert_close(st(x, mask), y)


def test_patch_merging_by_hand():
    pm = PatchMerging(2, out_dim=8, norm_layer=torch.nn.Identity).to(DT)
    with torch.no_grad():
        pm.reduction.weight.copy_(torch.eye(8, dtype=DT))
    x = torch.arange(1, 1 + 2 * 4 * 4 * 2, dtype=DT).reshape(2, 4, 4, 2)
    mask = torch.zeros(2, 4, 4, dtype=torch.bool)
    mask[0, 0, 1] = mask[0, 1, 0] = True  # block (0, 0): pixels 1 and 2 (row-major) valid
    mask[0, 3, 3] = True  # block (1, 1): pixel 3
    xyz = torch.randn(2, 4, 4, 3, dtype=DT)
    y, m, p = pm(x, mask, xyz)
    assert m.tolist() == [[[True, False], [False, True]], [[False, False], [False, False]]]
    # concatenation row-major inside the block; invalid pixels contribute zeros
    torch.testing.assert_close(y[0, 0, 0], torch.cat([torch.zeros(2), x[0, 0, 1], x[0, 1, 0], torch.zeros(2)]).to(DT))
    torch.testing.assert_close(y[0, 1, 1], torch.cat([torch.zeros(6, dtype=DT), x[0, 3, 3]]))
    assert (y[~m] == 0).all()
    # xyz: first valid pixel in row-major order, zero where none
    assert torch.equal(p[0, 0, 0], xyz[0, 0, 1]) and torch.equal(p[0, 1, 1], xyz[0, 3, 3])
    assert (p[~m] == 0).all()


def test_patch_merging_strides_and_padding():
    pm = PatchMerging(4, stride=(1, 2)).to(DT)
    assert pm.out_dim == 8 and pm.reduction.in_features == 8
    x, mask = random_inputs(B=1, H=4, W=56, C=4)
    y, m, _ = pm(x, mask)
    assert y.shape == (1, 4, 28, 8)
    assert torch.equal(m, mask[:, :, 0::2] | mask[:, :, 1::2])
    # odd sizes: padded with invalid pixels
    pm2 = PatchMerging(4).to(DT)
    x, mask = random_inputs(B=1, H=5, W=7, C=4)
    y, m, p = pm2(x, mask, torch.randn(1, 5, 7, 3, dtype=DT))
    xp = torch.nn.functional.pad(x, (0, 0, 0, 1, 0, 1))
    mp = torch.nn.functional.pad(mask, (0, 1, 0, 1), value=False)
    y2, m2, _ = pm2(xp, mp)
    assert y.shape == (1, 3, 4, 8) and torch.equal(m, m2)
    torch.testing.assert_close(y, y2)


def test_bad_inputs():
    blk = PointSwinBlock(8, 2)
    x = torch.randn(1, 4, 8, 8)
    m = torch.ones(1, 4, 8, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"x must have shape \(B, H, W, 8\)"):
        blk(torch.randn(1, 4, 8, 7), m)
    with pytest.raises(ValueError, match="mask"):
        blk(x, torch.ones(1, 4, 9, dtype=torch.bool))
    with pytest.raises(TypeError, match="mask"):
        blk(x, m.float())
    with pytest.raises(ValueError, match="context"):
        blk(x, m, torch.randn(1, 4, 4, 8), m)
    with pytest.raises(ValueError, match="context_mask"):
        blk(x, m, x)
    with pytest.raises(ValueError, match="num_heads"):
        PointSwinBlock(8, 3)
    with pytest.raises(TypeError, match="x must be a torch.Tensor"):
        blk([1, 2], m)


# --------------------------------------------------------------------------- #
# real data
# --------------------------------------------------------------------------- #
@pytest.mark.real_data
def test_stages_on_real_scan():
    from tests.conftest import kitti_scan

    import lidarreg
    from lidarreg.layers.embedding import KernelPatchEmbedding

    img = lidarreg.RangeProjection("hdl64")(kitti_scan(0))
    torch.manual_seed(0)
    emb = KernelPatchEmbedding()
    net = torch.nn.ModuleList(
        [PointSwinStage(16, 2, 2), PatchMerging(16), PointSwinStage(32, 2, 4), PatchMerging(32), PointSwinStage(64, 6, 8)]
    ).eval()  # eval: no stochastic depth, so every parameter must get a gradient
    with torch.no_grad():
        f, xyz, m = emb(img.xyz, img.mask)
    f.requires_grad_(True)
    x = net[0](f, m)
    x, m1, p1 = net[1](x, m, xyz)
    x = net[2](x, m1)
    x, m2, p2 = net[3](x, m1, p1)
    x = net[4](x, m2)
    assert x.shape == (1, 4, 56, 64) and m2.shape == (1, 4, 56)
    assert torch.isfinite(x).all() and (x[~m2] == 0).all() and x[m2].abs().sum() > 0
    assert (p2[m2] != 0).any(dim=-1).all()  # merged xyz are real points
    (x * torch.randn_like(x)).sum().backward()
    for name, prm in net.named_parameters():
        assert prm.grad is not None and prm.grad.abs().sum() > 0, name
    assert torch.isfinite(f.grad).all() and (f.grad[~m] == 0).all()
