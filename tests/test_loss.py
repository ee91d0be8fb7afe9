"""RegistrationLoss (RegFormer++ Sec. 3.8): hand-computed values and properties."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg.layers.loss import RegistrationLoss, RegistrationLossOutput

D = torch.float64


def tiny_case():
    """Two samples, two levels; the per-level terms are worked out by hand below."""
    q_gt = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.6, 0.8, 0.0, 0.0]], dtype=D)
    t_gt = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]], dtype=D)
    level0 = (
        torch.tensor([[0.0, 0.0, 3.0, 4.0], [1.2, 1.6, 0.0, 0.0]], dtype=D),  # -> (0, 0, .6, .8), exact
        torch.tensor([[1.5, 2.0, 2.0], [0.0, -1.0, 0.25]], dtype=D),
    )
    level1 = (
        torch.tensor([[-2.0, 0.0, 0.0, 0.0], [0.6, 0.8, 0.0, 0.0]], dtype=D),  # -q_gt, exact
        t_gt.clone(),
    )
    # level 0: L_t = mean(0.5 + 0 + 1, 0 + 1 + 0.25) = 1.375
    #          L_q = mean(|(-1, 0, .6, .8)|_2, 0) = mean(sqrt(2), 0) = sqrt(2) / 2
    # level 1: L_t = 0; L_q = mean(|(-2, 0, 0, 0)|, 0) = 1 (0 with sign_invariant)
    return [level0, level1], q_gt, t_gt


def test_hand_computed_values():
    pred, q_gt, t_gt = tiny_case()
    out = RegistrationLoss(alpha=(1.6, 0.8)).double()(pred, q_gt, t_gt)
    assert isinstance(out, RegistrationLossOutput)
    e = math.exp(2.5)  # exp(-k_r) at k_r = -2.5; exp(-k_t) = 1 at k_t = 0
    l0 = 1.375 + 0.0 + math.sqrt(2) / 2 * e - 2.5
    l1 = 0.0 + 0.0 + 1.0 * e - 2.5
    torch.testing.assert_close(out.trans, torch.tensor([1.375, 0.0], dtype=D), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.rot, torch.tensor([math.sqrt(2) / 2, 1.0], dtype=D), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.level, torch.tensor([l0, l1], dtype=D), rtol=1e-12, atol=1e-12)
    assert out.total.item() == pytest.approx(1.6 * l0 + 0.8 * l1, rel=1e-12)
    assert out.as_dict() == pytest.approx(
        {
            "loss": 1.6 * l0 + 0.8 * l1,
            "l0/trans": 1.375,
            "l0/rot": math.sqrt(2) / 2,
            "l0/loss": l0,
            "l1/trans": 0.0,
            "l1/rot": 1.0,
            "l1/loss": l1,
        }
    )


def test_sign_handling():
    pred, q_gt, t_gt = tiny_case()
    loss = RegistrationLoss(alpha=(1.6, 0.8)).double()
    # the ground truth is canonicalised to w >= 0: -q_gt gives the same loss
    torch.testing.assert_close(loss(pred, -q_gt, t_gt).total, loss(pred, q_gt, t_gt).total)
    # sign_invariant: -q_gt predicted at level 1 costs nothing
    out = RegistrationLoss(alpha=(1.6, 0.8), sign_invariant=True).double()(pred, q_gt, t_gt)
    torch.testing.assert_close(out.rot, torch.tensor([math.sqrt(2) / 2, 0.0], dtype=D), rtol=1e-12, atol=1e-12)
    # ... and with a w < 0 ground truth as well
    out_neg = RegistrationLoss(alpha=(1.6, 0.8), sign_invariant=True).double()(pred, -q_gt, t_gt)
    torch.testing.assert_close(out_neg.rot, out.rot)


def test_learnable_weights_init_and_gradients():
    pred, q_gt, t_gt = tiny_case()
    loss = RegistrationLoss(alpha=(1.6, 0.8)).double()
    assert loss.k_t.item() == 0.0 and loss.k_r.item() == -2.5
    assert loss.k_t.shape == () and loss.k_r.shape == ()
    assert {n for n, _ in loss.named_parameters()} == {"k_t", "k_r"}
    out = loss(pred, q_gt, t_gt)
    out.total.backward()
    # d total / d k = sum_l alpha_l (1 - L_l exp(-k))
    e = math.exp(2.5)
    assert loss.k_t.grad.item() == pytest.approx(1.6 * (1 - 1.375) + 0.8 * (1 - 0.0), rel=1e-12)
    assert loss.k_r.grad.item() == pytest.approx(1.6 * (1 - math.sqrt(2) / 2 * e) + 0.8 * (1 - 1.0 * e), rel=1e-12)
    custom = RegistrationLoss(k_t_init=1.0, k_r_init=-1.0)
    assert custom.k_t.item() == 1.0 and custom.k_r.item() == -1.0


def test_alpha_weighting_and_defaults():
    # the reference code's order: the coarsest level (last) weighs 1.6, the finest 0.2
    assert RegistrationLoss().alpha == (0.2, 0.4, 0.8, 1.6)
    assert RegistrationLoss(num_levels=4).alpha == (0.2, 0.4, 0.8, 1.6)
    assert RegistrationLoss(num_levels=3).alpha == (0.4, 0.8, 1.6)
    assert RegistrationLoss(alpha=[2.0, 1.0]).num_levels == 2
    g = torch.Generator().manual_seed(0)
    q_gt = torch.nn.functional.normalize(torch.randn(5, 4, generator=g), dim=-1)
    t_gt = torch.randn(5, 3, generator=g)
    pred = [(torch.randn(5, 4, generator=g), torch.randn(5, 3, generator=g)) for _ in range(4)]
    out = RegistrationLoss()(pred, q_gt, t_gt)
    # RegFormer's get_loss: 1.6 * l3 + 0.8 * l2 + 0.4 * l1 + 0.2 * l0 (l3 the coarsest)
    expected = 0.2 * out.level[0] + 0.4 * out.level[1] + 0.8 * out.level[2] + 1.6 * out.level[3]
    torch.testing.assert_close(out.total, expected)
    # per level, one pose at a time: the levels are independent and every level sees the same ground truth
    for lvl in range(4):
        single = RegistrationLoss(alpha=(1.0,))([pred[lvl]], q_gt, t_gt)
        torch.testing.assert_close(single.level[0], out.level[lvl])
        q = pred[lvl][0] / pred[lvl][0].norm(dim=-1, keepdim=True)
        q_c = torch.where(q_gt[:, :1] < 0, -q_gt, q_gt)
        torch.testing.assert_close(single.rot[0], (q - q_c).norm(dim=-1).mean())
        torch.testing.assert_close(single.trans[0], (pred[lvl][1] - t_gt).abs().sum(-1).mean())


def test_zero_norm_and_exact_prediction_are_finite():
    q_gt = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.6, 0.8]])
    t_gt = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    q = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.6, 0.8]], requires_grad=True)  # zero, exact
    t = t_gt.clone().requires_grad_()  # exact: |.|_1 at 0
    loss = RegistrationLoss(alpha=(1.0,), sign_invariant=True)
    out = loss([(q, t)], q_gt, t_gt)
    assert torch.isfinite(out.total)
    assert out.rot.item() == pytest.approx(0.5)  # sample 0: |0 - q_gt| = 1, sample 1: 0
    out.total.backward()
    assert torch.isfinite(q.grad).all() and torch.isfinite(t.grad).all()
    assert torch.isfinite(loss.k_t.grad) and torch.isfinite(loss.k_r.grad)


def test_gradcheck():
    g = torch.Generator().manual_seed(1)
    q_gt = torch.nn.functional.normalize(torch.randn(3, 4, generator=g, dtype=D), dim=-1)
    t_gt = torch.randn(3, 3, generator=g, dtype=D)
    leaves = [torch.randn(3, k, generator=g, dtype=D, requires_grad=True) for k in (4, 3, 4, 3)]
    for sign_invariant in (False, True):
        loss = RegistrationLoss(alpha=(1.6, 0.8), sign_invariant=sign_invariant).double()

        def fn(q0, t0, q1, t1):
            return loss([(q0, t0), (q1, t1)], q_gt, t_gt).total

        assert torch.autograd.gradcheck(fn, tuple(leaves))


def test_float32_default_and_device_dtype():
    q_gt = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    t_gt = torch.zeros(1, 3)
    out = RegistrationLoss(alpha=(1.0,))([(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), torch.zeros(1, 3))], q_gt, t_gt)
    assert out.total.dtype == torch.float32
    assert out.total.item() == pytest.approx(-2.5)  # both errors 0: L = k_t + k_r


def _case(levels=2, B=2):
    return [(torch.randn(B, 4), torch.randn(B, 3)) for _ in range(levels)], torch.randn(B, 4), torch.randn(B, 3)


@pytest.mark.parametrize(
    ("mutate", "error", "match"),
    [
        (lambda p, q, t: (p[:1], q, t), ValueError, r"pred holds 1 levels but alpha has 2"),
        (lambda p, q, t: (p + p[:1], q, t), ValueError, r"pred holds 3 levels"),
        (lambda p, q, t: (torch.stack([p[0][0], p[1][0]]), q, t), TypeError, "pred must be a sequence"),
        (lambda p, q, t: ([p[0], (p[1][0],)], q, t), ValueError, r"pred\[1\] must be a pair"),
        (
            lambda p, q, t: ([p[0], (p[1][0][:, :3], p[1][1])], q, t),
            ValueError,
            r"pred\[1\]\[0\] \(q\) must have shape \(B, 4\) = \(2, 4\)",
        ),
        (
            lambda p, q, t: ([(p[0][0], p[0][1][:1]), p[1]], q, t),
            ValueError,
            r"pred\[0\]\[1\] \(t\) must have shape \(B, 3\) = \(2, 3\)",
        ),
        (lambda p, q, t: (p, q[:, :3], t), ValueError, r"q_gt must have shape \(B, 4\)"),
        (lambda p, q, t: (p, q, t[:1]), ValueError, r"t_gt must have shape \(B, 3\) = \(2, 3\)"),
        (lambda p, q, t: (p, q.long(), t), TypeError, "q_gt must be a floating"),
        (lambda p, q, t: (p, q, t.numpy()), TypeError, "t_gt must be a torch.Tensor"),
        (
            lambda p, q, t: ([p[0], (p[1][0].int(), p[1][1])], q, t),
            TypeError,
            r"pred\[1\]\[0\] \(q\) must be a floating",
        ),
    ],
)
def test_bad_input(mutate, error, match):
    with pytest.raises(error, match=match):
        RegistrationLoss(alpha=(1.6, 0.8))(*mutate(*_case()))


@pytest.mark.parametrize(
    "kwargs",
    [dict(num_levels=3, alpha=(1.6, 0.8)), dict(num_levels=0), dict(alpha=()), dict(num_levels=2.0)],
)
def test_bad_constructor(kwargs):
    with pytest.raises(ValueError):
        RegistrationLoss(**kwargs)
