"""lidarreg.layers.helpers (masked softmax, shared MLP) and lidarreg.runtime."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from lidarreg.layers.helpers import add_thin_linear_, make_mlp, masked_softmax


def naive_masked_softmax(logits: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    e = torch.where(valid, torch.exp(logits - logits.masked_fill(~valid, -1e300).amax(dim, keepdim=True)), 0.0)
    s = e.sum(dim, keepdim=True)
    return torch.where(s > 0, e / torch.where(s > 0, s, 1.0), 0.0)


def test_masked_softmax_values_nan_logits_empty_slices_and_gradients():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 5, 4, 6, generator=gen, dtype=torch.float64)
    valid = torch.rand(3, 5, 4, 1, generator=gen) > 0.4
    valid[0, 1] = False  # a slice without any valid entry
    valid[1, 2] = True
    logits = logits.masked_fill(~valid & (torch.rand(3, 5, 4, 6, generator=gen) > 0.5), float("nan"))
    x = logits.clone().requires_grad_()
    p = masked_softmax(x, valid, dim=-2)
    ref = naive_masked_softmax(torch.nan_to_num(logits, nan=0.0), valid.expand_as(logits), dim=-2)
    torch.testing.assert_close(p, ref, rtol=1e-12, atol=1e-14)
    assert bool((p[~valid.expand_as(p)] == 0).all())  # exactly 0, whatever the logit (NaN included)
    sums = p.sum(-2)
    torch.testing.assert_close(sums[valid.any(-2).expand_as(sums)], torch.ones(int(valid.any(-2).expand_as(sums).sum()),
                                                                                dtype=torch.float64))
    assert bool((p[0, 1] == 0).all())
    w = torch.randn(p.shape, generator=gen, dtype=torch.float64)
    (p * w).sum().backward()
    assert torch.isfinite(x.grad).all()
    assert bool((x.grad[~valid.expand_as(p)] == 0).all()) and bool((x.grad[0, 1] == 0).all())
    # on the valid entries the gradient is the softmax's: p (w - sum p w)
    expect = p * (w - (p * w).sum(-2, keepdim=True))
    torch.testing.assert_close(x.grad, expect.detach(), rtol=1e-10, atol=1e-12)


def test_shared_mlp_forward_from_runs_the_remaining_layers():
    torch.manual_seed(0)
    mlp = make_mlp(5, (8, 6, 4))
    x = torch.randn(2, 3, 7, 5)
    first = torch.nn.functional.leaky_relu(mlp[0](x), 0.1)
    torch.testing.assert_close(mlp.forward_from(first, 2), mlp(x))
    assert torch.equal(mlp.forward_from(x, len(mlp)), x)


def test_keep_freed_memory_is_process_wide_and_changes_no_result():
    code = (
        "import torch, lidarreg.runtime as r\n"
        "torch.manual_seed(0); m = torch.nn.Linear(64, 128); x = torch.randn(70000, 64)\n"
        "a = m(x); before = r.keeps_freed_memory(); ok = r.keep_freed_memory()\n"
        "b = m(x); del b; c = m(x)\n"
        "print(before, ok, r.keeps_freed_memory(), r.keep_freed_memory(), torch.equal(a, c), r.release_freed_memory())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    if out[1] == "False":
        assert not sys.platform.startswith("linux") or "glibc" not in " ".join(__import__("platform").libc_ver())
        pytest.skip("malloc keeps freed memory on Linux with glibc only")
    assert out == ["False", "True", "True", "True", "True", "True"]


def test_thin_linear_is_linear_with_the_same_gradients():
    from lidarreg.layers.helpers import ThinLinear, thin_linear

    torch.manual_seed(0)
    x = torch.randn(7, 5, 10, dtype=torch.float64, requires_grad=True)
    w = torch.randn(6, 10, dtype=torch.float64, requires_grad=True)
    b = torch.randn(6, dtype=torch.float64, requires_grad=True)
    g = torch.randn(7, 5, 6, dtype=torch.float64)
    got = torch.autograd.grad((thin_linear(x, w, b) * g).sum(), (x, w, b))
    ref = torch.autograd.grad((torch.nn.functional.linear(x, w, b) * g).sum(), (x, w, b))
    for a, r in zip(got, ref):
        torch.testing.assert_close(a, r, rtol=1e-12, atol=1e-12)
    (gw,) = torch.autograd.grad((thin_linear(x.detach(), w) * g).sum(), (w,))  # no bias, no input gradient
    torch.testing.assert_close(gw, ref[1])
    assert torch.autograd.gradcheck(thin_linear, (x[:2, :2], w, b))
    layer = ThinLinear(10, 6)
    assert isinstance(layer, torch.nn.Linear) and set(layer.state_dict()) == {"weight", "bias"}
    assert make_mlp(10, (4,))[0].__class__ is ThinLinear and make_mlp(64, (4,))[0].__class__ is torch.nn.Linear


def test_add_thin_linear_in_place_matches_the_linear_with_and_without_gradients():
    g = torch.Generator().manual_seed(3)
    base, x = torch.randn(4, 5, 6, 32, generator=g), torch.randn(4, 5, 6, 3, generator=g)
    w = torch.randn(32, 3, generator=g)
    expected = base + torch.nn.functional.linear(x, w)
    with torch.no_grad():
        out = base.clone()
        assert add_thin_linear_(out, x, w) is out  # in place
        assert torch.allclose(out, expected, atol=1e-6, rtol=1e-6)
    wg = w.clone().requires_grad_()
    out = add_thin_linear_(base.clone(), x, wg)
    out.square().sum().backward()
    wr = w.clone().requires_grad_()
    (base + torch.nn.functional.linear(x, wr)).square().sum().backward()
    assert torch.allclose(wg.grad, wr.grad, atol=1e-4, rtol=1e-5)
