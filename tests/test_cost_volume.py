"""Tests for lidarreg.layers.cost_volume (Table 11 (c), (d)) and AllToAllGathering's k option (Table 11 (b))."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lidarreg.layers.bat import AllToAllGathering, BATOutput, BijectiveAssociation, neighbor_mean_features
from lidarreg.layers.association import ASSOCIATIONS, create_association
from lidarreg.layers.cost_volume import FlowEmbedding3DFlow, PWCLOCostVolume

DT = torch.float64
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


# --------------------------------------------------------------------------- #
# inputs
# --------------------------------------------------------------------------- #
def frames(B=2, h=2, w=4, C=5, p=0.7, seed=0, scale=3.0):
    """``(feat (B,h,w,C), xyz (B,h,w,3), mask (B,h,w))`` in float64, one valid token at least."""
    g = torch.Generator().manual_seed(seed)
    feat = torch.randn(B, h, w, C, dtype=DT, generator=g)
    xyz = scale * torch.randn(B, h, w, 3, dtype=DT, generator=g)
    mask = torch.rand(B, h, w, generator=g) < p
    mask[:, 0, 0] = True
    return feat, xyz, mask


def garbage(feat, xyz, mask, seed=9):
    """The same frame with NaN / huge values at every invalid token."""
    g = torch.Generator().manual_seed(seed)
    inv = ~mask[..., None]
    f = torch.where(inv, 1e6 * torch.randn(feat.shape, dtype=feat.dtype, generator=g), feat)
    f[..., 0] = torch.where(mask, f[..., 0], torch.full_like(f[..., 0], float("nan")))
    x = torch.where(inv, torch.full_like(xyz, float("nan")), xyz)
    return f, x, mask


def make_pwclo(C=5, **kw) -> PWCLOCostVolume:
    torch.manual_seed(0)
    kw = {"k_target": 3, "k_source": 3, "mlp1": (7, 6), "mlp2": (5, 6), **kw}
    return PWCLOCostVolume(C, **kw).to(DT)


def make_3dflow(C=5, **kw) -> FlowEmbedding3DFlow:
    torch.manual_seed(0)
    kw = {"k_source": 3, "mlp1": (7, 6), "mlp2": (5, 6), **kw}
    return FlowEmbedding3DFlow(C, **kw).to(DT)


def flat(feat, xyz, mask):
    B = feat.shape[0]
    return feat.reshape(B, -1, feat.shape[-1]), xyz.reshape(B, -1, 3), mask.reshape(B, -1)


# --------------------------------------------------------------------------- #
# naive references (loops over tokens, the modules' own layers on concatenations)
# --------------------------------------------------------------------------- #
def nearest(x, cands, pts, k, max_dist=None):
    """The k nearest of ``cands`` (indices) to ``x``, ties to the lower index, within max_dist."""
    order = sorted((float(((pts[j] - x) ** 2).sum()), j) for j in cands)
    if max_dist is not None:
        order = [(d, j) for d, j in order if d <= max_dist**2]
    return [j for _, j in order[:k]]


def pos_enc(x, y):
    d = y - x
    return torch.cat([x, y, d, d.norm().reshape(1)])


def naive_patch_to_patch(mod, xs, fs, sm, cost):
    """PWCLO-Net's patch-to-patch stage by loops."""
    B, n, _ = xs.shape
    fe = torch.zeros(B, n, mod.out_dim, dtype=xs.dtype)
    for b in range(B):
        valid = [j for j in range(n) if sm[b, j]]
        for i in valid:
            nb = nearest(xs[b, i], valid, xs[b], mod.k_source, mod.max_dist_source)
            assert nb[0] == i or float(((xs[b, nb[0]] - xs[b, i]) ** 2).sum()) == 0
            logits = torch.stack([
                mod.attn_b(torch.cat([mod.enc_b(pos_enc(xs[b, i], xs[b, j])), fs[b, i], cost[b, j]])) for j in nb
            ])
            w = torch.softmax(logits, 0)
            fe[b, i] = (w * torch.stack([cost[b, j] for j in nb])).sum(0)
    return fe


