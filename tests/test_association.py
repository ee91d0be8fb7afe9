"""Tests for lidarreg.layers.bat: AllToAllGathering and BijectiveAssociation (Sec. 3.5)."""

from __future__ import annotations

import pytest
import torch

from lidarreg.layers.bat import AllToAllGathering, BATOutput, BijectiveAssociation, neighbor_mean_features

DT = torch.float64


def tokens(B=2, n=7, C=4, p=0.7, seed=0):
    g = torch.Generator().manual_seed(seed)
    xyz = 3 * torch.randn(B, n, 3, dtype=DT, generator=g)
    feat = torch.randn(B, n, C, dtype=DT, generator=g)
    mask = torch.rand(B, n, generator=g) < p
    mask[:, 0] = True
    return xyz, feat, mask


def make_gather(C=4, **kw) -> AllToAllGathering:
    torch.manual_seed(0)
    return AllToAllGathering(in_dim=C, mlp=(6, 5, 4), attn_mlp=(6, 4), neighbor_k=3, **kw).to(DT)


# --------------------------------------------------------------------------- #
# naive references
# --------------------------------------------------------------------------- #
def naive_neighbor_mean(xyz, feat, mask, k):
    B, n, _ = xyz.shape
    out = torch.zeros_like(feat)
    for b in range(B):
        for i in range(n):
            if not mask[b, i]:
                continue
            cand = sorted((float(((xyz[b, i] - xyz[b, j]) ** 2).sum()), j) for j in range(n) if mask[b, j])[:k]
            out[b, i] = torch.stack([feat[b, j] for _, j in cand]).mean(0)
    return out


def cos(a, b):
    return (a @ b) / max(float(a.norm() * b.norm()), 1e-300) if a.norm() > 0 and b.norm() > 0 else a.new_zeros(())


def naive_gather(g: AllToAllGathering, sx, sf, sm, tx, tf, tm):
    """Double loop over (i, j): Eq. 8-11 with the module's own MLPs on the concatenation."""
    B, n, _ = sx.shape
    m = tx.shape[1]
    ns = naive_neighbor_mean(sx, sf, sm, g.neighbor_k)
    nt = naive_neighbor_mean(tx, tf, tm, g.neighbor_k)
    fe = torch.zeros(B, n, g.out_dim, dtype=sx.dtype)
    for b in range(B):
        for i in range(n):
            if not sm[b, i]:
                continue
            Ls, logits = [], []
            for j in range(m):
                if not tm[b, j]:
                    continue
                x, y = sx[b, i], tx[b, j]
                r = torch.cat([x, y, x - y, (x - y).norm().reshape(1)])
                s = cos(sf[b, i], tf[b, j]).reshape(1)
                nn_ = cos(ns[b, i], nt[b, j]).reshape(1)
                L = g.mlp1(torch.cat([sf[b, i], tf[b, j], r, nn_, s]))
                Ls.append(L)
                logits.append(g.mlp2(L))
            if not Ls:
                continue
            w = torch.softmax(torch.stack(logits), dim=0)  # per channel, over the valid targets
            fe[b, i] = (torch.stack(Ls) * w).sum(0)
    return fe


# --------------------------------------------------------------------------- #
# all-to-all gathering
# --------------------------------------------------------------------------- #
def test_neighbor_mean_matches_naive():
    xyz, feat, mask = tokens(n=12)
    for k in (1, 3, 20):
        got = neighbor_mean_features(xyz, feat, mask, k)
        torch.testing.assert_close(got, naive_neighbor_mean(xyz, feat, mask, k))
    # k=1: itself
    torch.testing.assert_close(neighbor_mean_features(xyz, feat, mask, 1), feat * mask[..., None])


def test_gather_matches_naive_double_loop():
    g = make_gather()
    src = tokens(n=6, seed=1)
    tgt = tokens(n=8, seed=2)
    with torch.no_grad():
        got = g(*src, *tgt)
        want = naive_gather(g, *src, *tgt)
    torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)
    assert got.shape == (2, 6, 4) and (got[~src[2]] == 0).all() and (got[src[2]] != 0).any()


