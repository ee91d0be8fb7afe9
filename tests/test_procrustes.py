"""lidarreg.layers.procrustes: the weighted Procrustes solve and the correspondence pose head."""

from __future__ import annotations

import math

import pytest
import torch

import recipes
from lidarreg import ProcrustesPoseHead, soft_correspondences, weighted_procrustes
from lidarreg.geometry import matrix_to_quat, quat_to_matrix, rre_deg


def _motion(B: int, dtype=torch.float64, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    q = torch.nn.functional.normalize(torch.randn(B, 4, generator=g, dtype=dtype), dim=-1)
    return quat_to_matrix(q), 3 * torch.randn(B, 3, generator=g, dtype=dtype), g


def test_recovers_a_known_motion_exactly():
    R, t, g = _motion(4)
    x = 10 * torch.randn(4, 64, 3, generator=g, dtype=torch.float64)
    y = x @ R.transpose(1, 2) + t[:, None]
    w = torch.rand(4, 64, generator=g, dtype=torch.float64)
    Rp, tp = weighted_procrustes(x, y, w)
    assert (Rp - R).abs().max() < 1e-10 and (tp - t).abs().max() < 1e-9
    assert torch.allclose(torch.det(Rp), torch.ones(4, dtype=torch.float64))
    # float32 in, float32 out (solved in float64)
    Rf, tf = weighted_procrustes(x.float(), y.float(), w.float())
    assert Rf.dtype == torch.float32 and (tf.double() - t).abs().max() < 1e-4


def test_weights_pick_the_inliers():
    R, t, g = _motion(1, seed=1)
    x = 10 * torch.randn(1, 40, 3, generator=g, dtype=torch.float64)
    y = x @ R.transpose(1, 2) + t[:, None]
    y[:, 30:] += 5 * torch.randn(1, 10, 3, generator=g, dtype=torch.float64)  # outliers
    w = torch.ones(1, 40, dtype=torch.float64)
    w[:, 30:] = 0
    Rp, tp = weighted_procrustes(x, y, w)
    assert (Rp - R).abs().max() < 1e-10 and (tp - t).abs().max() < 1e-9
    Ru, tu = weighted_procrustes(x, y)  # uniform weights: the outliers pull it away
    assert (tu - t).abs().max() > 1e-2


def test_invariant_to_a_common_translation():
    R, t, g = _motion(3, seed=2)
    x = 10 * torch.randn(3, 50, 3, generator=g, dtype=torch.float64)
    y = x @ R.transpose(1, 2) + t[:, None] + 0.2 * torch.randn(3, 50, 3, generator=g, dtype=torch.float64)
    w = torch.rand(3, 50, generator=g, dtype=torch.float64)
    c = torch.tensor([100.0, -40.0, 7.0], dtype=torch.float64)
    R1, t1 = weighted_procrustes(x, y, w)
    R2, t2 = weighted_procrustes(x + c, y + c, w)
    # the same rotation; the translation of the shifted frames is t1 + c - R1 c
    assert (R2 - R1).abs().max() < 1e-9
    assert (t2 - (t1 + c - (R1 @ c))).abs().max() < 1e-8


def test_gradcheck():
    R, t, g = _motion(2, seed=3)
    x = 5 * torch.randn(2, 12, 3, generator=g, dtype=torch.float64)
    y = x @ R.transpose(1, 2) + t[:, None] + 0.3 * torch.randn(2, 12, 3, generator=g, dtype=torch.float64)
    w = torch.rand(2, 12, generator=g, dtype=torch.float64) + 0.1
    prior = torch.tensor(0.5, dtype=torch.float64)
    args = tuple(a.clone().requires_grad_() for a in (x, y, w, prior))
    assert torch.autograd.gradcheck(lambda a, b, c, p: weighted_procrustes(a, b, c, prior=p), args)


@pytest.mark.parametrize("case", ["zero_weights", "collinear", "single_point", "coincident"])
def test_degenerate_inputs_are_finite(case):
    B, N = 2, 16
    g = torch.Generator().manual_seed(4)
    x = torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    w = torch.rand(B, N, generator=g, dtype=torch.float64)
    if case == "zero_weights":
        w = torch.zeros(B, N, dtype=torch.float64)
    elif case == "collinear":
        x = torch.linspace(0, 5, N, dtype=torch.float64)[None, :, None] * torch.tensor([1.0, 2.0, 0.5],
                                                                                         dtype=torch.float64)
        x = x.expand(B, N, 3).clone()
    elif case == "single_point":
        x, w = x[:, :1], w[:, :1]
    else:
        x = torch.ones(B, N, 3, dtype=torch.float64)
    y = x + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    x, y, w = (a.clone().requires_grad_() for a in (x, y, w))
    R, t = weighted_procrustes(x, y, w)
    (R.sum() + t.sum()).backward()
    for v in (R, t, x.grad, y.grad, w.grad):
        assert torch.isfinite(v).all()
    assert torch.allclose(torch.det(R), torch.ones(B, dtype=torch.float64))
    if case == "zero_weights":  # no information: exactly the identity
        assert torch.equal(R, torch.eye(3, dtype=torch.float64).expand(B, 3, 3)) and torch.equal(t, torch.zeros(B, 3,
                                                                                                           dtype=torch.float64))
    else:  # a pure translation is consistent with every degenerate configuration: recovered
        assert (t - torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)).abs().max() < 1e-6
        assert rre_deg(R, torch.eye(3, dtype=torch.float64).expand(B, 3, 3)).max() < 1e-3