def naive_pwclo(mod: PWCLOCostVolume, S, T):
    fs, xs, sm = flat(*S)
    ft, xt, tm = flat(*T)
    B, n, _ = xs.shape
    cost = torch.zeros(B, n, mod.out_dim, dtype=xs.dtype)
    for b in range(B):
        tv = [j for j in range(xt.shape[1]) if tm[b, j]]
        for i in range(n):
            if not sm[b, i] or not tv:
                continue
            nb = nearest(xs[b, i], tv, xt[b], mod.k_target)
            hs, logits = [], []
            for j in nb:
                e = pos_enc(xs[b, i], xt[b, j])
                h = mod.mlp1(torch.cat([e, fs[b, i], ft[b, j]]))
                hs.append(h)
                logits.append(mod.attn_a(torch.cat([mod.enc_a(e), h])))
            w = torch.softmax(torch.stack(logits), 0)
            cost[b, i] = (w * torch.stack(hs)).sum(0)
    return naive_patch_to_patch(mod, xs, fs, sm, cost)


def standardize(f, eps):
    return (f - f.mean()) / torch.sqrt(((f - f.mean()) ** 2).mean() + eps)


def naive_3dflow(mod: FlowEmbedding3DFlow, S, T):
    fs, xs, sm = flat(*S)
    ft, xt, tm = flat(*T)
    B, n, C = fs.shape
    m = ft.shape[1]
    cost = torch.zeros(B, n, mod.out_dim, dtype=xs.dtype)
    for b in range(B):
        sv = [i for i in range(n) if sm[b, i]]
        tv = [j for j in range(m) if tm[b, j]]
        fn = {i: standardize(fs[b, i], mod.eps) for i in sv}
        gn = {j: standardize(ft[b, j], mod.eps) for j in tv}
        # backward: every valid target against every valid source, max per channel
        R = {j: mod.reverse_enc(torch.stack([fn[i] * gn[j] for i in sv]).amax(0)) for j in tv}
        for i in sv:
            if not tv:
                continue
            hs, logits = [], []
            for j in tv:  # all to all
                e = pos_enc(xs[b, i], xt[b, j])
                h = mod.mlp1(torch.cat([e, fn[i], gn[j], R[j]]))
                hs.append(h)
                logits.append(mod.attn_a(torch.cat([mod.enc_a(e), h])))
            w = torch.softmax(torch.stack(logits), 0)
            cost[b, i] = (w * torch.stack(hs)).sum(0)
    return naive_patch_to_patch(mod, xs, fs, sm, cost)


def cos(a, b):
    return (a @ b) / (a.norm() * b.norm()) if a.norm() > 0 and b.norm() > 0 else a.new_zeros(())


def naive_gather_topk(g: AllToAllGathering, sx, sf, sm, tx, tf, tm, k):
    """Eq. 8-11 by loops, restricted to the k nearest valid targets of each source."""
    B, n, _ = sx.shape
    ns = neighbor_mean_features(sx, sf, sm, g.neighbor_k)
    nt = neighbor_mean_features(tx, tf, tm, g.neighbor_k)
    fe = torch.zeros(B, n, g.out_dim, dtype=sx.dtype)
    for b in range(B):
        tv = [j for j in range(tx.shape[1]) if tm[b, j]]
        for i in range(n):
            if not sm[b, i] or not tv:
                continue
            Ls, logits = [], []
            for j in nearest(sx[b, i], tv, tx[b], k):
                x, y = sx[b, i], tx[b, j]
                r = torch.cat([x, y, x - y, (x - y).norm().reshape(1)])
                L = g.mlp1(torch.cat([sf[b, i], tf[b, j], r, cos(ns[b, i], nt[b, j]).reshape(1),
                                      cos(sf[b, i], tf[b, j]).reshape(1)]))
                Ls.append(L)
                logits.append(g.mlp2(L))
            fe[b, i] = (torch.stack(Ls) * torch.softmax(torch.stack(logits), 0)).sum(0)
    return fe