def test_gather_literal_eq12_without_attention_mlp():
    torch.manual_seed(0)
    g = AllToAllGathering(in_dim=4, mlp=(6, 5), attn_mlp=(), neighbor_k=2).to(DT)
    assert isinstance(g.mlp2, torch.nn.Identity)
    src, tgt = tokens(n=5, seed=3), tokens(n=6, seed=4)
    with torch.no_grad():
        torch.testing.assert_close(g(*src, *tgt), naive_gather(g, *src, *tgt), atol=1e-12, rtol=1e-10)


def test_gather_defaults():
    g = AllToAllGathering()
    lin1 = [m for m in g.mlp1 if isinstance(m, torch.nn.Linear)]
    lin2 = [m for m in g.mlp2 if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in lin1] == [128, 64, 64] and lin1[0].in_features == 2 * 64 + 12
    assert [m.out_features for m in lin2] == [128, 64]
    assert g.neighbor_k == 8 and g.out_dim == 64


def test_chunked_equals_unchunked_values_and_grads():
    src, tgt = tokens(n=11, seed=5), tokens(n=9, seed=6)
    results = []
    for kw in (dict(chunk_size=100), dict(chunk_size=1), dict(chunk_size=4), dict(memory_budget=2000),
               dict(chunk_size=3, checkpoint=True)):
        g = make_gather(**kw)
        f = src[1].clone().requires_grad_(True)
        out = g(src[0], f, src[2], *tgt)
        out.pow(2).sum().backward()
        results.append((out.detach(), f.grad, [p.grad for p in g.parameters()]))
    assert make_gather(memory_budget=2000).auto_chunk_size(2, 9, 8) < 11  # really chunks
    ref = results[0]
    for out, fg, pg in results[1:]:
        torch.testing.assert_close(out, ref[0], atol=1e-12, rtol=1e-12)
        torch.testing.assert_close(fg, ref[1], atol=1e-12, rtol=1e-12)
        for a, b in zip(pg, ref[2]):
            torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)


def test_every_target_is_used():
    g = make_gather()
    sx, sf, sm = tokens(B=1, n=5, seed=7)
    tx, tf, tm = tokens(B=1, n=30, p=1.0, seed=8)
    with torch.no_grad():
        base = g(sx, sf, sm, tx, tf, tm)
        # the target farthest from every valid source, moved / re-featured
        far = int(torch.cdist(sx[0][sm[0]], tx[0]).min(0).values.argmax())
        tf2 = tf.clone()
        tf2[0, far] += torch.randn(4, dtype=DT)
        tx2 = tx.clone()
        tx2[0, far] *= 1.5
        for args in ((tx, tf2), (tx2, tf)):
            out = g(sx, sf, sm, args[0], args[1], tm)
            assert ((out - base).abs()[0][sm[0]].amax(-1) > 1e-9).all()  # every valid source changed


def test_invalid_tokens_are_ignored_and_no_target_gives_zero():
    g = make_gather()
    sx, sf, sm = tokens(n=6, seed=9)
    tx, tf, tm = tokens(n=7, seed=10)
    gen = torch.Generator().manual_seed(0)

    def scramble(x, m):
        y = x.clone()
        y[~m] = 50 * torch.randn(y[~m].shape, dtype=DT, generator=gen)
        return y

    with torch.no_grad():
        a = g(sx, sf, sm, tx, tf, tm)
        b = g(scramble(sx, sm), scramble(sf, sm), sm, scramble(tx, tm), scramble(tf, tm), tm)
    assert torch.equal(a, b)
    # no valid target: fe = 0, finite gradients
    f = sf.clone().requires_grad_(True)
    out = g(sx, f, sm, tx, tf, torch.zeros_like(tm))
    assert torch.isfinite(out).all() and (out == 0).all()
    out.sum().backward()
    assert torch.isfinite(f.grad).all()
    # one batch element without targets, the other with
    tm2 = tm.clone()
    tm2[0] = False
    out = g(sx, sf, sm, tx, tf, tm2)
    assert (out[0] == 0).all() and (out[1][sm[1]] != 0).any()


