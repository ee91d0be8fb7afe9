"""FeatureOT and log_sinkhorn (RegFormer++ Sec. 3.6, Alg. 1) against naive references."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from lidarreg.layers.optimal_transport import FeatureOT, log_sinkhorn


# --------------------------------------------------------------------------- #
# naive references (exp domain, float64)
# --------------------------------------------------------------------------- #
def naive_sinkhorn(cost: torch.Tensor, a: torch.Tensor, b: torch.Tensor, eps: float, iters: int) -> torch.Tensor:
    """Alg. 1 lines 2-8 as written, with zero-mass points removed by zeroing K."""
    K = torch.exp(-cost / eps) * (a[:, :, None] > 0) * (b[:, None, :] > 0)
    u = (a > 0).to(cost.dtype)
    for _ in range(iters):
        v = torch.where(b > 0, b / (K.transpose(1, 2) @ u[..., None])[..., 0], 0.0)
        u = torch.where(a > 0, a / (K @ v[..., None])[..., 0], 0.0)
    return u[:, :, None] * K * v[:, None, :]


def naive_feature_ot(src_xyz, src_feat, tgt_xyz, tgt_feat, fe, src_mask, tgt_mask, eps, iters):
    """ME = FE + FE_trans + SF for one batch element at a time, with plain loops."""
    out = []
    for b in range(src_xyz.shape[0]):
        s, t = src_mask[b], tgt_mask[b]
        x, y, f, g, e = src_xyz[b][s], tgt_xyz[b][t], src_feat[b][s], tgt_feat[b][t], fe[b][s]
        cost = 1 - F.normalize(f, dim=-1) @ F.normalize(g, dim=-1).T
        n, m = len(x), len(y)
        a, b = torch.full((1, n), 1 / n, dtype=x.dtype), torch.full((1, m), 1 / m, dtype=x.dtype)
        T = naive_sinkhorn(cost[None], a, b, eps, iters)[0]
        row = T / T.sum(1, keepdim=True)
        col = T / T.sum(0, keepdim=True)
        me_valid = torch.cat([e, row @ (col.T @ e), row @ y - x], dim=-1)
        me = torch.zeros(src_xyz.shape[1], me_valid.shape[1], dtype=x.dtype)
        me[s] = me_valid
        out.append(me)
    return torch.stack(out)


def random_inputs(B=2, n=7, m=5, C=6, D=4, dtype=torch.float64, seed=0, p_valid=0.75):
    g = torch.Generator().manual_seed(seed)
    src_mask = torch.rand(B, n, generator=g) < p_valid
    tgt_mask = torch.rand(B, m, generator=g) < p_valid
    src_mask[:, 0] = True
    tgt_mask[:, 0] = True
    return dict(
        src_xyz=torch.randn(B, n, 3, generator=g, dtype=dtype),
        src_feat=torch.randn(B, n, C, generator=g, dtype=dtype),
        tgt_xyz=torch.randn(B, m, 3, generator=g, dtype=dtype),
        tgt_feat=torch.randn(B, m, C, generator=g, dtype=dtype),
        fe=torch.randn(B, n, D, generator=g, dtype=dtype),
        src_mask=src_mask,
        tgt_mask=tgt_mask,
    )


def uniform_weights(mask: torch.Tensor, dtype=torch.float64) -> torch.Tensor:
    return mask.to(dtype) / mask.sum(-1, keepdim=True).clamp_min(1).to(dtype)


# --------------------------------------------------------------------------- #
# log_sinkhorn
# --------------------------------------------------------------------------- #
def test_log_sinkhorn_matches_naive_exp_domain_with_masks():
    g = torch.Generator().manual_seed(1)
    cost = torch.rand(3, 9, 6, generator=g, dtype=torch.float64) * 2
    a = uniform_weights(torch.rand(3, 9, generator=g) < 0.7)
    b = uniform_weights(torch.rand(3, 6, generator=g) < 0.7)
    a[:, 0] = a[:, 0].clamp_min(0.05)  # ensure mass in each batch element
    b[:, 0] = b[:, 0].clamp_min(0.05)
    a, b = a / a.sum(-1, keepdim=True), b / b.sum(-1, keepdim=True)
    for iters in (1, 3, 30):
        T = log_sinkhorn(cost, a, b, eps=0.2, iters=iters).exp()
        torch.testing.assert_close(T, naive_sinkhorn(cost, a, b, 0.2, iters), rtol=1e-10, atol=1e-14)


def test_log_sinkhorn_marginals_converge_with_masks_and_n_ne_m():
    g = torch.Generator().manual_seed(2)
    B, n, m = 4, 40, 25
    src_mask = torch.rand(B, n, generator=g) < 0.7
    tgt_mask = torch.rand(B, m, generator=g) < 0.7
    a, b = uniform_weights(src_mask, torch.float32), uniform_weights(tgt_mask, torch.float32)
    cost = torch.rand(B, n, m, generator=g) * 2
    cost[~(src_mask[:, :, None] & tgt_mask[:, None, :])] = float("nan")  # ignored entries
    log_t = log_sinkhorn(cost, a, b, eps=0.05, iters=300)
    T = log_t.exp()
    assert torch.isfinite(T).all()
    # |marginal - gamma| <= 1e-3 * gamma (relative, so also <= 1e-3 absolute)
    torch.testing.assert_close(T.sum(2), a, rtol=1e-3, atol=0)
    torch.testing.assert_close(T.sum(1), b, rtol=1e-3, atol=0)
    # invalid rows / columns carry exactly no mass
    assert (T[~src_mask] == 0).all() and (T.transpose(1, 2)[~tgt_mask] == 0).all()
    assert torch.isneginf(log_t[~src_mask]).all()


def test_log_sinkhorn_rows_exact_after_one_iteration():
    cost = torch.rand(2, 6, 9, dtype=torch.float64)
    a = torch.full((2, 6), 1 / 6, dtype=torch.float64)
    b = torch.full((2, 9), 1 / 9, dtype=torch.float64)
    T = log_sinkhorn(cost, a, b, eps=0.1, iters=1).exp()
    torch.testing.assert_close(T.sum(2), a, rtol=1e-12, atol=0)


def test_log_sinkhorn_small_eps_float32_is_finite_where_exp_domain_fails():
    g = torch.Generator().manual_seed(3)
    cost = (torch.rand(2, 30, 20, generator=g) * 2).requires_grad_()
    a = torch.full((2, 30), 1 / 30)
    b = torch.full((2, 20), 1 / 20)
    log_t = log_sinkhorn(cost, a, b, eps=1e-3, iters=50)
    assert torch.isfinite(log_t).all()
    T = log_t.exp()
    torch.testing.assert_close(T.sum(2), a, rtol=1e-4, atol=0)
    (T * torch.randn(T.shape, generator=g)).sum().backward()
    assert torch.isfinite(cost.grad).all() and cost.grad.abs().sum() > 0
    # the exp-domain version of the same computation underflows (0 / 0 = NaN)
    assert not torch.isfinite(naive_sinkhorn(cost.detach(), a, b, 1e-3, 50)).all()


def test_log_sinkhorn_empty_side_gives_zero_plan_and_finite_gradient():
    cost = torch.rand(2, 4, 3, dtype=torch.float64, requires_grad=True)
    a = torch.tensor([[0.25] * 4, [0.0] * 4], dtype=torch.float64)  # element 1: no source
    b = torch.tensor([[0.0] * 3, [1 / 3] * 3], dtype=torch.float64)  # element 0: no target
    T = log_sinkhorn(cost, a, b, eps=0.1, iters=5).exp()
    assert (T == 0).all()
    T.sum().backward()
    assert torch.isfinite(cost.grad).all()


def test_log_sinkhorn_gradcheck():
    g = torch.Generator().manual_seed(4)
    cost = torch.rand(2, 4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    eps = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    # with zero-mass points (their weights are a fixed mask: no gradient through "> 0")
    a = torch.tensor([[0.5, 0.5, 0.0, 0.0], [0.25] * 4], dtype=torch.float64)
    b = torch.tensor([[0.3, 0.0, 0.7], [0.2, 0.3, 0.5]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda c, e: log_sinkhorn(c, a, b, e, 4).exp(), (cost, eps))
    # all points with mass: log T itself, and the gradient w.r.t. the marginals
    a = torch.rand(2, 4, generator=g, dtype=torch.float64).add(0.5).requires_grad_()
    b = torch.rand(2, 3, generator=g, dtype=torch.float64).add(0.5).requires_grad_()
    assert torch.autograd.gradcheck(lambda c, a_, b_: log_sinkhorn(c, a_, b_, 0.3, 4), (cost, a, b))


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (dict(cost=torch.rand(4, 3)), ValueError, r"cost must have shape \(B, n, m\)"),
        (dict(cost=torch.ones(1, 4, 3, dtype=torch.long)), TypeError, "cost must be a floating"),
        (dict(src_weight=torch.rand(1, 5)), ValueError, r"src_weight must have shape \(B, n\) = \(1, 4\)"),
        (dict(tgt_weight=torch.rand(2, 3)), ValueError, r"tgt_weight must have shape \(B, m\) = \(1, 3\)"),
        (dict(src_weight=torch.ones(1, 4, dtype=torch.bool)), TypeError, "src_weight must be a floating"),
        (dict(tgt_weight=torch.rand(1, 3, dtype=torch.float64)), TypeError, "tgt_weight must have dtype torch.float32"),
        (dict(eps=0.0), ValueError, "eps must be positive"),
        (dict(eps="0.1"), TypeError, "eps must be"),
        (dict(eps=torch.ones(2)), ValueError, "eps must be"),
        (dict(iters=0), ValueError, "iters must be >= 1"),
        (dict(iters=2.0), TypeError, "iters must be an int"),
    ],
)
def test_log_sinkhorn_bad_input(kwargs, error, match):
    args = dict(cost=torch.rand(1, 4, 3), src_weight=torch.rand(1, 4), tgt_weight=torch.rand(1, 3), eps=0.1, iters=3)
    args.update(kwargs)
    with pytest.raises(error, match=match):
        log_sinkhorn(**args)


# --------------------------------------------------------------------------- #
# FeatureOT
# --------------------------------------------------------------------------- #
def test_feature_ot_matches_naive_reference():
    inp = random_inputs(B=3, n=8, m=6)
    ot = FeatureOT(6, 4, eps=0.1, iters=25).double()
    me, T = ot(**inp, return_transport=True)
    torch.testing.assert_close(me, naive_feature_ot(**inp, eps=0.1, iters=25), rtol=1e-9, atol=1e-12)
    assert me.shape == (3, 8, ot.out_channels) and ot.out_channels == 4 + 4 + 3
    # SF and FE_trans as functions of the returned plan
    has = inp["src_mask"]
    row = T / T.sum(2, keepdim=True).clamp_min(1e-300)
    col = T / T.sum(1, keepdim=True).clamp_min(1e-300)
    sf = (row @ inp["tgt_xyz"] - inp["src_xyz"]) * has[..., None]
    fe_trans = row @ (col.transpose(1, 2) @ inp["fe"])
    torch.testing.assert_close(me[..., -3:], sf)
    torch.testing.assert_close(me[..., 4:8], fe_trans)


def test_feature_ot_permutation_plan():
    g = torch.Generator().manual_seed(5)
    B, n, C, D = 2, 10, 16, 5
    src_feat = torch.randn(B, n, C, generator=g)
    perm = torch.stack([torch.randperm(n, generator=g) for _ in range(B)])  # target pi(i) matches source i
    tgt_feat = torch.empty_like(src_feat)
    tgt_feat.scatter_(1, perm[..., None].expand(-1, -1, C), src_feat)
    src_xyz, tgt_xyz = torch.randn(B, n, 3, generator=g), torch.randn(B, n, 3, generator=g)
    fe = torch.randn(B, n, D, generator=g)
    mask = torch.ones(B, n, dtype=torch.bool)
    ot = FeatureOT(C, D, eps=0.01, iters=50)
    me, T = ot(src_xyz, src_feat, tgt_xyz, tgt_feat, fe, mask, mask, return_transport=True)
    P = torch.zeros(B, n, n).scatter_(2, perm[..., None], 1.0) / n
    torch.testing.assert_close(T, P, atol=1e-4, rtol=0)
    matched = torch.gather(tgt_xyz, 1, perm[..., None].expand(-1, -1, 3))
    torch.testing.assert_close(me[..., :D], fe)
    torch.testing.assert_close(me[..., D : 2 * D], fe, atol=1e-3, rtol=0)  # round trip
    torch.testing.assert_close(me[..., -3:], matched - src_xyz, atol=1e-3, rtol=0)


def test_feature_ot_invalid_points_change_nothing_and_are_zero():
    inp = random_inputs(B=2, n=9, m=7, dtype=torch.float32, seed=6)
    ot = FeatureOT(6, 4, eps=0.05, iters=20, feature_proj=True)
    me, T = ot(**inp, return_transport=True)
    s, t = inp["src_mask"], inp["tgt_mask"]
    assert (~s).any() and (~t).any()
    assert (me[~s] == 0).all()
    assert (T[~s] == 0).all() and (T.transpose(1, 2)[~t] == 0).all()

    junk = {k: v.clone() for k, v in inp.items()}
    for key, mask in (("src_xyz", s), ("src_feat", s), ("fe", s), ("tgt_xyz", t), ("tgt_feat", t)):
        junk[key][~mask] = float("nan")
    me2, T2 = ot(**junk, return_transport=True)
    torch.testing.assert_close(me2, me, rtol=0, atol=0)
    torch.testing.assert_close(T2, T, rtol=0, atol=0)

    leaves = {k: inp[k].clone().requires_grad_() for k in ("src_xyz", "src_feat", "tgt_xyz", "tgt_feat", "fe")}
    ot(**{**inp, **leaves}).square().sum().backward()
    for key, mask in (("src_xyz", s), ("src_feat", s), ("fe", s), ("tgt_xyz", t), ("tgt_feat", t)):
        grad = leaves[key].grad
        assert torch.isfinite(grad).all() and (grad[~mask] == 0).all(), key


def test_feature_ot_empty_target_or_source_is_finite_zero():
    inp = random_inputs(B=3, n=6, m=5, dtype=torch.float32, seed=7)
    inp["tgt_mask"][0] = False  # element 0: no target
    inp["src_mask"][1] = False  # element 1: no source
    leaves = {k: inp[k].clone().requires_grad_() for k in ("src_xyz", "src_feat", "tgt_xyz", "tgt_feat", "fe")}
    ot = FeatureOT(6, 4, eps=1e-3, iters=10)
    me, T = ot(**{**inp, **leaves}, return_transport=True)
    assert torch.isfinite(me).all() and torch.isfinite(T).all()
    assert (T[:2] == 0).all()
    s0 = inp["src_mask"][0]
    torch.testing.assert_close(me[0, :, :4], inp["fe"][0] * s0[:, None])  # FE passed through
    assert (me[0, :, 4:] == 0).all()  # no FE_trans, no SF without targets
    assert (me[1] == 0).all()
    assert T[2].sum() > 0.99
    me.sum().backward()
    assert all(torch.isfinite(v.grad).all() for v in leaves.values())


def test_feature_ot_small_eps_float32_finite_outputs_and_gradients():
    inp = random_inputs(B=2, n=40, m=30, C=8, D=4, dtype=torch.float32, seed=8)
    leaves = {k: inp[k].clone().requires_grad_() for k in ("src_xyz", "src_feat", "tgt_xyz", "tgt_feat", "fe")}
    ot = FeatureOT(8, 4, eps=1e-3, iters=50, feature_proj=True, learn_eps=True)
    me, T = ot(**{**inp, **leaves}, return_transport=True)
    assert torch.isfinite(me).all() and torch.isfinite(T).all()
    torch.testing.assert_close(T.sum(2), uniform_weights(inp["src_mask"], torch.float32), rtol=1e-4, atol=0)
    me.square().sum().backward()
    grads = [v.grad for v in leaves.values()] + [p.grad for p in ot.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize(
    ("use_fe_trans", "use_sf", "width"), [(True, True, 11), (False, True, 7), (True, False, 8), (False, False, 4)]
)
def test_feature_ot_toggles_width_and_content(use_fe_trans, use_sf, width):
    inp = random_inputs(seed=9)
    full = FeatureOT(6, 4, eps=0.1, iters=10).double()(**inp)
    ot = FeatureOT(6, 4, eps=0.1, iters=10, use_fe_trans=use_fe_trans, use_sf=use_sf).double()
    me = ot(**inp)
    assert ot.out_channels == width and me.shape[-1] == width
    parts = [full[..., :4]] + [full[..., 4:8]] * use_fe_trans + [full[..., 8:]] * use_sf
    torch.testing.assert_close(me, torch.cat(parts, dim=-1), rtol=0, atol=0)


def test_feature_ot_gradcheck():
    inp = random_inputs(B=2, n=4, m=3, C=3, D=2, seed=10)
    ot = FeatureOT(3, 2, eps=0.2, iters=5, feature_proj=True).double()
    names = ("src_xyz", "src_feat", "tgt_xyz", "tgt_feat", "fe")
    leaves = tuple(inp[k].clone().requires_grad_() for k in names)

    def fn(*xs):
        return ot(*xs[:4], xs[4], inp["src_mask"], inp["tgt_mask"])

    assert torch.autograd.gradcheck(fn, leaves)


def test_feature_ot_learnable_eps_and_projection():
    ot = FeatureOT(6, 4, eps=0.05, learn_eps=True, feature_proj=True, proj_channels=3)
    assert isinstance(ot.eps, torch.Tensor) and float(ot.eps.detach()) == pytest.approx(0.05)
    assert {n for n, _ in ot.named_parameters()} == {"log_eps", "proj.weight"}
    assert ot.proj.weight.shape == (3, 6)
    assert FeatureOT().eps == 0.03 and FeatureOT().iters == 50 and list(FeatureOT().parameters()) == []
    inp = random_inputs(dtype=torch.float32, seed=11)
    ot(**inp).sum().backward()
    assert ot.log_eps.grad is not None and ot.log_eps.grad != 0


def test_feature_ot_follows_input_dtype():
    ot = FeatureOT(6, 4, learn_eps=True)
    for dtype in (torch.float32, torch.float64):
        me, T = ot.to(dtype)(**random_inputs(dtype=dtype), return_transport=True)
        assert me.dtype == dtype and T.dtype == dtype


def _bad(key, value):
    inp = random_inputs(B=2, n=5, m=4, C=6, D=4, dtype=torch.float32)
    inp[key] = value
    return inp


@pytest.mark.parametrize(
    ("inp", "error", "match"),
    [
        (_bad("src_xyz", torch.rand(2, 5)), ValueError, r"src_xyz must have shape \(B, n, 3\)"),
        (_bad("src_xyz", torch.rand(2, 5, 4)), ValueError, r"src_xyz must have shape \(B, n, 3\) = \(2, 5, 3\)"),
        (_bad("tgt_xyz", torch.rand(3, 4, 3)), ValueError, r"tgt_xyz must have shape \(B, m, 3\) = \(2, 4, 3\)"),
        (_bad("src_feat", torch.rand(2, 5, 7)), ValueError, r"src_feat must have shape \(B, n, C\) = \(2, 5, 6\)"),
        (_bad("tgt_feat", torch.rand(2, 5, 6)), ValueError, r"tgt_feat must have shape \(B, m, C\) = \(2, 4, 6\)"),
        (_bad("fe", torch.rand(2, 4, 4)), ValueError, r"fe must have shape \(B, n, D\) = \(2, 5, 4\)"),
        (_bad("src_feat", torch.ones(2, 5, 6, dtype=torch.int64)), TypeError, "src_feat must be a floating"),
        (_bad("tgt_xyz", [[0.0, 0.0, 0.0]]), TypeError, "tgt_xyz must be a torch.Tensor"),
        (_bad("src_mask", torch.ones(2, 5)), TypeError,
         r"src_mask must be a torch.bool validity mask of shape \(B, n\)"),
        (_bad("tgt_mask", torch.ones(2, 5, dtype=torch.bool)), ValueError,
         r"tgt_mask must have shape \(B, m\) = \(2, 4\)"),
    ],
)
def test_feature_ot_bad_input(inp, error, match):
    with pytest.raises(error, match=match):
        FeatureOT(6, 4, iters=2)(**inp)


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        (dict(eps=-1.0), ValueError),
        (dict(eps=float("inf")), ValueError),
        (dict(iters=0), ValueError),
        (dict(iters=True), TypeError),
        (dict(feat_channels=0), ValueError),
        (dict(embed_channels=2.5), ValueError),
        (dict(proj_channels=8), ValueError),  # without feature_proj=True
        (dict(feature_proj=True, proj_channels=0), ValueError),
    ],
)
def test_feature_ot_bad_constructor(kwargs, error):
    with pytest.raises(error):
        FeatureOT(**kwargs)


def test_feature_ot_promotes_mixed_and_reduced_precision_inputs():
    """Mixed float32 / float64 inputs run in float64; bf16 (autocast) features run in float32."""
    torch.manual_seed(0)
    ot = FeatureOT(6, 4, iters=20)
    x = random_inputs(B=1, n=5, m=4, C=6, D=4, dtype=torch.float32)
    ref = ot(**{k: (v.double() if v.is_floating_point() else v) for k, v in x.items()})
    mixed = ot(**{**x, "fe": x["fe"].double()})
    assert mixed.dtype == torch.float64 and torch.allclose(mixed, ref, atol=1e-6)
    half = ot(**{**x, "src_feat": x["src_feat"].bfloat16(), "tgt_feat": x["tgt_feat"].bfloat16()})
    assert half.dtype == torch.float32 and torch.isfinite(half).all()
    assert torch.allclose(half, ref.float(), atol=0.05)