# --------------------------------------------------------------------------- #
# values
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("kw", [{}, {"k_target": 20}, {"k_source": 1}, {"max_dist_source": 2.5}])
def test_pwclo_matches_naive(kw):
    mod = make_pwclo(**kw)
    S, T = frames(seed=1), frames(h=3, w=3, seed=2)  # the target may have another (h, w)
    with torch.no_grad():
        out = mod(*S, *T)
        want = naive_pwclo(mod, S, T)
    torch.testing.assert_close(out.fe, want, atol=1e-12, rtol=1e-10)
    sm = S[2].reshape(2, -1)
    assert out.fe.shape == (2, 8, 6) and (out.fe[~sm] == 0).all() and (out.fe[sm].abs().sum(-1) > 0).all()


@pytest.mark.parametrize("kw", [{}, {"k_source": 1}, {"max_dist_source": 2.5}, {"chunk_size": 1}])
def test_3dflow_matches_naive(kw):
    mod = make_3dflow(**kw)
    S, T = frames(seed=3), frames(h=3, w=3, seed=4)
    with torch.no_grad():
        out = mod(*S, *T)
        want = naive_3dflow(mod, S, T)
    torch.testing.assert_close(out.fe, want, atol=1e-12, rtol=1e-10)
    sm = S[2].reshape(2, -1)
    assert (out.fe[~sm] == 0).all() and (out.fe[sm].abs().sum(-1) > 0).all()


def test_backward_reliability_closed_form():
    mod = make_3dflow()
    fs, _, sm = flat(*frames(seed=5))
    ft, _, tm = flat(*frames(seed=6))
    fs_n, ft_n = mod.standardize(fs, sm), mod.standardize(ft, tm)
    prod = fs_n[:, :, None, :] * ft_n[:, None, :, :]  # (B, n, m, C)
    want = prod.masked_fill(~sm[:, :, None, None], -math.inf).amax(1) * tm[..., None]
    got = mod.backward_reliability(fs_n, sm, ft_n, tm)
    assert torch.equal(got, want)
    # the standardisation: zero mean, unit (biased) variance per valid token
    torch.testing.assert_close(fs_n[sm].mean(-1), torch.zeros(int(sm.sum()), dtype=DT), atol=1e-12, rtol=0)
    torch.testing.assert_close(fs_n[sm].var(-1, unbiased=False), torch.ones(int(sm.sum()), dtype=DT),
                               atol=1e-4, rtol=0)


def test_3dflow_is_all_to_all_and_pwclo_is_local():
    """Changing the target token farthest from every source changes every 3DFlow cost, no PWCLO one."""
    S = frames(B=1, h=2, w=4, p=1.0, seed=7, scale=1.0)
    feat, xyz, mask = frames(B=1, h=2, w=4, p=1.0, seed=8, scale=1.0)
    xyz = xyz.clone()
    xyz[0, 1, 3] = torch.tensor([50.0, 50.0, 50.0], dtype=DT)  # far from all sources
    feat2 = feat.clone()
    feat2[0, 1, 3] += 3.0 * torch.arange(5, dtype=DT)  # not a constant shift (standardised away)
    fs, xs, sm = flat(*S)
    xt, tm = xyz.reshape(1, -1, 3), mask.reshape(1, -1)
    for mod, changes in ((make_3dflow(), True), (make_pwclo(), False)):
        with torch.no_grad():
            a = mod.point_to_patch(xs, fs, sm, xt, feat.reshape(1, -1, 5), tm)
            b = mod.point_to_patch(xs, fs, sm, xt, feat2.reshape(1, -1, 5), tm)
        differs = (a - b).abs().amax(-1) > 1e-12  # (1, n)
        assert bool(differs.all()) if changes else not bool(differs.any())


# --------------------------------------------------------------------------- #
# AllToAllGathering's k option (Table 11 (b))
# --------------------------------------------------------------------------- #
def make_gather(k=None, C=5):
    torch.manual_seed(0)
    return AllToAllGathering(in_dim=C, mlp=(6, 5, 4), attn_mlp=(6, 4), neighbor_k=3, k=k).to(DT)


