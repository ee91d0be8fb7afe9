"""window_moments: the C++ kernel against the unfold reference (counts and rows exactly, the
moments to float64 rounding), a brute-force loop, the seam and the padding of the last
block, real KITTI levels, and bad input."""

from __future__ import annotations

import itertools

import pytest
import torch

from lidarreg_ops import window_moments
from lidarreg_ops.reference import window_moments as reference

from .conftest import compiled_backends, kitti_scan


def _cloud(B, H, W, h, w, seed, holes=0.3, garbage=True):
    g = torch.Generator().manual_seed(seed)
    image = torch.randn(B, H, W, 3, generator=g) * 2.0
    mask = torch.rand(B, H, W, generator=g) > holes
    if garbage:  # what invalid pixels hold must not matter
        image[~mask] = torch.where(torch.rand(int((~mask).sum()), 3, generator=g) < 0.5, float("nan"), 1e6)
    centres = torch.randn(B, h, w, 3, generator=g) * 2.0
    return image, mask, centres


def _brute(image, mask, centres, radius, block, window, dilation, offset, wrap):
    """The definition, one pixel at a time."""
    B, H, W, _ = image.shape
    _, h, w, _ = centres.shape
    (sh, sw), (kr, kc), (dh, dw), (ph, pw) = block, window, dilation, offset
    Wp = max(w * sw, W)
    count = torch.zeros(B, h, w, dtype=torch.int32)
    mean = torch.zeros(B, h, w, 3, dtype=torch.float64)
    cov = torch.zeros(B, h, w, 6, dtype=torch.float64)
    rows = torch.zeros(B, h, w, dtype=torch.int32)
    for b, r, c in itertools.product(range(B), range(h), range(w)):
        pts, held = [], set()
        for a, e in itertools.product(range(kr), range(kc)):
            y, x = r * sh - ph + a * dh, c * sw - pw + e * dw
            if wrap:
                x %= Wp
            if not (0 <= y < H and 0 <= x < min(W, Wp)) or not mask[b, y, x]:
                continue
            d = image[b, y, x].double() - centres[b, r, c].double()
            if float((d * d).sum()) <= radius * radius:
                pts.append(d)
                held.add(a)
        count[b, r, c], rows[b, r, c] = len(pts), len(held)
        if pts:
            d = torch.stack(pts)
            m = d.mean(0)
            full = d.T @ d / len(pts) - m[:, None] * m[None]
            mean[b, r, c] = m
            cov[b, r, c] = full[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    return count, mean, cov, rows


CASES = [  # (B, H, W, h, w, block, window, dilation, offset, wrap, radius)
    (1, 8, 32, 2, 4, (4, 8), (8, 16), (1, 1), (2, 4), True, 2.5),    # the level-0 layout: grow 2
    (2, 8, 30, 2, 4, (4, 8), (8, 16), (1, 1), (2, 4), True, 3.0),    # the last block padded
    (1, 9, 24, 3, 3, (3, 8), (3, 8), (2, 2), (1, 4), False, 3.0),    # dilated, no wrap
    (1, 6, 20, 2, 5, (3, 4), (5, 5), (1, 2), (0, 0), True, 1e3),     # every valid point
    (1, 4, 16, 2, 2, (2, 8), (4, 16), (1, 1), (1, 4), True, 1e-3),   # (almost) none
]


@pytest.mark.parametrize("case", CASES)
def test_the_reference_is_the_definition(case):
    B, H, W, h, w, block, window, dilation, offset, wrap, radius = case
    image, mask, centres = _cloud(B, H, W, h, w, seed=H * W + h)
    want = _brute(image, mask, centres, radius, block, window, dilation, offset, wrap)
    got = reference.window_moments(image, mask, centres, radius, block, window, dilation, offset, wrap)
    assert torch.equal(got[0], want[0]) and torch.equal(got[3], want[3])
    torch.testing.assert_close(got[1], want[1], rtol=0, atol=1e-12)
    torch.testing.assert_close(got[2], want[2], rtol=0, atol=1e-12)


@pytest.mark.parametrize("case", CASES)
def test_kernel_matches_reference(case):
    if "cpu" not in compiled_backends():
        pytest.skip("the C++ kernels are not built here")
    B, H, W, h, w, block, window, dilation, offset, wrap, radius = case
    image, mask, centres = _cloud(B, H, W, h, w, seed=H * W + h + 1)
    kw = dict(block=block, window=window, dilation=dilation, offset=offset, wrap=wrap)
    a = window_moments(image, mask, centres, radius, backend="cpu", **kw)
    b = window_moments(image, mask, centres, radius, backend="reference", **kw)
    assert [t.dtype for t in a] == [torch.int32, torch.float64, torch.float64, torch.int32]
    assert torch.equal(a[0], b[0]) and torch.equal(a[3], b[3])
    torch.testing.assert_close(a[1], b[1], rtol=0, atol=1e-12)
    torch.testing.assert_close(a[2], b[2], rtol=0, atol=1e-12)
    assert all(torch.isfinite(t).all() for t in a)


def test_the_seam_wraps_only_when_asked():
    # one valid point in the last column; the first column's centre sees it only across the seam
    image = torch.zeros(1, 4, 16, 3)
    mask = torch.zeros(1, 4, 16, dtype=torch.bool)
    mask[0, 1, 15] = True
    centres = torch.zeros(1, 1, 2, 3)
    kw = dict(block=(4, 8), window=(4, 10), offset=(0, 1))
    for backend in ["reference"] + (["cpu"] if "cpu" in compiled_backends() else []):
        wrapped = window_moments(image, mask, centres, 1.0, wrap=True, backend=backend, **kw)[0]
        flat = window_moments(image, mask, centres, 1.0, wrap=False, backend=backend, **kw)[0]
        assert wrapped.tolist() == [[[1, 1]]] and flat.tolist() == [[[0, 1]]]


def test_real_kitti_levels():
    if "cpu" not in compiled_backends():
        pytest.skip("the C++ kernels are not built here")
    import lidarreg
    from lidarreg.layers.surfels import block_windows

    scan = torch.from_numpy(kitti_scan(0)[:, :3])
    img = lidarreg.RangeProjection(lidarreg.get_sensor("hdl64"))([scan])
    for sh, sw, radius in ((4, 8, 0.5), (8, 16, 1.0), (16, 32, 2.0)):
        centres, cmask = img.xyz[:, ::sh, ::sw].contiguous(), img.mask[:, ::sh, ::sw]
        args = dict(block_windows((64, 1792), tuple(cmask.shape[1:])), wrap=True)  # the windows of block_planes
        assert args["block"] == (sh, sw)
        a = window_moments(img.xyz, img.mask, centres, radius, backend="cpu", **args)
        b = window_moments(img.xyz, img.mask, centres, radius, backend="reference", **args)
        assert torch.equal(a[0], b[0]) and torch.equal(a[3], b[3])
        assert float((a[0][cmask] > 0).float().mean()) > 0.99  # a valid centre sees itself
        torch.testing.assert_close(a[2], b[2], rtol=0, atol=1e-9)


def test_bad_input_is_named():
    image, mask, centres = _cloud(1, 4, 16, 2, 2, seed=0)
    kw = dict(block=(2, 8), window=(2, 8))
    with pytest.raises(TypeError, match="image"):
        window_moments(image.double(), mask, centres, 1.0, **kw)
    with pytest.raises(ValueError, match="mask"):
        window_moments(image, mask[:, :3], centres, 1.0, **kw)
    with pytest.raises(ValueError, match="centres"):
        window_moments(image, mask, centres.expand(2, -1, -1, -1), 1.0, **kw)
    with pytest.raises(ValueError, match="radius"):
        window_moments(image, mask, centres, 0.0, **kw)
    with pytest.raises(ValueError, match="window"):
        window_moments(image, mask, centres, 1.0, block=(2, 8), window=(0, 8))
    with pytest.raises(ValueError, match="backend"):
        window_moments(image, mask, centres, 1.0, backend="cuda", **kw)