def test_prior_pulls_uninformative_matches_to_the_identity():
    g = torch.Generator().manual_seed(5)
    x = 10 * torch.randn(1, 30, 3, generator=g, dtype=torch.float64)
    y = 0.01 * torch.randn(1, 30, 3, generator=g, dtype=torch.float64)  # every match at the same place
    R0, _ = weighted_procrustes(x, y)
    R1, _ = weighted_procrustes(x, y, prior=1.0)
    eye = torch.eye(3, dtype=torch.float64)[None]
    assert rre_deg(R0, eye).item() > 10  # the plain solve picks an arbitrary rotation
    assert rre_deg(R1, eye).item() < 1


def test_bad_inputs_name_the_problem():
    x = torch.zeros(1, 5, 3)
    with pytest.raises(ValueError, match=r"src must have shape \(B, N, 3\)"):
        weighted_procrustes(torch.zeros(1, 5, 2), x)
    with pytest.raises(ValueError, match="same shape"):
        weighted_procrustes(x, torch.zeros(1, 4, 3))
    with pytest.raises(ValueError, match=r"weight must be a tensor of shape \(B, N\)"):
        weighted_procrustes(x, x, torch.zeros(1, 4))
    with pytest.raises(ValueError, match="non-negative"):
        weighted_procrustes(x, x, -torch.ones(1, 5))
    with pytest.raises(TypeError, match="floating"):
        weighted_procrustes(x.long(), x)


def test_soft_correspondences_of_a_permutation_plan():
    g = torch.Generator().manual_seed(6)
    y = torch.randn(2, 6, 3, generator=g)
    perm = torch.randperm(6, generator=g)
    plan = torch.zeros(2, 6, 6)
    plan[:, torch.arange(6), perm] = 1 / 6
    plan[1, 2] = 0  # an empty row
    corr, mass = soft_correspondences(plan, y)
    assert torch.allclose(corr[0], y[0, perm]) and torch.allclose(mass[0], torch.full((6,), 1 / 6))
    assert torch.equal(corr[1, 2], torch.zeros(3)) and mass[1, 2] == 0


def test_head_recovers_the_motion_and_ignores_invalid_points():
    R, t, g = _motion(2, dtype=torch.float32, seed=7)
    x = 10 * torch.randn(2, 20, 3, generator=g)
    y = x @ R.transpose(1, 2) + t[:, None]
    mask = torch.ones(2, 20, dtype=torch.bool)
    mask[:, 15:] = False
    y_bad = y.clone()
    y_bad[:, 15:] = 1e3  # whatever sits at invalid points changes nothing
    head = ProcrustesPoseHead(8, 4, mlp=(16, 8))
    with torch.no_grad():
        head.log_prior.fill_(-30.0)  # no pull towards the identity: the exact solve
    me, feat = torch.randn(2, 20, 8, generator=g), torch.randn(2, 20, 4, generator=g)
    q, tp, logits = head(me, feat, mask, x, y_bad, return_logits=True)
    assert rre_deg(quat_to_matrix(q), R).max() < 0.05 and (tp - t).abs().max() < 1e-3
    assert (q[:, 0] >= 0).all() and torch.equal(logits[:, 15:], torch.zeros(2, 5, 8))
    # a gradient reaches the confidences and the prior
    (tp.sum() + q.sum()).backward()
    assert head.log_prior.grad is not None and torch.isfinite(head.log_prior.grad)