@pytest.mark.parametrize("k", [1, 3])
def test_gather_k_matches_naive_topk(k):
    g = make_gather(k)
    sf, sx, sm = flat(*frames(seed=10))
    tf, tx, tm = flat(*frames(h=3, w=4, seed=11))
    with torch.no_grad():
        got = g(sx, sf, sm, tx, tf, tm)
        want = naive_gather_topk(g, sx, sf, sm, tx, tf, tm, k)
    torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)
    assert (got[~sm] == 0).all() and got.abs().sum() > 0  # (a tiny ReLU MLP may zero a row)


def test_gather_k_at_least_m_equals_all_targets():
    sf, sx, sm = flat(*frames(seed=12))
    tf, tx, tm = flat(*frames(h=3, w=4, seed=13))
    full = make_gather(None)
    for k in (12, 100):  # m = 12 tokens (fewer valid)
        gk = make_gather(k)
        gk.load_state_dict(full.state_dict())
        with torch.no_grad():
            torch.testing.assert_close(gk(sx, sf, sm, tx, tf, tm), full(sx, sf, sm, tx, tf, tm),
                                       atol=1e-12, rtol=1e-10)
    # fewer than all: a different result
    gk = make_gather(2)
    gk.load_state_dict(full.state_dict())
    with torch.no_grad():
        assert not torch.allclose(gk(sx, sf, sm, tx, tf, tm), full(sx, sf, sm, tx, tf, tm))


def test_gather_k_chunking_checkpoint_and_bad_k():
    sf, sx, sm = flat(*frames(seed=14))
    tf, tx, tm = flat(*frames(seed=15))
    g = make_gather(3)
    g1 = make_gather(3)
    g1.chunk_size, g1.checkpoint = 1, True
    sf1, sf2 = sf.clone().requires_grad_(True), sf.clone().requires_grad_(True)
    a, b = g(sx, sf1, sm, tx, tf, tm), g1(sx, sf2, sm, tx, tf, tm)
    torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10)
    a.sum().backward()
    b.sum().backward()
    torch.testing.assert_close(sf1.grad, sf2.grad, atol=1e-12, rtol=1e-10)
    assert "k=3" in repr(g)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="k must be"):
            AllToAllGathering(in_dim=5, k=bad)


# --------------------------------------------------------------------------- #
# masks
# --------------------------------------------------------------------------- #
def modules():
    torch.manual_seed(0)
    return {"pwclo": make_pwclo(), "3dflow": make_3dflow(), "3dflow_chunk2": make_3dflow(chunk_size=2)}


@pytest.mark.parametrize("name", ["pwclo", "3dflow", "3dflow_chunk2", "gather_k"])
def test_invalid_tokens_never_influence_valid_outputs(name):
    S, T = frames(seed=20), frames(seed=21)
    Sg, Tg = garbage(*S, seed=1), garbage(*T, seed=2)
    if name == "gather_k":
        g = make_gather(3)

        def run(S_, T_):
            (fs, xs, sm), (ft, xt, tm) = flat(*S_), flat(*T_)
            return g(xs, fs, sm, xt, ft, tm)
    else:
        mod = modules()[name]

        def run(S_, T_):
            return mod(*S_, *T_).fe
    ref = run(S, T)
    f_s = Sg[0].clone().requires_grad_(True)
    x_s = Sg[1].clone().requires_grad_(True)
    f_t = Tg[0].clone().requires_grad_(True)
    x_t = Tg[1].clone().requires_grad_(True)
    got = run((f_s, x_s, S[2]), (f_t, x_t, T[2]))
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, ref, atol=1e-12, rtol=1e-12)
    sm = S[2].reshape(2, -1)
    assert (got[~sm] == 0).all()
    (got * torch.randn_like(got)).sum().backward()
    for t, m in ((f_s, S[2]), (x_s, S[2]), (f_t, T[2]), (x_t, T[2])):
        assert torch.isfinite(t.grad).all() and (t.grad[~m] == 0).all() and t.grad[m].abs().sum() > 0


