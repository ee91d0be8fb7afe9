"""gather_points: values, padding and gradients."""

from __future__ import annotations

import pytest
import torch

from lidarreg_ops import gather_points


def test_values_and_padding():
    feats = torch.arange(2 * 4 * 3, dtype=torch.float32).reshape(2, 4, 3)
    idx = torch.tensor([[[3, -1], [0, 0]], [[1, 2], [-1, -1]]])
    out = gather_points(feats, idx, fill=-5.0)
    assert out.shape == (2, 2, 2, 3)
    assert torch.equal(out[0, 0, 0], feats[0, 3])
    assert torch.equal(out[1, 0, 1], feats[1, 2])
    assert bool((out[0, 0, 1] == -5).all()) and bool((out[1, 1] == -5).all())


def test_gradient_is_a_scatter_add_and_padding_gets_none():
    feats = torch.randn(1, 5, 2, dtype=torch.float64, requires_grad=True)
    idx = torch.tensor([[1, 1, 4, -1, 1]])
    gather_points(feats, idx).sum().backward()
    expected = torch.zeros(1, 5, 2, dtype=torch.float64)
    expected[0, 1] = 3
    expected[0, 4] = 1
    assert torch.equal(feats.grad, expected)
    assert torch.autograd.gradcheck(lambda f: gather_points(f, idx), (feats.detach().requires_grad_(),))


def test_bad_input():
    feats = torch.zeros(2, 3, 4)
    with pytest.raises(ValueError, match="idx values must be in"):
        gather_points(feats, torch.tensor([[3], [0]]))
    with pytest.raises(ValueError, match="B=2"):
        gather_points(feats, torch.zeros(3, 1, dtype=torch.long))
    with pytest.raises(TypeError, match="idx must have dtype int64"):
        gather_points(feats, torch.zeros(2, 1, dtype=torch.int32))


def test_without_the_range_check_the_same_values_and_the_check_still_guards_by_default():
    g = torch.Generator().manual_seed(5)
    for B in (1, 3):  # one batch element takes the indices as rows; more add offsets
        feats = torch.randn(B, 7, 4, generator=g)
        idx = torch.randint(-1, 7, (B, 5, 3), generator=g)
        expected = torch.where((idx >= 0)[..., None], feats[torch.arange(B)[:, None, None], idx.clamp(min=0)], 0.0)
        assert torch.equal(gather_points(feats, idx), expected)
        assert torch.equal(gather_points(feats, idx, check_range=False), expected)
    with pytest.raises(ValueError, match=r"idx values must be in \[-1, 7\)"):
        gather_points(feats, torch.full((3, 2), 7))
