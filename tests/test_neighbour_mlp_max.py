"""neighbour_mlp_max: the fused kernel against the plain-PyTorch reference (values and gradients),
hand cases, the autograd rules and bad input."""

from __future__ import annotations

import pytest
import torch

import lidarreg_ops
from lidarreg_ops import neighbour_mlp_max
from lidarreg_ops.reference import neighbour_mlp_max as reference

from .conftest import kitti_scan


def _case(B, N, S, K, D, widths, seed, empty_frac=0.2):
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(B, N, D, generator=g)
    centers = torch.randn(B, S, 3, generator=g)
    idx = torch.randint(0, N, (B, S, K), generator=g)
    idx = idx.masked_fill(torch.rand(B, S, K, generator=g) < empty_frac, -1)
    idx[0, 0] = -1  # a centre without any neighbour
    ws, bs, c = [], [], D
    for w in widths:
        ws.append((torch.randn(w, c, generator=g) / c ** 0.5).requires_grad_())
        bs.append((0.1 * torch.randn(w, generator=g)).requires_grad_())
        c = w
    return points, centers, idx, ws, bs


def _grads(out, params, weight):
    return torch.autograd.grad((out * weight).sum(), params)


@pytest.mark.parametrize("B,N,S,K,D,widths", [
    (2, 300, 50, 32, 3, (8, 8, 16)),   # the patch embedding's MLP
    (1, 40, 7, 5, 5, (4,)),            # one layer, extra feature channels (not centred)
    (3, 1000, 200, 9, 4, (16, 3, 24)), # narrowing layer
])
def test_kernel_matches_reference_values_and_parameter_gradients(B, N, S, K, D, widths):
    points, centers, idx, ws, bs = _case(B, N, S, K, D, widths, seed=N)
    params = ws + bs
    out = neighbour_mlp_max(points, centers, idx, ws, bs, backend="cpu")
    ref = reference.neighbour_mlp_max(points, centers, idx, ws, bs)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    assert bool((out[0, 0] == 0).all()) and bool((out >= 0).all())
    weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    for a, b in zip(_grads(out, params, weight), _grads(ref, params, weight)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_kernel_on_real_kitti_neighbourhoods():
    """The embedding's own neighbourhoods of a real scan: kernel and reference agree."""
    import recipes

    torch.manual_seed(0)
    model = recipes.create_model("regformer_pp_kitti")
    emb = model.backbone.embedding
    img = model.projection([torch.from_numpy(kitti_scan(0)[:, :3].copy())])
    torch.manual_seed(0)
    out_k = emb(img.xyz, img.mask)[0]
    emb_ref = recipes.create_model("regformer_pp_kitti", ops_backend="reference").backbone.embedding
    emb_ref.load_state_dict(emb.state_dict())
    out_r = emb_ref(img.xyz, img.mask)[0]
    torch.testing.assert_close(out_k, out_r, rtol=1e-5, atol=1e-5)
    assert float(out_k.detach().abs().sum()) > 0


def test_hand_computed_max_and_empty_slots():
    points = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [5.0, 5.0, 5.0]]])
    centers = torch.zeros(1, 2, 3)
    idx = torch.tensor([[[0, 1, -1], [-1, -1, -1]]])
    w = [torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, -1.0, 0.0]])]
    b = [torch.zeros(3)]
    for backend in ("reference", "cpu"):
        out = neighbour_mlp_max(points, centers, idx, w, b, backend=backend)
        # point 2 (5, 5, 5) is not a neighbour; relu(-x - y) is 0 for both neighbours
        assert out.tolist() == [[[1.0, 2.0, 0.0], [0.0, 0.0, 0.0]]]


def test_input_gradients_run_the_reference_and_float64_too():
    points, centers, idx, ws, bs = _case(1, 60, 10, 6, 3, (5, 4), seed=3)
    pts = points.clone().requires_grad_()
    out = neighbour_mlp_max(pts, centers, idx, ws, bs)  # default backend: the reference (pts needs grad)
    (g,) = torch.autograd.grad(out.sum(), pts)
    assert float(g.abs().sum()) > 0
    with pytest.raises(lidarreg_ops.BackendUnavailableError, match="need no gradient"):
        neighbour_mlp_max(pts, centers, idx, ws, bs, backend="cpu")
    out64 = neighbour_mlp_max(points.double(), centers.double(), idx, [w.double() for w in ws],
                              [b.double() for b in bs])
    torch.testing.assert_close(out64.float(), neighbour_mlp_max(points, centers, idx, ws, bs), rtol=1e-5, atol=1e-5)


def test_bad_input_errors():
    points, centers, idx, ws, bs = _case(1, 20, 4, 3, 3, (4,), seed=0)
    with pytest.raises(ValueError, match=r"idx values must be in \[-1, 20\)"):
        neighbour_mlp_max(points, centers, idx + 30, ws, bs)
    with pytest.raises(ValueError, match=r"weights\[0\] must have shape"):
        neighbour_mlp_max(points, centers, idx, [ws[0][:, :2]], bs)
    with pytest.raises(ValueError, match="one weight and one bias per layer"):
        neighbour_mlp_max(points, centers, idx, ws, [])
    with pytest.raises(TypeError, match="must both be float32 or float64"):
        neighbour_mlp_max(points.half(), centers, idx, ws, bs)
    with pytest.raises(ValueError, match="must match points"):
        neighbour_mlp_max(points, centers[:, :2], idx, ws, bs)
    with pytest.raises(ValueError, match="backend must be None or one of"):
        neighbour_mlp_max(points, centers, idx, ws, bs, backend="cuda")