def test_kabsch_recipes_build_and_register():
    names = recipes.list_models("*_kabsch")
    assert {"regformer_pp_kitti_kabsch", "regformer_kitti_kabsch", "regformer_pp_nuscenes_kabsch"} <= set(names)
    tiny = dict(sensor=recipes.RegFormerConfig().sensor_model.__class__(
        height=16, width=256, fov_up=16.0, fov_down=-16.0, max_range=60.0, name="tiny"),
        rows="elevation", ot_iters=5, bat_depth=1, depths=(1, 1, 1), drop_path=0.0)
    for name in ("regformer_pp_kitti_kabsch", "regformer_kitti_kabsch"):
        model = recipes.create_model(name, **tiny).eval()
        assert isinstance(model.pose_head, ProcrustesPoseHead) and model.config.pose_head == "procrustes"
        g = torch.Generator().manual_seed(8)
        pts = torch.randn(3000, 3, generator=g) * torch.tensor([15.0, 15.0, 1.0])
        T = model.register(pts, pts)
        assert T.shape == (4, 4) and torch.isfinite(T).all()
        assert math.isclose(float(torch.det(T[:3, :3])), 1.0, abs_tol=1e-4)


# ------------------------------------------------------------------ point-to-plane step
def _planar_matches(B: int = 2, N: int = 400, seed: int = 0):
    """Points on three orthogonal families of planes, their normals, and matches on the planes
    after a small known motion (R, t): ``tgt_i = R src_i + t + (in-plane offset)``."""
    g = torch.Generator().manual_seed(seed)
    src = 10 * torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    axis = torch.randint(0, 3, (B, N), generator=g)
    normal = torch.nn.functional.one_hot(axis, 3).double()
    from lidarreg.layers.procrustes import _so3_exp

    R = _so3_exp(torch.tensor([[0.01, -0.02, 0.03]] * B, dtype=torch.float64))
    t = torch.tensor([[0.3, -0.2, 0.1]] * B, dtype=torch.float64)
    moved = src @ R.transpose(1, 2) + t[:, None]
    n_moved = normal @ R.transpose(1, 2)
    slide = torch.randn(B, N, 3, generator=g, dtype=torch.float64)
    slide = slide - (slide * n_moved).sum(-1, keepdim=True) * n_moved  # in the plane
    return src, moved + slide, n_moved, R, t


def test_point_to_plane_step_converges_on_planes():
    """Matches slid anywhere in their planes: Gauss-Newton steps land on the true motion (the
    in-plane slide, which pulls Kabsch off, pulls nothing here)."""
    from lidarreg.layers.procrustes import point_to_plane_step

    src, tgt, n, R, t = _planar_matches()
    R1, t1 = point_to_plane_step(src, tgt, n)
    assert float(rre_deg(R1, R).max()) < 0.05 and float((t1 - t).norm(dim=-1).max()) < 0.01
    x = src @ R1.transpose(1, 2) + t1[:, None]
    R2, t2 = point_to_plane_step(x, tgt, n)
    Rt, tt = R2 @ R1, (R2 @ t1[..., None]).squeeze(-1) + t2
    assert float(rre_deg(Rt, R).max()) < 1e-3 and float((tt - t).norm(dim=-1).max()) < 2e-4
    Rk, tk = weighted_procrustes(src, tgt)
    assert float((tk - t).norm(dim=-1).min()) > 0.05  # the slide moves the point-to-point solve


