"""lidarreg.layers.pose.PoseHead (RegFormer++ Eq. 13-15) against a naive per-point implementation."""

from __future__ import annotations

import pytest
import torch

from lidarreg.geometry import quat_identity
from lidarreg.layers.pose import PoseHead


def make_inputs(B=3, N=20, cme=8, cf=5, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    me = torch.randn(B, N, cme, generator=g, dtype=dtype)
    feat = torch.randn(B, N, cf, generator=g, dtype=dtype)
    mask = torch.rand(B, N, generator=g) > 0.3
    mask[:, 0] = True
    return me, feat, mask


def naive_head(head: PoseHead, me, feat, mask):
    """Eq. 13-15 one batch element at a time, on the valid points only."""
    qs, ts = [], []
    for b in range(me.shape[0]):
        v = mask[b]
        if not v.any():
            qs.append(quat_identity(dtype=me.dtype))
            ts.append(torch.zeros(3, dtype=me.dtype))
            continue
        x = torch.cat([me[b, v], feat[b, v]], -1)
        W = torch.softmax(head.logit_mlp(x), dim=0)  # (n_valid, C_me): per-channel softmax over points
        pooled = (me[b, v] * W).sum(0)
        h = head.hidden(pooled)
        q = head.fc_q(h)
        qs.append(q / q.norm())
        ts.append(head.fc_t(h))
    return torch.stack(qs), torch.stack(ts)


def perturb(head: PoseHead, seed=1):
    """Give FC1/FC2 weights of a trained size so that the output depends on the input."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for fc in (head.fc_q, head.fc_t):
            fc.weight.copy_(torch.randn(fc.weight.shape, generator=g, dtype=fc.weight.dtype))
    return head


def test_matches_naive():
    torch.manual_seed(0)
    me, feat, mask = make_inputs()
    head = perturb(PoseHead(8, 5, mlp=(16, 8)))
    q, t = head(me, feat, mask)
    qn, tn = naive_head(head, me, feat, mask)
    torch.testing.assert_close(q, qn, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(t, tn, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(3))


def test_fc_hidden_matches_naive():
    torch.manual_seed(0)
    me, feat, mask = make_inputs()
    head = perturb(PoseHead(8, 5, mlp=(16, 8), fc_hidden=12, dropout=0.5)).eval()
    q, t = head(me, feat, mask)
    qn, tn = naive_head(head, me, feat, mask)
    torch.testing.assert_close(q, qn, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(t, tn, rtol=1e-5, atol=1e-6)


def test_initialisation_is_near_identity():
    torch.manual_seed(0)
    me, feat, mask = make_inputs(cme=64, cf=64)
    me, feat = me * 5, feat * 5
    head = PoseHead(64, 64)  # defaults (Table 2): MLP [128, 64]
    q, t = head(me, feat, mask)
    torch.testing.assert_close(q, quat_identity(3).expand_as(q), rtol=0, atol=0.05)
    assert float(t.detach().abs().max()) < 0.05
    assert torch.equal(head.fc_q.bias.detach(), torch.tensor([1.0, 0, 0, 0]))
    assert float(head.fc_t.bias.detach().abs().max()) == 0.0


def test_invalid_points_are_ignored():
    torch.manual_seed(0)
    me, feat, mask = make_inputs()
    head = perturb(PoseHead(8, 5, mlp=(16, 8)))
    me2, feat2 = me.clone(), feat.clone()
    me2[~mask] = float("nan")
    feat2[~mask] = 1e6
    me2.requires_grad_(True)
    q, t = head(me, feat, mask)
    q2, t2 = head(me2, feat2, mask)
    torch.testing.assert_close(q2, q, rtol=0, atol=0)
    torch.testing.assert_close(t2, t, rtol=0, atol=0)
    (q2.sum() + t2.sum()).backward()
    assert torch.isfinite(me2.grad).all()
    assert float(me2.grad[~mask].abs().max()) == 0.0


def test_permutation_invariant_and_image_shaped_input():
    torch.manual_seed(0)
    me, feat, mask = make_inputs(B=2, N=24)
    head = perturb(PoseHead(8, 5, mlp=(16, 8)))
    q, t, logits = head(me, feat, mask, return_logits=True)
    perm = torch.randperm(24)
    qp, tp = head(me[:, perm], feat[:, perm], mask[:, perm])
    torch.testing.assert_close(qp, q, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(tp, t, rtol=1e-5, atol=1e-6)
    qi, ti, li = head(me.reshape(2, 4, 6, 8), feat.reshape(2, 4, 6, 5), mask.reshape(2, 4, 6), return_logits=True)
    torch.testing.assert_close(qi, q)
    torch.testing.assert_close(ti, t)
    assert li.shape == (2, 4, 6, 8)
    torch.testing.assert_close(li.reshape(2, 24, 8), logits)
    assert float(logits.detach()[~mask].abs().max()) == 0.0


def test_no_valid_point_gives_identity():
    torch.manual_seed(0)
    me, feat, mask = make_inputs()
    mask[1] = False
    head = perturb(PoseHead(8, 5, mlp=(16, 8)))
    me.requires_grad_(True)
    q, t = head(me, feat, mask)
    assert torch.equal(q[1], torch.tensor([1.0, 0, 0, 0]))
    assert torch.equal(t[1], torch.zeros(3))
    assert torch.isfinite(q).all() and torch.isfinite(t).all()
    (q.sum() + t.sum()).backward()
    assert torch.isfinite(me.grad).all()
    assert float(me.grad[1].abs().max()) == 0.0
    # the other elements are unaffected
    qn, tn = naive_head(head, me.detach(), feat, mask)
    torch.testing.assert_close(q, qn, rtol=1e-5, atol=1e-6)


def test_zero_norm_fc1_gives_identity_with_finite_grads():
    torch.manual_seed(0)
    me, feat, mask = make_inputs()
    head = PoseHead(8, 5, mlp=(16, 8))
    with torch.no_grad():
        head.fc_q.weight.zero_()
        head.fc_q.bias.zero_()
    q, t = head(me, feat, mask)
    torch.testing.assert_close(q, quat_identity(3))
    (q.sum() + t.sum()).backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_no_features():
    torch.manual_seed(0)
    me, _, mask = make_inputs()
    head = perturb(PoseHead(8, 0, mlp=(16, 8)))
    q, t = head(me, None, mask)
    qn, tn = naive_head(head, me, me[..., :0], mask)
    torch.testing.assert_close(q, qn, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(t, tn, rtol=1e-5, atol=1e-6)


def test_gradcheck_float64():
    torch.manual_seed(0)
    me, feat, mask = make_inputs(B=2, N=6, cme=4, cf=3, dtype=torch.float64)
    head = perturb(PoseHead(4, 3, mlp=(6, 4))).double()
    me.requires_grad_(True)
    feat.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: head(a, b, mask), (me, feat))


def test_follows_dtype():
    me, feat, mask = make_inputs(dtype=torch.float64)
    q, t = PoseHead(8, 5, mlp=(16, 8)).double()(me, feat, mask)
    assert q.dtype == t.dtype == torch.float64


def test_bad_input():
    with pytest.raises(ValueError, match="mlp must end with me_channels=64"):
        PoseHead(64, 16, mlp=(128, 32))
    with pytest.raises(ValueError, match="me_channels"):
        PoseHead(0, 16)
    with pytest.raises(ValueError, match="dropout"):
        PoseHead(64, 16, dropout=1.0)
    head = PoseHead(8, 5, mlp=(16, 8))
    me, feat, mask = make_inputs()
    with pytest.raises(ValueError, match=r"me must have shape \(B, N, 8\)"):
        head(me[..., :7], feat, mask)
    with pytest.raises(TypeError, match="mask must be a bool tensor"):
        head(me, feat, mask.float())
    with pytest.raises(ValueError, match="mask must have shape"):
        head(me, feat, mask[:, :5])
    with pytest.raises(ValueError, match=r"feat must have shape \(3, 20, 5\)"):
        head(me, feat[..., :4], mask)
    with pytest.raises(TypeError, match="feat must be a torch.Tensor"):
        head(me, None, mask)