def test_gather_bad_inputs():
    g = make_gather()
    sx, sf, sm = tokens()
    with pytest.raises(ValueError, match=r"src_feat must have shape \(B, n, 4\)"):
        g(sx, sf[..., :3], sm, sx, sf, sm)
    with pytest.raises(ValueError, match="tgt_mask"):
        g(sx, sf, sm, sx, sf, sm[:, :3])
    with pytest.raises(TypeError, match="src_mask"):
        g(sx, sf, sm.float(), sx, sf, sm)
    with pytest.raises(ValueError, match="attn_mlp"):
        AllToAllGathering(mlp=(128, 64, 64), attn_mlp=(128, 32))


# --------------------------------------------------------------------------- #
# Bijective Association Transformer
# --------------------------------------------------------------------------- #
def frames(B=2, h=4, w=8, C=16, seed=0, p=0.7):
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(B, h, w, C, dtype=DT, generator=g)
    xyz = 5 * torch.randn(B, h, w, 3, dtype=DT, generator=g)
    mask = torch.rand(B, h, w, generator=g) < p
    mask[0, :, :4] = False  # an empty window
    f, xyz = f * mask[..., None], xyz * mask[..., None]
    return f, xyz, mask


def make_bat(**kw) -> BijectiveAssociation:
    torch.manual_seed(0)
    gather = AllToAllGathering(in_dim=16, mlp=(16, 8, 8), attn_mlp=(16, 8), neighbor_k=3)
    return BijectiveAssociation(dim=16, num_heads=2, depth=2, gather=gather, **kw).to(DT).eval()


def test_bat_defaults():
    bat = BijectiveAssociation()
    assert bat.depth == 6 and len(bat.self_blocks) == 6 and len(bat.cross_blocks) == 6
    assert [b.shift for b in bat.self_blocks] == [False, True] * 3
    assert [b.shift for b in bat.cross_blocks] == [False, True] * 3
    assert all(b.cross and b.num_heads == 8 and b.dim == 64 for b in bat.cross_blocks)
    assert all(b.drop_path.drop_prob == 0.1 for b in bat.self_blocks)
    assert isinstance(bat.gather, AllToAllGathering) and bat.gather.in_dim == 64
    assert BijectiveAssociation(use_cross_attention=False).cross_blocks is None


def test_bat_is_the_composition_of_its_blocks():
    bat = make_bat()
    sf, sx, sm = frames(seed=1)
    tf, tx, tm = frames(seed=2)
    with torch.no_grad():
        out = bat(sf, sx, sm, tf, tx, tm)
        s, t = sf, tf
        for blk, cr in zip(bat.self_blocks, bat.cross_blocks):
            s, t = blk(s, sm), blk(t, tm)
            s, t = cr(s, sm, t, tm), cr(t, tm, s, sm)  # both from the pre-cross features
        fe = bat.gather(sx.flatten(1, 2), s.flatten(1, 2), sm.flatten(1), tx.flatten(1, 2), t.flatten(1, 2), tm.flatten(1))
    assert isinstance(out, BATOutput)
    torch.testing.assert_close(out.src, s)
    torch.testing.assert_close(out.tgt, t)
    torch.testing.assert_close(out.fe, fe)
    assert out.fe.shape == (2, 32, 8) and torch.equal(out.fe_mask, sm.flatten(1))
    px, pf, pm = out.tgt_points
    assert torch.equal(px, tx.flatten(1, 2)) and torch.equal(pf, t.flatten(1, 2)) and torch.equal(pm, tm.flatten(1))
    assert (out.fe[~out.fe_mask] == 0).all() and (out.src[~sm] == 0).all() and (out.tgt[~tm] == 0).all()