def test_point_to_plane_step_degenerate_and_bad_input():
    """A corridor (only walls facing y and a floor): no motion along x, where no plane constrains;
    zero weights give the identity; shapes and negative weights are named."""
    from lidarreg.layers.procrustes import point_to_plane_step

    g = torch.Generator().manual_seed(1)
    src = 10 * torch.randn(1, 300, 3, generator=g, dtype=torch.float64)
    n = torch.zeros(1, 300, 3, dtype=torch.float64)
    n[0, :150, 1] = 1.0
    n[0, 150:, 2] = 1.0
    tgt = src + torch.tensor([2.0, 0.1, 0.05], dtype=torch.float64)  # 2 m along the corridor
    R, t = point_to_plane_step(src, tgt, n)
    assert abs(float(t[0, 0])) < 1e-3 and abs(float(t[0, 1]) - 0.1) < 1e-3 and abs(float(t[0, 2]) - 0.05) < 1e-3
    R0, t0 = point_to_plane_step(src, tgt, n, torch.zeros(1, 300, dtype=torch.float64))
    assert torch.equal(R0, torch.eye(3, dtype=torch.float64)[None]) and float(t0.abs().max()) == 0
    with pytest.raises(ValueError, match="normal"):
        point_to_plane_step(src, tgt, n[..., :2])
    with pytest.raises(ValueError, match="non-negative"):
        point_to_plane_step(src, tgt, n, -torch.ones(1, 300, dtype=torch.float64))


def test_point_to_plane_step_gradcheck():
    from lidarreg.layers.procrustes import point_to_plane_step

    src, tgt, n, _, _ = _planar_matches(B=1, N=12, seed=3)
    w = torch.rand(1, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(4)) + 0.1
    src.requires_grad_(True)
    tgt.requires_grad_(True)
    w.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, c: point_to_plane_step(a, b, n, c), (src, tgt, w))


def test_head_robust_weights_ignore_matches_off_their_planes():
    """A fifth of the matches 2 m off their planes: the robust point-to-plane head lands within
    5 cm of the motion in one step; without robust weights it is pulled 10 times farther off; a missing normal is named."""
    src, tgt, n, R, t = _planar_matches(B=1, N=500, seed=5)
    tgt = tgt.clone()
    tgt[:, :100] += 2.0 * n[:, :100]
    mask = torch.ones(1, 500, dtype=torch.bool)
    me = torch.zeros(1, 500, 8, dtype=torch.float64)
    results = {}
    for robust in (None, 0.1):
        head = ProcrustesPoseHead(8, 0, (8,), solver="point_to_plane", robust_scale=robust).double()
        q1, t1 = head(me, None, mask, src, tgt, normal=n)
        results[robust] = float((t1.detach() - t).norm())
    assert results[0.1] < 0.05 and results[None] > 10 * results[0.1], results
    head = ProcrustesPoseHead(8, 0, (8,), solver="point_to_plane").double()
    with pytest.raises(ValueError, match="normal"):
        head(me, None, mask, src, tgt)
    with pytest.raises(ValueError, match="solver"):
        ProcrustesPoseHead(8, 0, (8,), solver="gicp")


def test_head_area_weights_keep_a_near_moving_object_out():
    """Two fifths of the points on an object within 2 m of the sensor that moves 0.15 m on its
    own (its matches consistent, near their planes, so the robust weights keep them): weighed by
    the surface their pixels cover (``area_range``), the head lands within 1 cm of the motion;
    with every pixel alike it is pulled more than 2 cm towards the object."""
    src, tgt, n, R, t = _planar_matches(B=1, N=500, seed=6)
    src, tgt = src.clone(), tgt.clone()
    near = torch.arange(500) < 200
    src[:, near] = src[:, near] / src[:, near].norm(dim=-1, keepdim=True) * 1.5
    shift = torch.tensor([0.15, 0.0, 0.0], dtype=torch.float64)
    slide = tgt[:, near] - (src[:, near] @ R.transpose(1, 2) + t[:, None])
    tgt[:, near] = src[:, near] @ R.transpose(1, 2) + t[:, None] + shift + slide
    mask = torch.ones(1, 500, dtype=torch.bool)
    me = torch.zeros(1, 500, 8, dtype=torch.float64)
    err = {}
    for area in (None, 10.0):
        head = ProcrustesPoseHead(8, 0, (8,), solver="point_to_plane", robust_scale=0.3, area_range=area).double()
        _, t1 = head(me, None, mask, src, tgt, normal=n)
        err[area] = float((t1.detach() - t).norm())
    assert err[10.0] < 0.01 and err[None] > 0.02, err
    with pytest.raises(ValueError, match="area_range"):
        ProcrustesPoseHead(8, 0, (8,), solver="point_to_plane", area_range=0.0)