@pytest.mark.parametrize("name", ["pwclo", "3dflow"])
def test_empty_targets_and_sources(name):
    mod = modules()[name]
    S, T = frames(seed=22), frames(seed=23)
    # batch element 0 has no valid target, element 1 is normal
    tm = T[2].clone()
    tm[0] = False
    f = S[0].clone().requires_grad_(True)
    out = mod(f, S[1], S[2], T[0], T[1], tm)
    assert torch.isfinite(out.fe).all() and (out.fe[0] == 0).all()
    assert (out.fe[1][out.fe_mask[1]].abs().sum(-1) > 0).all()
    out.fe.sum().backward()
    assert torch.isfinite(f.grad).all()
    # no valid target at all, no valid source at all
    none = torch.zeros_like(tm)
    for args in ((S[0], S[1], S[2], T[0], T[1], none), (S[0], S[1], none, T[0], T[1], T[2])):
        out = mod(*args)
        assert torch.isfinite(out.fe).all() and (out.fe == 0).all()


def test_mask_none_means_all_valid():
    mod = make_3dflow()
    (fs, xs, _), (ft, xt, _) = frames(seed=24), frames(seed=25)
    ones = torch.ones(fs.shape[:3], dtype=torch.bool)
    with torch.no_grad():
        assert torch.equal(mod(fs, xs, None, ft, xt, None).fe, mod(fs, xs, ones, ft, xt, ones).fe)


# --------------------------------------------------------------------------- #
# output, registry, errors
# --------------------------------------------------------------------------- #
def test_output_fields_are_bat_compatible():
    S, T = frames(C=8, seed=26), frames(C=8, seed=27)
    torch.manual_seed(0)
    outs = {}
    for name in ASSOCIATIONS:
        kw = {"depth": 1, "num_heads": 2, "window_size": 2, "drop_path": 0.0} if name == "bat" else {}
        mod = create_association(name, dim=8, **kw).to(DT).eval()
        with torch.no_grad():
            outs[name] = mod(*S, *T)
    for name, o in outs.items():
        assert isinstance(o, BATOutput), name
        assert o.fe.shape == (2, 8, 64) and torch.equal(o.fe_mask, S[2].reshape(2, -1))
        assert torch.equal(o.src_mask, S[2]) and torch.equal(o.tgt_mask, T[2])
        assert torch.equal(o.src_xyz, S[1] * S[2][..., None]) and torch.equal(o.tgt_xyz, T[1] * T[2][..., None])
        assert (o.fe[~o.fe_mask] == 0).all() and (o.fe[o.fe_mask].abs().sum(-1) > 0).all()
    for name in ("pwclo_cost_volume", "3dflow_cost_volume"):  # no cross attention: the input features
        assert torch.equal(outs[name].src, S[0] * S[2][..., None])
        assert torch.equal(outs[name].tgt, T[0] * T[2][..., None])
    assert not torch.equal(outs["bat"].src, S[0] * S[2][..., None])


def test_registry():
    assert ASSOCIATIONS == {"bat": BijectiveAssociation, "pwclo_cost_volume": PWCLOCostVolume,
                            "3dflow_cost_volume": FlowEmbedding3DFlow}
    with pytest.raises(ValueError, match="3dflow_cost_volume, bat, pwclo_cost_volume"):
        create_association("cost_volume")
    with pytest.raises(TypeError):
        create_association(None)
    m = create_association("pwclo_cost_volume", k_target=8)
    assert isinstance(m, PWCLOCostVolume) and m.k_target == 8 and m.out_dim == 64 and m.dim == 64


def test_defaults():
    p, f = PWCLOCostVolume(), FlowEmbedding3DFlow()
    assert (p.k_target, p.k_source, p.max_dist_source, p.widths, p.attn_widths) == (16, 4, None, (128, 64, 64),
                                                                                     (128, 64))
    assert (f.k_source, f.widths, f.attn_widths) == (4, (128, 64, 64), (128, 64))
    assert f.mlp1[0].in_features == 10 + 3 * 64 and p.mlp1[0].in_features == 10 + 2 * 64
    assert f.reverse_enc[0].in_features == f.reverse_enc[0].out_features == 64


