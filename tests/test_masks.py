"""Tests for lidarreg.layers.masks: projection mask, window partition and window attention masks."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from einops import rearrange
from hypothesis import given, settings
from hypothesis import strategies as st

from lidarreg.layers.masks import (
    ProjectionMask,
    downsample_mask,
    mask_from_xyz,
    window_partition,
    window_reverse,
)

DT = torch.float64


# --------------------------------------------------------------------------- #
# naive references
# --------------------------------------------------------------------------- #
def naive_partition(x: torch.Tensor, ws: tuple[int, int]) -> torch.Tensor:
    B, H, W, C = x.shape
    wh, ww = ws
    out = []
    for b in range(B):
        for i in range(H // wh):
            for j in range(W // ww):
                tokens = [x[b, i * wh + r, j * ww + c] for r in range(wh) for c in range(ww)]
                out.append(torch.stack(tokens))
    return torch.stack(out)


def naive_allowed(y, x, y2, x2, H, W, ws, shift, wrap):
    """May query pixel (y, x) attend to key pixel (y2, x2)? (original image coordinates,
    region rule only, no validity). Derived geometrically from torch.roll, not from Swin's slices."""
    wh, ww = ws
    sh, sw = shift
    ry, rx = (y - sh) % H, (x - sw) % W  # positions after torch.roll(shifts=-shift)
    ry2, rx2 = (y2 - sh) % H, (x2 - sw) % W
    if (ry // wh, rx // ww) != (ry2 // wh, rx2 // ww):
        return False  # different windows
    if ry - ry2 != y - y2:
        return False  # rows never wrap: the two came from opposite image edges
    if not wrap and rx - rx2 != x - x2:
        return False
    return True


def naive_attention(q, k, v, key_valid, ws, shift, wrap):
    """Explicit-loop window attention. q, k, v: (B, H, W, heads, d); key_valid: (B, H, W).
    Each query attends to the valid keys it may attend to; if there are none, uniformly-masked
    over all region-allowed keys. Returns (out (B,H,W,heads,d), has_valid_key (B,H,W) bool)."""
    B, H, W, nh, d = q.shape
    out = torch.zeros_like(q)
    has_valid = torch.zeros(B, H, W, dtype=torch.bool)
    for b in range(B):
        for y in range(H):
            for x in range(W):
                cand = [
                    (y2, x2)
                    for y2 in range(H)
                    for x2 in range(W)
                    if naive_allowed(y, x, y2, x2, H, W, ws, shift, wrap)
                ]
                valid = [c for c in cand if bool(key_valid[b, c[0], c[1]])]
                has_valid[b, y, x] = len(valid) > 0
                use = valid if valid else cand
                K = torch.stack([k[b, yy, xx] for yy, xx in use])  # (n, heads, d)
                V = torch.stack([v[b, yy, xx] for yy, xx in use])
                scores = torch.einsum("hd,nhd->hn", q[b, y, x], K) / math.sqrt(d)
                w = torch.softmax(scores, dim=-1)
                out[b, y, x] = torch.einsum("hn,nhd->hd", w, V)
    return out, has_valid


def sdpa_windowed(pm, q, k, v, q_valid, k_valid=None, shift=False):
    """Window attention with F.scaled_dot_product_attention and ProjectionMask masks.
    q, k, v: (B, H, W, heads, d) in the original frame. Returns (B, H, W, heads, d)."""
    B, H, W, nh, d = q.shape

    def part(t):
        t = t.flatten(3)
        if shift:
            t = pm.cyclic_shift(t)
        return rearrange(window_partition(t, pm.window_size), "n t (h d) -> n h t d", h=nh)

    attn_mask = pm.window_mask(q_valid, shift=shift, key_mask=k_valid, dtype=q.dtype)
    out = F.scaled_dot_product_attention(part(q), part(k), part(v), attn_mask=attn_mask)
    out = window_reverse(rearrange(out, "n h t d -> n t (h d)"), pm.window_size, H, W)
    if shift:
        out = pm.cyclic_shift(out, inverse=True)
    return out.reshape(B, H, W, nh, d)


def swin_region_mask(H, W, ws, shift, wrap_columns):
    """Original Swin construction (img_mask with slices); returns (nW, N, N) bool allowed."""
    wh, ww = ws
    sh, sw = shift
    img_mask = torch.zeros(1, H, W, 1)
    h_slices = (slice(0, -wh), slice(-wh, -sh), slice(-sh, None))
    w_slices = (slice(None),) if wrap_columns else (slice(0, -ww), slice(-ww, -sw), slice(-sw, None))
    cnt = 0
    for hs in h_slices:
        for wsl in w_slices:
            img_mask[:, hs, wsl, :] = cnt
            cnt += 1
    mask_windows = window_partition(img_mask, ws).squeeze(-1)  # (nW, N)
    attn_mask = mask_windows.unsqueeze(1) - mask_windows.unsqueeze(2)
    return attn_mask == 0


def random_qkv(B, H, W, nh=2, d=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(B, H, W, nh, d, generator=g, dtype=DT) for _ in range(3)]


def random_mask(B, H, W, p, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, H, W, generator=g) < p


def token_of(y, x, H, W, ws, shift):
    """(window index, token index) of original pixel (y, x) in the rolled, partitioned image (b=0)."""
    wh, ww = ws
    ry, rx = (y - shift[0]) % H, (x - shift[1]) % W
    return (ry // wh) * (W // ww) + rx // ww, (ry % wh) * ww + rx % ww


# --------------------------------------------------------------------------- #
# window partition / reverse
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("ws", [4, (2, 4), (4, 2), (1, 8), (8, 8)])
def test_partition_matches_loop_and_round_trips(ws):
    x = torch.randn(2, 8, 16, 5)
    ws2 = ws if isinstance(ws, tuple) else (ws, ws)
    win = window_partition(x, ws)
    assert win.shape == (2 * (8 // ws2[0]) * (16 // ws2[1]), ws2[0] * ws2[1], 5)
    assert torch.equal(win, naive_partition(x, ws2))
    assert torch.equal(window_reverse(win, ws, 8, 16), x)


def test_partition_bool_and_errors():
    m = torch.rand(1, 4, 8) > 0.5
    assert torch.equal(window_reverse(window_partition(m[..., None], 4), 4, 4, 8)[..., 0], m)
    with pytest.raises(ValueError, match=r"\(B, H, W, C\)"):
        window_partition(torch.zeros(4, 8, 3), 4)
    with pytest.raises(ValueError, match=r"not divisible by window_size \(4, 4\)"):
        window_partition(torch.zeros(1, 6, 8, 3), 4)
    with pytest.raises(ValueError, match=r"\(B \* nW, wh \* ww, C\)"):
        window_reverse(torch.zeros(3, 16, 2), 4, 8, 8)  # 3 windows, 4 per image
    with pytest.raises(ValueError, match="not divisible"):
        window_reverse(torch.zeros(4, 16, 2), 4, 8, 6)
    with pytest.raises(ValueError, match="window_size"):
        window_partition(torch.zeros(1, 4, 4, 1), 0)
    with pytest.raises(TypeError, match="window_size"):
        window_partition(torch.zeros(1, 4, 4, 1), (2, 2, 2))


# --------------------------------------------------------------------------- #
# mask_from_xyz, additive mask, downsampling
# --------------------------------------------------------------------------- #
def test_mask_from_xyz():
    xyz = torch.zeros(1, 2, 3, 3)
    xyz[0, 0, 0] = torch.tensor([1.0, 2.0, 3.0])
    xyz[0, 0, 1] = torch.tensor([0.0, 0.0, -1e-6])  # one non-zero coordinate -> valid
    xyz[0, 0, 2] = torch.tensor([float("nan"), 1.0, 1.0])  # NaN -> invalid
    xyz[0, 1, 0] = torch.tensor([float("nan"), 0.0, 0.0])
    xyz[0, 1, 1] = torch.tensor([-0.0, 0.0, 0.0])  # negative zero is still empty
    xyz[0, 1, 2] = torch.tensor([-5.0, 0.0, 0.0])
    expected = torch.tensor([[[True, True, False], [False, False, True]]])
    m = mask_from_xyz(xyz)
    assert m.dtype == torch.bool
    assert torch.equal(m, expected)
    with pytest.raises(ValueError, match=r"xyz must have shape \(B, H, W, 3\)"):
        mask_from_xyz(torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        mask_from_xyz(torch.zeros(1, 2, 3, 4))
    with pytest.raises(TypeError, match="floating"):
        mask_from_xyz(torch.zeros(1, 2, 3, 3, dtype=torch.int64))


def test_additive_is_eq3():
    xyz = torch.randn(2, 4, 8, 3)
    xyz[torch.rand(2, 4, 8) < 0.4] = 0.0
    m = mask_from_xyz(xyz)
    add = ProjectionMask.additive(m)
    assert add.shape == (2, 1, 4, 8) and add.dtype == torch.float32
    empty = (xyz == 0).all(-1)
    assert torch.all(add[:, 0][empty] == float("-inf"))
    assert torch.all(add[:, 0][~empty] == 0)
    assert ProjectionMask.additive(m, dtype=torch.bfloat16).dtype == torch.bfloat16


def test_mask_validation_messages():
    pm = ProjectionMask(4)
    with pytest.raises(TypeError, match=r"mask must be a torch.bool .*\(B, H, W\)"):
        pm.window_mask(torch.ones(1, 4, 4))
    with pytest.raises(ValueError, match=r"mask must have shape \(B, H, W\), got shape \(4, 4\)"):
        pm.window_mask(torch.ones(4, 4, dtype=torch.bool))
    with pytest.raises(TypeError, match="key_mask must be a torch.bool"):
        pm.window_mask(torch.ones(1, 4, 4, dtype=torch.bool), key_mask=torch.ones(1, 4, 4))
    with pytest.raises(ValueError, match="key_mask must have the same shape"):
        pm.window_mask(torch.ones(1, 4, 4, dtype=torch.bool), key_mask=torch.ones(1, 4, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"mask of shape \(1, 6, 8\).*window_size \(4, 4\)"):
        pm.window_mask(torch.ones(1, 6, 8, dtype=torch.bool))
    with pytest.raises(TypeError, match="mask must be a torch.bool"):
        pm.additive(torch.ones(1, 4, 4))
    with pytest.raises(TypeError, match="dtype"):
        pm.window_mask(torch.ones(1, 4, 4, dtype=torch.bool), dtype=torch.int32)
    with pytest.raises(ValueError, match="shift_size"):
        ProjectionMask(4, shift_size=4)
    with pytest.raises(TypeError, match="mask must be a torch.Tensor"):
        downsample_mask([[True]], 2)
    with pytest.raises(ValueError, match="mode"):
        downsample_mask(torch.ones(1, 4, 4, dtype=torch.bool), 2, mode="max")


def test_downsample_hand_cases():
    m = torch.tensor(
        [[[1, 0, 0, 0],
          [0, 0, 0, 0],
          [0, 0, 0, 1],
          [0, 0, 0, 0]]], dtype=torch.bool)  # fmt: skip
    assert torch.equal(downsample_mask(m, 2, "any"), torch.tensor([[[True, False], [False, True]]]))
    assert torch.equal(downsample_mask(m, 2, "stride"), torch.tensor([[[True, False], [False, False]]]))
    assert torch.equal(ProjectionMask.downsample(m, 2), downsample_mask(m, 2, "any"))

    m2 = torch.tensor([[[0, 1, 0, 0], [1, 0, 0, 1]]], dtype=torch.bool)
    assert torch.equal(downsample_mask(m2, (1, 2), "any"), torch.tensor([[[True, False], [True, True]]]))
    assert torch.equal(downsample_mask(m2, (1, 2), "stride"), torch.tensor([[[False, False], [True, False]]]))

    # partial border blocks (ceil): 3x3 -> 2x2
    m3 = torch.tensor([[[0, 0, 0], [0, 0, 0], [0, 1, 0]]], dtype=torch.bool)
    assert torch.equal(downsample_mask(m3, 2, "any"), torch.tensor([[[False, False], [True, False]]]))
    assert torch.equal(downsample_mask(m3, 2, "stride"), torch.tensor([[[False, False], [False, False]]]))


@pytest.mark.parametrize("stride", [2, (4, 8), (1, 3), (3, 2)])
def test_downsample_matches_pooling_and_slicing(stride):
    m = random_mask(2, 16, 30, 0.1, seed=3)
    s = stride if isinstance(stride, tuple) else (stride, stride)
    pooled = F.max_pool2d(m[:, None].float(), kernel_size=s, stride=s, ceil_mode=True)[:, 0] > 0
    assert torch.equal(downsample_mask(m, stride, "any"), pooled)
    assert torch.equal(downsample_mask(m, stride, "stride"), m[:, :: s[0], :: s[1]])


# --------------------------------------------------------------------------- #
# window masks vs naive reference
# --------------------------------------------------------------------------- #
CASES = [
    # (H, W, window, wrap)
    (8, 8, 4, True),
    (8, 8, 4, False),
    (8, 8, (2, 4), True),
    (8, 8, (4, 2), False),
    (4, 8, 4, True),  # single window row (as the 4 x 56 level)
    (6, 6, 2, False),
]


@pytest.mark.parametrize("H,W,ws,wrap", CASES)
@pytest.mark.parametrize("shift", [False, True])
@pytest.mark.parametrize("cross", [False, True])
def test_sdpa_with_masks_matches_naive(H, W, ws, wrap, shift, cross):
    pm = ProjectionMask(ws, wrap_columns=wrap)
    B = 2
    q, k, v = random_qkv(B, H, W, seed=H * W + int(shift) + 2 * int(cross))
    qv = random_mask(B, H, W, 0.5, seed=1)
    kv = random_mask(B, H, W, 0.35, seed=2) if cross else qv
    wh, ww = pm.window_size
    kv[0, :wh, :ww] = False  # one fully empty (regular) window
    if not cross:
        qv = kv
    out = sdpa_windowed(pm, q, k, v, qv, kv if cross else None, shift=shift)
    shift_t = pm.shift_size if shift else (0, 0)
    ref, _ = naive_attention(q, k, v, kv, pm.window_size, shift_t, wrap)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, ref)


@settings(max_examples=25, deadline=None)
@given(
    wh=st.sampled_from([1, 2, 4]),
    ww=st.sampled_from([2, 4]),
    nh=st.integers(1, 2),
    nw=st.integers(1, 2),
    p=st.floats(0.0, 1.0),
    shift=st.booleans(),
    wrap=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_property_matches_naive(wh, ww, nh, nw, p, shift, wrap, seed):
    H, W = wh * nh, ww * nw
    pm = ProjectionMask((wh, ww), wrap_columns=wrap)
    q, k, v = random_qkv(1, H, W, nh=1, d=2, seed=seed)
    kv = random_mask(1, H, W, p, seed=seed + 1)
    qv = random_mask(1, H, W, 0.5, seed=seed + 2)
    out = sdpa_windowed(pm, q, k, v, qv, kv, shift=shift)
    ref, _ = naive_attention(q, k, v, kv, pm.window_size, pm.shift_size if shift else (0, 0), wrap)
    torch.testing.assert_close(out, ref)


# --------------------------------------------------------------------------- #
# invariance: features of invalid pixels never reach valid outputs
# --------------------------------------------------------------------------- #
def _project(f, w, nh):
    return rearrange(f @ w, "b h w (n d) -> b h w n d", n=nh)


@pytest.mark.parametrize("shift", [False, True])
@pytest.mark.parametrize("wrap", [True, False])
@pytest.mark.parametrize("cross", [False, True])
def test_invalid_features_do_not_affect_valid_outputs(shift, wrap, cross):
    torch.manual_seed(0)
    B, H, W, C, nh = 2, 8, 16, 8, 2
    pm = ProjectionMask(4, wrap_columns=wrap)
    wq, wk, wv = (torch.randn(C, C, dtype=DT) for _ in range(3))
    fs = torch.randn(B, H, W, C, dtype=DT)
    ft = torch.randn(B, H, W, C, dtype=DT) if cross else fs
    ms = random_mask(B, H, W, 0.4, seed=5)
    mt = random_mask(B, H, W, 0.4, seed=6) if cross else ms
    ms[0, :4, :4] = False
    mt[1, 4:, 8:12] = False

    def run(fs, ft):
        return sdpa_windowed(
            pm, _project(fs, wq, nh), _project(ft, wk, nh), _project(ft, wv, nh),
            ms, mt if cross else None, shift=shift,
        )  # fmt: skip

    out = run(fs, ft)
    junk = lambda f, m: torch.where(m[..., None], f, 1e3 * torch.randn_like(f))  # noqa: E731
    fs2 = junk(fs, ms)
    ft2 = junk(ft, mt) if cross else fs2
    out2 = run(fs2, ft2)
    assert torch.isfinite(out2).all()
    if cross:
        # queries with no valid key they may attend to have meaningless output: exclude them
        _, has_valid = naive_attention(*random_qkv(B, H, W, 1, 1), mt, pm.window_size,
                                       pm.shift_size if shift else (0, 0), wrap)  # fmt: skip
        keep = ms & has_valid
        assert keep.sum() > 0.3 * ms.sum()
    else:
        keep = ms
    torch.testing.assert_close(out2[keep], out[keep], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- #
# empty windows and empty images
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("shift", [False, True])
@pytest.mark.parametrize("wrap", [True, False])
def test_empty_windows_and_empty_image_are_finite(shift, wrap):
    pm = ProjectionMask(4, wrap_columns=wrap)
    B, H, W = 2, 8, 8
    q, k, v = (t.float().requires_grad_() for t in random_qkv(B, H, W, seed=7))
    m = random_mask(B, H, W, 0.5, seed=8)
    m[0] = False  # all-empty image
    m[1, :4, 4:] = False  # an empty window
    out = sdpa_windowed(pm, q, k, v, m, shift=shift)
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert all(torch.isfinite(t.grad).all() for t in (q, k, v))
    # cross-attention against an all-empty key frame
    out_x = sdpa_windowed(pm, q, k, v, m, torch.zeros_like(m), shift=shift)
    assert torch.isfinite(out_x).all()
    # in an empty image the mask is the plain window / region mask (uniform attention)
    allowed = pm.window_mask(torch.zeros(1, H, W, dtype=torch.bool), shift=shift, dtype=torch.bool)
    no_proj = pm.window_mask(torch.ones(1, H, W, dtype=torch.bool), shift=shift, dtype=torch.bool)
    assert torch.equal(allowed, no_proj)


def test_empty_regular_window_attends_uniformly():
    pm = ProjectionMask(2)
    m = torch.zeros(1, 2, 4, dtype=torch.bool)
    m[0, 0, 3] = True  # window 1 has one valid pixel, window 0 none
    am = pm.window_mask(m)
    assert am.shape == (2, 1, 1, 4)
    assert torch.equal(am[0, 0, 0], torch.zeros(4))
    assert torch.equal(am[1, 0, 0], torch.tensor([float("-inf"), 0.0, float("-inf"), float("-inf")]))


# --------------------------------------------------------------------------- #
# shapes, Swin region masks, column wrap
# --------------------------------------------------------------------------- #
def test_mask_shapes_and_dtypes():
    m = random_mask(3, 8, 16, 0.5, seed=0)
    nW, N = 2 * 4, 16
    assert ProjectionMask(4).window_mask(m).shape == (3 * nW, 1, 1, N)
    assert ProjectionMask(4).window_mask(m, shift=True).shape == (3 * nW, 1, N, N)
    assert ProjectionMask(4, wrap_columns=False).window_mask(m, shift=True).shape == (3 * nW, 1, N, N)
    # window of one row: no row shift, and columns wrap -> keys only
    assert ProjectionMask((1, 4)).window_mask(m, shift=True).shape == (3 * 8 * 4, 1, 1, 4)
    assert ProjectionMask(4, shift_size=(0, 2)).window_mask(m, shift=True).shape == (3 * nW, 1, 1, N)
    assert ProjectionMask(4, shift_size=(0, 2), wrap_columns=False).window_mask(m, True).shape == (24, 1, N, N)
    am = ProjectionMask(4)(m, shift=True, dtype=torch.float16)
    assert am.dtype == torch.float16 and set(am.unique().tolist()) <= {0.0, float("-inf")}
    assert list(ProjectionMask().parameters()) == [] and list(ProjectionMask().buffers()) == []
    assert "wrap_columns=True" in repr(ProjectionMask())


@pytest.mark.parametrize("shift", [False, True])
def test_bool_and_float_masks_agree_in_sdpa(shift):
    pm = ProjectionMask(4)
    q, k, v = (rearrange(window_partition(t.flatten(3), 4), "n t (h d) -> n h t d", h=2)
               for t in random_qkv(1, 8, 8, seed=4))  # fmt: skip
    m = random_mask(1, 8, 8, 0.3, seed=4)
    a = F.scaled_dot_product_attention(q, k, v, attn_mask=pm.window_mask(m, shift, dtype=DT))
    b = F.scaled_dot_product_attention(q, k, v, attn_mask=pm.window_mask(m, shift, dtype=torch.bool))
    torch.testing.assert_close(a, b)
    assert torch.equal(pm.window_mask(m, shift, dtype=DT) == 0, pm.window_mask(m, shift, dtype=torch.bool))


@pytest.mark.parametrize("H,W,ws", [(8, 12, (4, 4)), (8, 8, (2, 4)), (4, 8, (4, 4)), (12, 8, (4, 2))])
@pytest.mark.parametrize("wrap", [False, True])
def test_shifted_region_mask_matches_swin(H, W, ws, wrap):
    pm = ProjectionMask(ws, wrap_columns=wrap)
    swin = swin_region_mask(H, W, ws, pm.shift_size, wrap_columns=wrap)  # (nW, N, N)
    full = torch.ones(2, H, W, dtype=torch.bool)
    am = pm.window_mask(full, shift=True, dtype=torch.bool)
    assert torch.equal(am[:, 0], swin.repeat(2, 1, 1))


def test_columns_wrap_rows_do_not():
    H, W, ws = 4, 8, (4, 4)
    full = torch.ones(1, H, W, dtype=torch.bool)
    wrap = ProjectionMask(ws).window_mask(full, shift=True, dtype=torch.bool)
    nowrap = ProjectionMask(ws, wrap_columns=False).window_mask(full, shift=True, dtype=torch.bool)
    shift = (2, 2)
    # column 0 and column W-1 (same row) share the last rolled window
    wq, tq = token_of(2, 0, H, W, ws, shift)
    wk, tk = token_of(2, W - 1, H, W, ws, shift)
    assert wq == wk
    assert wrap[wq, 0, tq, tk] and wrap[wq, 0, tk, tq]
    assert not nowrap[wq, 0, tq, tk]
    # row 0 and row H-1 (same column) share a rolled window but must not attend
    wq, tq = token_of(0, 3, H, W, ws, shift)
    wk, tk = token_of(H - 1, 3, H, W, ws, shift)
    assert wq == wk
    assert not wrap[wq, 0, tq, tk] and not nowrap[wq, 0, tq, tk]


# --------------------------------------------------------------------------- #
# keys are masked, queries are not
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("shift", [False, True])
def test_masks_keys_not_queries(shift):
    pm = ProjectionMask(4)
    B, H, W = 1, 8, 8
    m = random_mask(B, H, W, 0.5, seed=11)
    m[0, 0, 0] = False  # an invalid query
    m[0, 0, 1] = True
    q, k, _ = random_qkv(B, H, W, nh=2, d=4, seed=12)

    def part(t):
        t = pm.cyclic_shift(t.flatten(3)) if shift else t.flatten(3)
        return rearrange(window_partition(t, 4), "n t (h d) -> n h t d", h=2)

    logits = part(q) @ part(k).transpose(-1, -2) / 2.0
    weights = torch.softmax(logits + pm.window_mask(m, shift, dtype=DT), dim=-1)  # (nW, heads, N, N)
    kv = window_partition((pm.cyclic_shift(m) if shift else m)[..., None], 4)[..., 0]  # (nW, N)
    assert torch.isfinite(weights).all()
    # every query row (valid or not) with a valid key in its window puts zero weight on invalid keys
    has = kv.any(-1)
    assert has.all()
    assert torch.all(weights.masked_fill(kv[:, None, None, :], 0.0) == 0)
    torch.testing.assert_close(weights.sum(-1), torch.ones_like(weights.sum(-1)))
    # the invalid query (0, 0) attends to valid keys with positive total weight
    w_idx, t_idx = token_of(0, 0, H, W, (4, 4), pm.shift_size if shift else (0, 0))
    assert not kv[w_idx, t_idx]
    row = weights[w_idx, :, t_idx]
    assert torch.all(row[:, kv[w_idx]].sum(-1) > 0.999)
    assert torch.all(row[:, ~kv[w_idx]] == 0)


def test_cross_attention_uses_key_frame_mask():
    pm = ProjectionMask(4)
    ms = torch.ones(1, 4, 4, dtype=torch.bool)
    mt = torch.zeros(1, 4, 4, dtype=torch.bool)
    mt[0, 1, 2] = True
    am = pm.window_mask(ms, key_mask=mt, dtype=torch.bool)
    expected = torch.zeros(16, dtype=torch.bool)
    expected[1 * 4 + 2] = True
    assert torch.equal(am[0, 0, 0], expected)
    # the query frame's validity is irrelevant
    assert torch.equal(pm.window_mask(~ms, key_mask=mt), pm.window_mask(ms, key_mask=mt))


def test_docs_example_runs():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "masks.md").read_text()
    blocks = text.split("```python\n")[1:]
    assert blocks, "docs/masks.md has no python example"
    for block in blocks:
        exec(compile(block.split("```")[0], "docs/masks.md", "exec"), {})