def test_bat_swap_symmetry_and_cross_ablation():
    bat = make_bat()
    S, T = frames(seed=3), frames(seed=4)
    with torch.no_grad():
        a = bat(*S, *T)
        b = bat(*T, *S)
    torch.testing.assert_close(a.src, b.tgt)
    torch.testing.assert_close(a.tgt, b.src)
    # cross attention: the target conditions the source features ...
    T2 = (T[0] + torch.randn_like(T[0]) * T[2][..., None], T[1], T[2])
    with torch.no_grad():
        assert not torch.allclose(bat(*S, *T2).src, a.src)
        # ... and without it (Table 10 ablation) it does not
        solo = make_bat(use_cross_attention=False)
        torch.testing.assert_close(solo(*S, *T2).src, solo(*S, *T).src)


def test_bat_ignores_invalid_pixels():
    bat = make_bat()
    S, T = frames(seed=5), frames(seed=6)
    gen = torch.Generator().manual_seed(1)

    def scramble(fr):
        f, x, m = (t.clone() for t in fr)
        f[~m] = 30 * torch.randn(f[~m].shape, dtype=DT, generator=gen)
        x[~m] = 30 * torch.randn(x[~m].shape, dtype=DT, generator=gen)
        return f, x, m

    with torch.no_grad():
        a = bat(*S, *T)
        b = bat(*scramble(S), *scramble(T))
    for name in ("fe", "src", "tgt"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_bat_empty_frames_are_finite():
    bat = make_bat()
    S, T = frames(seed=7), frames(seed=8)
    empty = (torch.zeros_like(T[0]), torch.zeros_like(T[1]), torch.zeros_like(T[2]))
    with torch.no_grad():
        out = bat(*S, *empty)
        assert torch.isfinite(out.fe).all() and (out.fe == 0).all()
        assert torch.isfinite(out.src).all() and (out.tgt == 0).all()
        out = bat(*empty, *empty)
        assert (out.fe == 0).all() and (out.src == 0).all()


def test_bat_bad_inputs():
    bat = make_bat()
    S, T = frames(), frames(w=12)
    with pytest.raises(ValueError, match="tgt_feat"):
        bat(*S, *T)
    with pytest.raises(ValueError, match="src_xyz"):
        bat(S[0], S[1][..., :2], S[2], *S)


# --------------------------------------------------------------------------- #
# the whole stack on real scans
# --------------------------------------------------------------------------- #
@pytest.mark.real_data
def test_whole_stack_on_real_scans():
    from tests.conftest import kitti_scan

    import lidarreg
    from lidarreg.layers.embedding import KernelPatchEmbedding
    from lidarreg.layers.swin import PatchMerging, PointSwinStage

    proj = lidarreg.RangeProjection("hdl64")
    imgs = [proj(kitti_scan(f)) for f in (0, 1)]
    torch.manual_seed(0)
    emb = KernelPatchEmbedding()
    backbone = torch.nn.ModuleList(
        [PointSwinStage(16, 2, 2), PatchMerging(16), PointSwinStage(32, 2, 4), PatchMerging(32), PointSwinStage(64, 6, 8)]
    )
    bat = BijectiveAssociation()
    model = torch.nn.ModuleList([emb, backbone, bat]).eval()  # eval: no stochastic depth

    def encode(img):
        xyz = img.xyz.clone().requires_grad_(True)
        f, p, m = emb(xyz, img.mask)
        f = backbone[0](f, m)
        f, m, p = backbone[1](f, m, p)
        f = backbone[2](f, m)
        f, m, p = backbone[3](f, m, p)
        return backbone[4](f, m), p, m, xyz

    sf, sx, sm, sxyz = encode(imgs[0])
    tf, tx, tm, _ = encode(imgs[1])
    assert sf.shape == (1, 4, 56, 64) and sm.float().mean() > 0.5
    out = bat(sf, sx, sm, tf, tx, tm)
    assert out.fe.shape == (1, 224, 64)
    for t, m in ((out.fe, out.fe_mask), (out.src, sm), (out.tgt, tm)):
        assert torch.isfinite(t).all() and (t[~m] == 0).all() and t[m].abs().sum() > 0
    loss = (out.fe * torch.randn_like(out.fe)).sum() + (out.src * torch.randn_like(out.src)).sum()
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    assert torch.isfinite(sxyz.grad).all() and sxyz.grad.abs().sum() > 0