def test_bad_inputs():
    mod = make_pwclo()
    S, T = frames(), frames()
    with pytest.raises(ValueError, match="src_feat"):
        mod(S[0][..., :3], S[1], S[2], *T)
    with pytest.raises(ValueError, match="tgt_xyz"):
        mod(*S, T[0], T[1][:, :1], T[2])
    with pytest.raises(ValueError, match="tgt_feat"):
        mod(*S, T[0][:1], T[1][:1], T[2][:1])
    with pytest.raises(TypeError, match="src_mask"):
        mod(S[0], S[1], S[2].float(), *T)
    for bad in (dict(mlp2=(5, 4)), dict(k_source=0), dict(max_dist_source=-1.0), dict(dim=0)):
        with pytest.raises(ValueError):
            PWCLOCostVolume(**{"dim": 5, **bad})
    for bad in (dict(chunk_size=0), dict(eps=0.0), dict(memory_budget=0)):
        with pytest.raises(ValueError):
            FlowEmbedding3DFlow(**bad)


def test_3dflow_chunking_and_checkpoint_do_not_change_values_or_grads():
    S, T = frames(seed=30), frames(seed=31)
    a, b = make_3dflow(), make_3dflow(chunk_size=3, checkpoint=True)
    fa, fb = S[0].clone().requires_grad_(True), S[0].clone().requires_grad_(True)
    oa, ob = a(fa, S[1], S[2], *T).fe, b(fb, S[1], S[2], *T).fe
    torch.testing.assert_close(oa, ob, atol=1e-12, rtol=1e-10)
    oa.sum().backward()
    ob.sum().backward()
    torch.testing.assert_close(fa.grad, fb.grad, atol=1e-12, rtol=1e-10)
    for (n1, p1), (_, p2) in zip(a.named_parameters(), b.named_parameters()):
        torch.testing.assert_close(p1.grad, p2.grad, atol=1e-12, rtol=1e-10, msg=n1)
    # the automatic chunk honours the budget
    small = make_3dflow(memory_budget=1)
    assert small.auto_chunk_size(2, 100, 8) == 1
    assert make_3dflow().auto_chunk_size(1, 112, 4) >= 112


# --------------------------------------------------------------------------- #
# real KITTI coarse level
# --------------------------------------------------------------------------- #
@pytest.mark.real_data
def test_real_kitti_coarse_level_forward_backward():
    paths = [DATA / "kitti_hdl64_6frames" / f"{i:06d}.bin" for i in (0, 1)]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        pytest.skip(f"real data not found: {', '.join(missing)} (../shared/data beside the project root)")
    import lidarreg
    from lidarreg.backbones import create_backbone

    proj = lidarreg.RangeProjection("hdl64")
    imgs = [proj(np.fromfile(p, dtype=np.float32).reshape(-1, 4)) for p in paths]
    torch.manual_seed(0)
    backbone = create_backbone("point_swin").eval()  # eval: no stochastic depth
    levels = [backbone(img.xyz, img.mask)[3] for img in imgs]
    S, T = levels
    assert S.xyz.shape[1:3] == (4, 28) and S.mask.float().mean() > 0.5
    for name in ("pwclo_cost_volume", "3dflow_cost_volume"):
        backbone.zero_grad()
        torch.manual_seed(1)
        mod = create_association(name)
        out = mod(S.feat, S.xyz, S.mask, T.feat, T.xyz, T.mask)
        assert out.fe.shape == (1, 112, 64)
        fm = out.fe_mask
        assert torch.isfinite(out.fe).all() and (out.fe[~fm] == 0).all() and (out.fe[fm].abs().sum(-1) > 0).all()
        (out.fe * torch.randn_like(out.fe)).sum().backward(retain_graph=True)
        for pname, p in list(mod.named_parameters()) + list(backbone.named_parameters()):
            assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, (name, pname)
