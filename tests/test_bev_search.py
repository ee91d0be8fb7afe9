"""lidarreg.layers.bev_search: bird's-eye-view structure maps and the coarse yaw / translation search."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import recipes
from lidarreg import BEVPoseSearch, bev_structure_map
from lidarreg.geometry import matrix_to_quat, quat_identity, quat_to_matrix, rre_deg


def _rz(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _town(seed: int, n_boxes: int = 40, per_box: int = 600, ground: int = 20000) -> torch.Tensor:
    """(N, 3) points of a world: flat ground at z = -1.7 and upright boxes (their walls)."""
    rng = np.random.default_rng(seed)
    pts = [np.c_[rng.uniform(-45, 45, (ground, 2)), np.full(ground, -1.7) + rng.normal(0, 0.02, ground)]]
    for _ in range(n_boxes):
        cx, cy = rng.uniform(-40, 40, 2)
        sx, sy = rng.uniform(0.5, 6, 2)
        h = rng.uniform(1, 8)
        u = rng.uniform(0, 1, per_box)
        side = rng.integers(0, 4, per_box)
        x = np.where(side < 2, cx + (u - 0.5) * sx, cx + np.where(side == 2, -0.5, 0.5) * sx)
        y = np.where(side < 2, cy + np.where(side == 0, -0.5, 0.5) * sy, cy + (u - 0.5) * sy)
        pts.append(np.c_[x, y, rng.uniform(-1.7, -1.7 + h, per_box)])
    return torch.from_numpy(np.concatenate(pts)).float()


def _scan(world: torch.Tensor, pose: torch.Tensor, seed: int) -> torch.Tensor:
    """The world seen from ``pose`` (sensor -> world, 4 x 4), a random subset of it."""
    g = torch.Generator().manual_seed(seed)
    keep = torch.rand(world.shape[0], generator=g) < 0.7
    p = world[keep]
    R, t = pose[:3, :3], pose[:3, 3]
    return (p - t) @ R  # R^T (p - t)


def _pair(seed: int, yaw: float, t: tuple[float, float]):
    world = _town(seed)
    Ps = torch.eye(4)
    Pt = torch.eye(4)
    Pt[:3, :3] = _rz(yaw)
    Pt[0, 3], Pt[1, 3] = t
    src, tgt = _scan(world, Ps, seed + 1), _scan(world, Pt, seed + 2)
    T = torch.linalg.inv(Pt) @ Ps  # source -> target
    return src, tgt, T


def _run(search, src, tgt, q0=None):
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    s, t = src[None], tgt[None]
    q0 = quat_identity(1) if q0 is None else q0
    return search(s, ones(s), t, ones(t), q0)


def test_structure_map_keeps_upright_structure_and_drops_the_ground():
    ground = torch.stack(torch.meshgrid(torch.linspace(-9.9, 9.9, 100), torch.linspace(-9.9, 9.9, 100),
                                        indexing="ij"), -1).reshape(-1, 2)
    ground = torch.cat([ground, torch.full((ground.shape[0], 1), -1.7)], 1)
    pole = torch.tensor([[3.2, -4.6, z] for z in np.linspace(-1.7, 2.0, 20)], dtype=torch.float32)
    pts = torch.cat([ground, pole])[None]
    m = bev_structure_map(pts, torch.ones(pts.shape[:2], dtype=torch.bool), cell=1.0, extent=10.0)
    assert m.shape == (1, 20, 20)
    assert m.sum() == 1 and m[0, 13, 5] == 1  # x in [3, 4), y in [-5, -4)
    # invalid points change nothing, wherever they are
    junk = torch.cat([pts, torch.tensor([[[0.5, 0.5, -1.7], [0.5, 0.5, 30.0], [float("nan")] * 3]])], 1)
    mask = torch.ones(junk.shape[:2], dtype=torch.bool)
    mask[0, -3:] = False
    assert torch.equal(bev_structure_map(junk, mask, cell=1.0, extent=10.0), m)


@pytest.mark.parametrize("yaw,t", [(0.0, (8.0, 0.3)), (7.0, (-9.5, 1.2)), (-11.0, (4.3, -2.6))])
def test_search_recovers_a_planar_motion(yaw, t):
    src, tgt, T = _pair(3, yaw, t)
    q, tt, score = _run(BEVPoseSearch(), src, tgt)
    assert (tt[0, :2] - T[:2, 3]).norm() < 0.35
    assert tt[0, 2].abs() < 0.02  # both scans see the same ground
    assert rre_deg(quat_to_matrix(q), T[None, :3, :3]) < 1.0
    assert score[0] > 50


def test_the_given_rotation_is_corrected_within_the_yaw_range_and_kept_beyond():
    src, tgt, T = _pair(5, 4.0, (6.0, -1.0))
    search = BEVPoseSearch(yaw_range_deg=9.0, yaw_step_deg=1.0, tilt="given")
    for offset in (-8.0, 8.0):  # the head's yaw is off by 8 degrees: corrected
        q0 = matrix_to_quat((_rz(offset) @ T[:3, :3])[None])
        q, tt, _ = _run(search, src, tgt, q0)
        assert rre_deg(quat_to_matrix(q), T[None, :3, :3]) < 0.75
        assert (tt[0, :2] - T[:2, 3]).norm() < 0.35
    no_yaw = BEVPoseSearch(yaw_range_deg=0.0, tilt="given")
    q0 = matrix_to_quat((_rz(3.0) @ T[:3, :3])[None])
    q, _, _ = _run(no_yaw, src, tgt, q0)
    assert torch.allclose(q, q0, atol=1e-6)  # yaw_range 0: the given rotation as it is


def test_both_orders_are_inverse():
    src, tgt, T = _pair(7, 6.0, (10.0, 1.5))
    search = BEVPoseSearch()
    q_ab, t_ab, _ = _run(search, src, tgt)
    q_ba, t_ba, _ = _run(search, tgt, src)
    A = torch.eye(4)
    A[:3, :3], A[:3, 3] = quat_to_matrix(q_ab)[0], t_ab[0]
    B = torch.eye(4)
    B[:3, :3], B[:3, 3] = quat_to_matrix(q_ba)[0], t_ba[0]
    I = A @ B
    assert (I[:2, 3]).norm() < 0.5 and rre_deg(I[None, :3, :3], torch.eye(3)[None]) < 1.5


def test_gradient_reaches_the_given_rotation_not_the_search():
    src, tgt, _ = _pair(9, 3.0, (5.0, 0.0))
    q0 = quat_identity(1).requires_grad_(True)
    q, t, _ = _run(BEVPoseSearch(tilt="given"), src, tgt, q0)
    assert not t.requires_grad
    (q * torch.tensor([[0.1, 0.2, -0.3, 0.4]])).sum().backward()
    assert q0.grad is not None and q0.grad.abs().sum() > 0
    # levelled by the ground, the rotation is the search's alone
    q0.grad = None
    q, t, _ = _run(BEVPoseSearch(), src, tgt, q0)
    (q * torch.tensor([[0.1, 0.2, -0.3, 0.4]])).sum().backward()
    assert not t.requires_grad and (q0.grad is None or q0.grad.abs().sum() == 0)


def _tilted_pair(seed: int, yaw: float, t: tuple[float, float, float], roll: float, pitch: float):
    """A pair whose target sensor is also rolled / pitched (degrees) and raised by t[2]."""
    world = _town(seed)
    a, b = math.radians(roll), math.radians(pitch)
    Rx = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])
    Ry = torch.tensor([[math.cos(b), 0.0, math.sin(b)], [0.0, 1.0, 0.0], [-math.sin(b), 0.0, math.cos(b)]])
    Pt = torch.eye(4)
    Pt[:3, :3] = _rz(yaw) @ Ry @ Rx
    Pt[:3, 3] = torch.tensor(t)
    src, tgt = _scan(world, torch.eye(4), seed + 1), _scan(world, Pt, seed + 2)
    return src, tgt, torch.linalg.inv(Pt)


def test_roll_pitch_and_height_come_from_the_ground_planes():
    src, tgt, T = _tilted_pair(17, -25.0, (6.0, 2.0, 0.3), 1.5, -2.0)
    q, tt, _ = _run(BEVPoseSearch(), src, tgt)
    R = quat_to_matrix(q)
    assert rre_deg(R, T[None, :3, :3]) < 0.5  # the yaw to its step, the tilt to a few hundredths
    assert (tt[0] - T[:3, 3]).norm() < 0.35
    assert (tt[0, 2] - T[2, 3]).abs() < 0.03
    # the tilt part alone: the levelled relative rotation has no roll / pitch left
    z = (R[0].T @ T[:3, :3])[:, 2]
    assert math.degrees(math.acos(min(float(z[2]), 1.0))) < 0.1
    # without the ground the given (identity) tilt is kept: off by the 2.5 degree tilt
    qg, _, _ = _run(BEVPoseSearch(tilt="given"), src, tgt)
    assert rre_deg(quat_to_matrix(qg), T[None, :3, :3]) > 2.0
    with pytest.raises(ValueError, match="tilt"):
        BEVPoseSearch(tilt="imu")


def test_a_scan_without_ground_keeps_the_given_tilt():
    src, tgt, _ = _pair(19, 4.0, (5.0, 1.0))
    far = lambda p: p[p[:, :2].norm(dim=1) > 20.0]  # noqa: E731  (the ground is fitted within 20 m)
    src, tgt = far(src), far(tgt)
    from lidarreg.layers.ground import ground_plane

    assert not ground_plane(src[None], torch.ones(1, src.shape[0], dtype=torch.bool)).valid.any()
    q0 = matrix_to_quat(_rz(2.0)[None] @ torch.tensor([[[1.0, 0, 0], [0, 0.9998, -0.0175], [0, 0.0175, 0.9998]]]))
    q_ground, t_ground, _ = _run(BEVPoseSearch(), src, tgt, q0)
    q_given, t_given, _ = _run(BEVPoseSearch(tilt="given"), src, tgt, q0)
    assert torch.allclose(q_ground, q_given) and torch.allclose(t_ground, t_given)


def test_a_batch_is_its_pairs():
    pairs = [_pair(11, 5.0, (7.0, 0.5)), _pair(12, -4.0, (-6.0, 1.0))]
    n = min(p[0].shape[0] for p in pairs), min(p[1].shape[0] for p in pairs)
    src = torch.stack([p[0][:n[0]] for p in pairs])
    tgt = torch.stack([p[1][:n[1]] for p in pairs])
    search = BEVPoseSearch()
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    q, t, s = search(src, ones(src), tgt, ones(tgt), quat_identity(2))
    for b in range(2):
        qb, tb, sb = search(src[b:b + 1], ones(src[b:b + 1]), tgt[b:b + 1], ones(tgt[b:b + 1]), quat_identity(1))
        assert torch.allclose(q[b], qb[0], atol=1e-6) and torch.allclose(t[b], tb[0], atol=1e-5) and s[b] == sb[0]


def test_bad_input_is_named():
    search = BEVPoseSearch()
    x = torch.zeros(1, 10, 3)
    m = torch.ones(1, 10, dtype=torch.bool)
    with pytest.raises(ValueError, match="src_xyz"):
        search(torch.zeros(1, 10, 2), m, x, m, quat_identity(1))
    with pytest.raises(TypeError, match="tgt_mask"):
        search(x, m, x, m.float(), quat_identity(1))
    with pytest.raises(ValueError, match="q must be"):
        search(x, m, x, m, quat_identity(2))
    with pytest.raises(ValueError, match="cell"):
        BEVPoseSearch(cell=0.0)


def test_recipe_variant_uses_the_search_for_the_coarse_pose():
    model = recipes.create_model("regformer_pp_kitti_bev")
    assert model.config.coarse_pose == "bev_search" and isinstance(model.coarse_search, BEVPoseSearch)
    assert recipes.create_model("regformer_pp_kitti").coarse_search is None
    with pytest.raises(ValueError, match="coarse_pose"):
        recipes.RegFormerConfig(coarse_pose="icp")


@pytest.mark.filterwarnings("ignore:RangeProjection")
def test_the_network_starts_its_refinement_from_the_search():
    torch.manual_seed(0)
    model = recipes.create_model("regformer_pp_kitti_bev").eval()
    src, tgt, T = _pair(13, 5.0, (8.0, -0.5))
    with torch.no_grad():  # the head's translation is a residual: make it a known one
        model.pose_head.fc_t.weight.zero_()
        model.pose_head.fc_t.bias.copy_(torch.tensor([0.0, 0.0, 0.25]))
    seen = {}
    model.coarse_search.register_forward_hook(lambda m, args, out: seen.setdefault("out", out))
    with torch.no_grad():
        out = model([src], [tgt])
    q3, t3 = out.poses[-1]
    assert torch.equal(q3, seen["out"].q)
    assert torch.allclose(t3, seen["out"].t + torch.tensor([0.0, 0.0, 0.25]), atol=1e-6)
    # from the projected range images the search still finds the motion (untrained head, any yaw)
    assert (t3[0, :2] - T[:2, 3]).norm() < 0.5 and seen["out"].t[0, 2].abs() < 0.02
    assert rre_deg(quat_to_matrix(q3), T[None, :3, :3]) < 3.0
    # a given initial pose still replaces it (the injection diagnostic)
    with torch.no_grad():
        q_gt = matrix_to_quat(T[None, :3, :3])
        inj = model([src], [tgt], init_pose=(q_gt, T[None, :3, 3]))
    assert torch.allclose(inj.poses[-1][1], T[None, :3, 3])


@pytest.mark.filterwarnings("ignore:RangeProjection")
def test_refiner_start_noise_is_training_only_and_keeps_the_coarse_pose():
    src, tgt, _ = _pair(21, 3.0, (6.0, 0.5))
    model = recipes.create_model("regformer_pp_kitti_bev", refine_start_noise=(0.5, 1.5), drop_path=0.0)
    plain = recipes.create_model("regformer_pp_kitti_bev", drop_path=0.0)
    plain.load_state_dict(model.state_dict())
    starts = []
    model.refiner.register_forward_hook(lambda m, args, out: starts.append((args[3].clone(), args[4].clone())))
    torch.manual_seed(0)
    with torch.no_grad():
        model.eval()
        a, b = model([src], [tgt]), plain.eval()([src], [tgt])
    assert all(torch.equal(x, y) for x, y in zip(a.transforms, b.transforms))  # eval: no noise
    model.train()
    with torch.no_grad():
        noisy = model([src], [tgt])
    (q_start, t_start), q3, t3 = starts[-1], *noisy.poses[3]
    moved = (t_start - t3).abs()[0]
    assert 0 < moved[0] <= 0.5 and 0 < moved[1] <= 0.5 and moved[2] <= 0.125
    assert torch.allclose(q3, a.poses[3][0], atol=1e-5) and torch.allclose(t3, a.poses[3][1], atol=1e-4)
    assert 0 < rre_deg(quat_to_matrix(q_start), quat_to_matrix(q3)) < 1.7
    with pytest.raises(ValueError, match="refine_start_noise"):
        recipes.RegFormerConfig(refine_start_noise=(-1.0, 0.0))



@pytest.mark.parametrize("t", [(28.0, 6.0), (-22.0, -25.0)])
def test_the_far_search_finds_what_the_first_cannot(t):
    src, tgt, T = _pair(7, 12.0, t)
    near = BEVPoseSearch()  # +-16 m
    far = BEVPoseSearch(far_shift=40.0)
    assert "far_shift=40.0" in repr(far) and "far_shift" not in repr(near)
    _, tt, _ = _run(near, src, tgt)
    assert (tt[0, :2] - T[:2, 3]).norm() > 5.0
    q, tt, _ = _run(far, src, tgt)
    assert (tt[0, :2] - T[:2, 3]).norm() < 0.5
    assert rre_deg(quat_to_matrix(q), T[None, :3, :3]) < 1.0
    # a pair the first search registers surely keeps the first search's pose, bit for bit
    src, tgt, _ = _pair(3, 7.0, (-9.5, 1.2))
    assert all(torch.equal(a, b) for a, b in zip(_run(near, src, tgt), _run(far, src, tgt)))
    with pytest.raises(ValueError, match="far_shift"):
        BEVPoseSearch(far_shift=-1.0)


@pytest.mark.parametrize("t", [(28.0, 6.0), (-22.0, -25.0)])
def test_the_far_search_on_the_maps_themselves(t):
    # far_cell = cell: no pooling; every yaw and every shift within far_shift on the 1 m maps
    src, tgt, T = _pair(7, 12.0, t)
    fine = BEVPoseSearch(far_shift=40.0, far_cell=1.0)
    assert fine.far_pool == 1 and fine.far_shift_cells == 40 and "far_cell=1.0" in repr(fine)
    q, tt, _ = _run(fine, src, tgt)
    assert (tt[0, :2] - T[:2, 3]).norm() < 0.5
    assert rre_deg(quat_to_matrix(q), T[None, :3, :3]) < 1.0
    # a far cell is a whole number of cells: 0.4 m is the 1 m maps, 2.6 m three cells (reaching 40 m or more)
    assert BEVPoseSearch(far_shift=40.0, far_cell=0.4).far_shift_cells == 40
    odd = BEVPoseSearch(far_shift=40.0, far_cell=2.6)
    assert odd.far_pool == 3 and odd.far_cell == 3.0 and odd.far_shift_cells * odd.far_cell >= 40.0


class _Judge(torch.nn.Module):
    """Scores poses by a given function of them and records what it was asked."""

    def __init__(self, fn):
        super().__init__()
        self.fn, self.seen = fn, []

    def forward(self, src_xyz, src_mask, tgt_xyz, tgt_mask, transforms):
        self.seen.append(transforms.clone())
        return self.fn(transforms.flatten(0, 1)).view(transforms.shape[:2])


def test_a_judge_chooses_among_the_far_candidates():
    from lidarreg.geometry import se3_from_qt
    from lidarreg.layers.confidence import PoseConfidence

    src, tgt, T = _pair(7, 12.0, (28.0, 6.0))
    # the confidence as the judge: the right pose
    q, t, _ = _run(BEVPoseSearch(far_shift=40.0, judge=PoseConfidence()), src, tgt)
    assert (t[0, :2] - T[:2, 3]).norm() < 0.5 and rre_deg(quat_to_matrix(q), T[None, :3, :3]) < 1.0
    # the judge sees the first search's placement and the far search's six, and its choice is taken
    far_from_truth = lambda M: -(M[:, :2, 3] - T[:2, 3]).norm(dim=1)  # noqa: E731
    for sign, pick in ((1.0, torch.argmax), (-1.0, torch.argmin)):  # the nearest to the truth, the farthest
        judge = _Judge(lambda M, sign=sign: sign * far_from_truth(M))
        q, t, _ = _run(BEVPoseSearch(far_shift=40.0, judge=judge), src, tgt)
        (cands,) = judge.seen
        assert cands.shape == (1, 7, 4, 4)  # one pair, seven candidates
        cands = cands[0]
        chosen = cands[pick(far_from_truth(cands))]
        assert torch.allclose(se3_from_qt(q, t)[0], chosen, atol=1e-5)
    # without a judge: the most structure laid onto itself (the right pose here too), and a pair
    # the first search registers surely never asks the judge
    q, t, _ = _run(BEVPoseSearch(far_shift=40.0), src, tgt)
    assert (t[0, :2] - T[:2, 3]).norm() < 0.5
    judge = _Judge(far_from_truth)
    src, tgt, _ = _pair(3, 7.0, (-9.5, 1.2))
    assert all(torch.equal(a, b) for a, b in zip(_run(BEVPoseSearch(), src, tgt),
                                                 _run(BEVPoseSearch(far_shift=40.0, judge=judge), src, tgt)))
    assert judge.seen == []
    with pytest.raises(TypeError, match="judge"):
        BEVPoseSearch(judge=3.0)


def test_the_pick_chooses_only_where_the_judge_is_unsure():
    from lidarreg.geometry import se3_from_qt

    src, tgt, T = _pair(7, 12.0, (28.0, 6.0))
    far_from_truth = lambda M: -(M[:, :2, 3] - T[:2, 3]).norm(dim=1)  # noqa: E731
    # the judge prefers the farthest candidate, the pick the nearest
    for judge_level, picked in ((0.9, False), (0.1, True)):
        judge = _Judge(lambda M, lv=judge_level: lv - 1e-3 * far_from_truth(M))  # in [0, 1], the farthest best
        pick = _Judge(far_from_truth)
        q, t, _ = _run(BEVPoseSearch(far_shift=40.0, judge=judge, pick=pick, pick_below=0.25), src, tgt)
        cands = judge.seen[-1][0]
        want = cands[torch.argmax(far_from_truth(cands))] if picked else cands[torch.argmin(far_from_truth(cands))]
        assert torch.allclose(se3_from_qt(q, t)[0], want, atol=1e-5)
        assert len(pick.seen) == int(picked)  # the pick is asked only where the judge's best is below 0.25
    # pick_below = 1: the pick always chooses (every score is below 1)
    judge, pick = _Judge(lambda M: 0.9 - 1e-3 * far_from_truth(M)), _Judge(far_from_truth)
    q, t, _ = _run(BEVPoseSearch(far_shift=40.0, judge=judge, pick=pick), src, tgt)
    assert (t[0, :2] - T[:2, 3]).norm() < 0.5 and len(pick.seen) == 1
    with pytest.raises(ValueError, match="pick_below"):
        BEVPoseSearch(pick_below=1.5)


def test_a_first_pose_the_judge_scores_low_sends_a_sure_pair_to_the_far_search():
    import recipes
    from lidarreg.geometry import se3_from_qt
    from lidarreg.layers.confidence import PoseConfidence

    src, tgt, _ = _pair(3, 7.0, (-9.5, 1.2))  # the first search registers it surely
    near = _run(BEVPoseSearch(), src, tgt)
    for score, searched in ((0.9, False), (0.1, True)):
        judge = _Judge(lambda M, score=score: torch.full((M.shape[0],), score))
        out = _run(BEVPoseSearch(far_shift=40.0, judge=judge, retry_confidence=0.3), src, tgt)
        first, *rest = judge.seen
        assert first.shape == (1, 1, 4, 4)  # the first search's pose, scored
        assert torch.allclose(first[0, 0], se3_from_qt(near[0], near[1])[0], atol=1e-5)
        assert [tuple(c.shape) for c in rest] == ([(1, 7, 4, 4)] if searched else [])
        # equal scores: the first candidate, the first search's placement, is kept
        assert all(torch.equal(a, b) for a, b in zip(near, out))
    with pytest.raises(ValueError, match="retry_confidence needs a judge"):
        BEVPoseSearch(far_shift=40.0, retry_confidence=0.3)
    with pytest.raises(ValueError, match="retry_confidence must be in"):
        BEVPoseSearch(far_shift=40.0, judge=PoseConfidence(), retry_confidence=1.5)
    with pytest.raises(ValueError, match="bev_retry_confidence"):
        recipes.create_model("regformer_pp_kitti_bev", bev_retry_confidence=0.3)  # judged by the overlap


def test_a_grid_from_zero_does_not_depend_on_the_given_yaw():
    src, tgt, T = _pair(23, 37.3, (5.0, -3.0))
    turned = matrix_to_quat(_rz(14.1)[None])  # a head's yaw, 14.1 degrees off the identity
    zero = BEVPoseSearch(yaw_origin="zero")
    a, b = _run(zero, src, tgt), _run(zero, src, tgt, turned)
    assert torch.equal(a.q, b.q) and torch.equal(a.t, b.t)  # the same grid, the same placement
    assert rre_deg(quat_to_matrix(a.q), T[None, :3, :3]) < 1.0 and (a.t[0, :2] - T[:2, 3]).norm() < 0.5
    # from the given yaw the grid moves with it (the candidates are that yaw plus whole steps)
    given = BEVPoseSearch()
    c, d = _run(given, src, tgt), _run(given, src, tgt, turned)
    assert not torch.equal(c.q, d.q)
    with pytest.raises(ValueError, match="yaw_origin"):
        BEVPoseSearch(yaw_origin="north")
    with pytest.raises(ValueError, match="whole circle"):
        BEVPoseSearch(yaw_origin="zero", yaw_range_deg=10.0)
    model = recipes.create_model("regformer_pp_kitti_bev", pretrained=False, bev_yaw_origin="zero")
    assert model.coarse_search.yaw_origin == "zero"
    assert recipes.create_model("regformer_pp_kitti_bev", pretrained=False).coarse_search.yaw_origin == "given"


def test_the_free_space_candidates_follow_the_far_candidates():
    src, tgt, T = _pair(7, 12.0, (28.0, 6.0))
    far_from_truth = lambda M: -(M[:, :2, 3] - T[:2, 3]).norm(dim=1)  # noqa: E731
    seen = {}
    for n, w in ((0, 0.25), (2, 0.25), (2, 0.0)):
        judge = _Judge(far_from_truth)
        search = BEVPoseSearch(far_shift=40.0, far_cell=1.0, judge=judge, far_free_candidates=n, far_free_weight=w)
        assert ("far_free_candidates=2" in repr(search)) == (n == 2)
        _run(search, src, tgt)
        (seen[n, w],) = judge.seen
    base, more, unweighted = seen[0, 0.25][0], seen[2, 0.25][0], seen[2, 0.0][0]
    assert base.shape == (7, 4, 4) and more.shape == (9, 4, 4)
    assert torch.equal(more[:7], base)  # the first search's and the far search's six, bit for bit
    # without a weight the second ranking is the overlap's: its two best are the far search's two best
    assert torch.equal(unweighted[7:], base[1:3])
    assert far_from_truth(more[7:8]) > -0.5  # here the right placement is the best of both rankings
    judge = _Judge(far_from_truth)  # one candidate of each ranking: (1, 3) candidates
    _run(BEVPoseSearch(far_shift=40.0, far_cell=1.0, judge=judge, far_candidates=1, far_free_candidates=1), src, tgt)
    assert judge.seen[0].shape == (1, 3, 4, 4) and torch.equal(judge.seen[0][0, 1:], more[[1, 7]])
    with pytest.raises(ValueError, match="far_free_candidates"):
        BEVPoseSearch(far_free_candidates=-1)


def test_the_free_space_ranking_is_the_overlap_less_the_weighted_free_cells():
    g = torch.Generator().manual_seed(0)
    smap = (torch.rand(1, 12, 12, generator=g) < 0.3).float()
    tmap = (torch.rand(1, 12, 12, generator=g) < 0.3).float()
    free = (torch.rand(1, 12, 12, generator=g) < 0.5) & (tmap == 0)
    search = BEVPoseSearch(far_free_weight=0.6)
    offsets = torch.linspace(-math.pi, math.pi, 9)[:-1]
    yaw = torch.zeros(1)
    from lidarreg.layers.bev_search import rotate_structure_map
    from lidarreg_ops.reference.shift_overlap import shift_overlap  # the dense convolution (tests/test_shift_overlap.py)

    moved = rotate_structure_map(smap, yaw[:, None] + offsets[None])  # (1, Y, G, G)
    S = 3
    naive = (shift_overlap(tmap > 0, moved, S) - 0.6 * shift_overlap(free, moved, S))[0]  # (Y, 2S + 1, 2S + 1)
    found = search._correlate(smap, tmap, yaw, offsets, cell=1.0, shift_cells=S, circular=True, free=free)
    y, i, j = np.unravel_index(int(naive.argmax()), naive.shape)
    assert math.isclose(float(found.psi[0]), float(offsets[y]), abs_tol=math.radians(45) * 0.5)
    assert torch.allclose(found.shift[0], torch.tensor([i - S, j - S], dtype=torch.float32), atol=0.5)
    plain = search._correlate(smap, tmap, yaw, offsets, cell=1.0, shift_cells=S, circular=True)
    assert not torch.allclose(found.shift, plain.shift, atol=1.0)  # the free cells moved the best placement
    assert float(found.best[0]) <= float(plain.best[0])  # its best is the overlap of its own placement
