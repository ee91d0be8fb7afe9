"""zero_rows: the C++ kernel against the reference (torch.where) bit for bit, on every dtype size,
NaN and infinities in dropped rows, -0.0 in kept ones, non-contiguous input and empty shapes;
its gradient; the layers' zero_invalid; and bad input."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg.layers.helpers import zero_invalid
from lidarreg_ops import zero_rows
from lidarreg_ops.reference import zero_rows as reference

from .conftest import needs_cpu_kernels


def _bits(t: torch.Tensor) -> torch.Tensor:
    """The bit patterns of a tensor (so that NaN, -0.0 and +0.0 compare exactly)."""
    return t.contiguous().view(torch.uint8)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.int64,
                                   torch.int32, torch.uint8, torch.bool])
def test_kernel_equals_the_select_bit_for_bit(dtype):
    needs_cpu_kernels()
    g = torch.Generator().manual_seed(3)
    x = (torch.randn(3, 17, 5, generator=g) * 100).to(dtype)
    mask = torch.rand(3, 17, generator=g) > 0.4
    if dtype.is_floating_point:
        x[0, 0, 0], x[0, 1, 1], x[0, 2, 2] = math.nan, math.inf, -0.0
        mask[0, 0], mask[0, 1], mask[0, 2] = False, False, True  # NaN and inf dropped, -0.0 kept
    got = zero_rows(x, mask, backend="cpu")
    want = reference.zero_rows(x, mask)
    assert got.dtype == dtype and got.shape == x.shape and got.is_contiguous()
    assert torch.equal(_bits(got), _bits(want))
    assert not bool(got[~mask].any())  # exact zeros where the mask is False
    assert torch.equal(_bits(got[mask]), _bits(x[mask]))  # the rows kept as they were
    if dtype.is_floating_point:
        assert math.copysign(1.0, float(got[0, 2, 2])) < 0  # -0.0 kept as it is
        assert math.copysign(1.0, float(got[0, 0, 0])) > 0  # dropped: +0.0


def test_non_contiguous_input_one_channel_and_empty():
    needs_cpu_kernels()
    g = torch.Generator().manual_seed(4)
    x = torch.randn(4, 6, 9, generator=g)[:, ::2, 1:4]  # strided
    mask = torch.rand(4, 3, generator=g) > 0.5
    assert torch.equal(zero_rows(x, mask, backend="cpu"), reference.zero_rows(x, mask))
    one = torch.randn(10, 1, generator=g)
    m1 = torch.rand(10, generator=g) > 0.5
    assert torch.equal(zero_rows(one, m1, backend="cpu"), reference.zero_rows(one, m1))
    for shape in [(0, 3), (5, 0), (2, 0, 4)]:
        e = torch.zeros(shape)
        assert zero_rows(e, torch.ones(shape[:-1], dtype=torch.bool), backend="cpu").shape == shape


def test_gradient_is_the_mask():
    needs_cpu_kernels()
    g = torch.Generator().manual_seed(5)
    x = torch.randn(6, 4, dtype=torch.float64, generator=g, requires_grad=True)
    mask = torch.tensor([True, False, True, True, False, True])
    assert torch.autograd.gradcheck(lambda t: zero_rows(t, mask, backend="cpu"), (x,))
    assert torch.autograd.gradgradcheck(lambda t: zero_rows(t, mask, backend="cpu") ** 2, (x,))
    w = torch.randn(6, 4, dtype=torch.float64, generator=g)
    (zero_rows(x, mask, backend="cpu") * w).sum().backward()
    assert torch.equal(x.grad, torch.where(mask[:, None], w, 0.0))


def test_zero_invalid_uses_it_and_still_broadcasts():
    needs_cpu_kernels()
    x = torch.randn(2, 3, 4, 5)
    mask = torch.rand(2, 3, 4) > 0.5
    assert torch.equal(zero_invalid(x, mask), reference.zero_rows(x, mask))
    wide = torch.rand(2, 1, 4) > 0.5  # a mask that broadcasts: the select of torch.where
    assert torch.equal(zero_invalid(x, wide), torch.where(wide[..., None], x, 0.0))


def test_bad_input_is_named():
    x = torch.zeros(4, 3)
    with pytest.raises(TypeError, match="mask"):
        zero_rows(x, torch.ones(4))
    with pytest.raises(ValueError, match="shape of x less its last dimension"):
        zero_rows(x, torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="x must be a tensor"):
        zero_rows(torch.tensor(1.0), torch.ones((), dtype=torch.bool))
    with pytest.raises(ValueError, match="backend"):
        zero_rows(x, torch.ones(4, dtype=torch.bool), backend="cuda")
