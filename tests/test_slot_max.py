"""slot_max: the C++ kernel against torch.max (values, indices and gradients bit for bit), ties,
NaNs, the upconv's neighbourhoods of a real KITTI scan, and bad input."""

from __future__ import annotations

import pytest
import torch

from lidarreg_ops import BackendUnavailableError, slot_max
from lidarreg_ops.reference import slot_max as reference


@pytest.mark.parametrize("n,k,C", [(13019, 8, 64), (5, 1, 3), (37, 3, 17), (2, 40, 130), (0, 4, 8)])
def test_kernel_matches_torch_max_bit_for_bit(n, k, C):
    g = torch.Generator().manual_seed(n + k + C)
    x = torch.randn(n, k, C, generator=g)
    if k > 2:
        x[:, k - 1] = x[:, 0]  # repeated slots (the upconv's padding): ties go to the first
        x[:, 1, ::2] = x[:, 0, ::2]
    v, i = slot_max(x, backend="cpu")
    rv, ri = reference.slot_max(x)
    assert torch.equal(v, rv) and torch.equal(i, ri) and i.dtype == torch.int64
    # gradients: each value's to its winning slot, 0 elsewhere
    w = torch.randn(n, C, generator=g)
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    (slot_max(a, backend="cpu")[0] * w).sum().backward()
    (reference.slot_max(b)[0] * w).sum().backward()
    assert torch.equal(a.grad, b.grad)


def test_nan_is_the_maximum_and_the_first_nan_wins():
    nan = float("nan")
    x = torch.tensor([[[1.0, nan, 0.0], [nan, 2.0, -1.0], [3.0, nan, -1.0]]])
    v, i = slot_max(x, backend="cpu")
    assert torch.equal(i, torch.tensor([[1, 0, 0]]))
    assert torch.isnan(v[0, :2]).all() and v[0, 2] == 0.0
    rv, ri = torch.max(x, dim=1)
    assert torch.equal(i, ri) and torch.equal(v.isnan(), rv.isnan())


def test_default_backend_and_float64():
    x = torch.randn(6, 4, 5, dtype=torch.float64, requires_grad=True)
    v, i = slot_max(x)  # float64: the reference
    assert torch.equal(i, torch.max(x, 1).indices)
    v.sum().backward()
    assert torch.equal(x.grad.sum(1), torch.ones(6, 5, dtype=torch.float64))
    with torch.no_grad():
        assert torch.equal(slot_max(x.float())[0], torch.max(x.float(), 1).values)
        h = x.bfloat16()  # (autocast's dtype on the CPU): the reference
        assert torch.equal(slot_max(h)[1], torch.max(h, 1).indices)


def test_set_upconv_neighbourhoods_of_a_real_kitti_pair(monkeypatch):
    import recipes
    from lidarreg.layers import refinement

    from .conftest import kitti_scan

    seen = []

    def recording(x, **kw):
        seen.append(x.detach().clone())
        return slot_max(x, **kw)

    monkeypatch.setattr(refinement, "slot_max", recording)
    torch.manual_seed(0)
    model = recipes.create_model("regformer_pp_kitti").train()  # every refiner level runs
    src, tgt = (torch.from_numpy(kitti_scan(i)[:, :3].copy()) for i in (1, 0))
    with torch.no_grad():
        model([src], [tgt])
    assert len(seen) == 6  # two upconvs on each of the three levels
    for x in seen:
        v, i = slot_max(x, backend="cpu")
        rv, ri = torch.max(x, dim=1)
        assert torch.equal(v, rv) and torch.equal(i, ri)


def test_bad_input_errors():
    with pytest.raises(ValueError, match=r"x must have shape \(n, k, C\)"):
        slot_max(torch.zeros(3, 4))
    with pytest.raises(TypeError, match="x must have dtype float32, float64, bfloat16, float16"):
        slot_max(torch.zeros(3, 4, 5, dtype=torch.int64))
    with pytest.raises(ValueError, match="at least one slot"):
        slot_max(torch.zeros(3, 0, 5))
    with pytest.raises(ValueError, match="backend must be None or one of"):
        slot_max(torch.zeros(3, 4, 5), backend="cuda")
    with pytest.raises(BackendUnavailableError, match="needs float32"):
        slot_max(torch.zeros(3, 4, 5, dtype=torch.float64), backend="cpu")
    with pytest.raises(RuntimeError, match=r"index values must be in \[0, 4\)"):
        torch.ops.lidarreg.slot_max_backward(torch.zeros(2, 3), torch.full((2, 3), 4), 4)
