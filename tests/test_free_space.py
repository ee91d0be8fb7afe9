"""FreeSpaceCheck: a right placement of a street scores high, the same street set into the
target's seen free space scores low; batches, masks, non-finite poses and bad input; and the
far search's pick in the recipe's config."""

from __future__ import annotations

import math

import pytest
import torch

from lidarreg.layers.bev_search import seen_free_map
from lidarreg.layers.free_space import FreeSpaceCheck


def _street(seed: int = 0) -> torch.Tensor:
    """A street along x: walls at y = +-6 m from z = -1.5 to 2 m, and its ground (z = -1.7 m)
    between them, out to 30 m, seen from the origin (no point behind a wall)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.arange(-30.0, 30.0, 0.25)
    walls = []
    for y in (-6.0, 6.0):
        for z in torch.arange(-1.5, 2.0, 0.25):
            walls.append(torch.stack([x, torch.full_like(x, y), torch.full_like(x, float(z))], 1))
    gx, gy = torch.meshgrid(torch.arange(-30.0, 30.0, 0.5), torch.arange(-5.5, 5.6, 0.5), indexing="ij")
    ground = torch.stack([gx.flatten(), gy.flatten(), torch.full((gx.numel(),), -1.7)], 1)
    pts = torch.cat(walls + [ground])
    return pts + 0.01 * torch.randn(pts.shape, generator=g)


def _shift(dy: float) -> torch.Tensor:
    T = torch.eye(4)
    T[1, 3] = dy
    return T


def test_right_placement_beats_one_in_the_seen_free_space():
    src = _street(0)[None]
    tgt = _street(1)[None]
    mask_s, mask_t = torch.ones(src.shape[:2], dtype=torch.bool), torch.ones(tgt.shape[:2], dtype=torch.bool)
    check = FreeSpaceCheck()
    # right; a wall moved into the street (8 m over); the whole street moved 40 m to the side
    T = torch.stack([_shift(0.0), _shift(8.0), _shift(40.0)])[None]
    score = check(src, mask_s, tgt, mask_t, T)[0]
    assert score.shape == (3,)
    assert float(score[0]) > 0.8  # its walls on the target's walls, nothing in the street
    assert float(score[1]) < 0.2  # a wall in the middle of the street the target saw down
    assert float(score[2]) < 0.05  # nothing laid on the target's structure
    assert bool((score >= 0).all() and (score < 1).all())


def test_batches_masks_and_non_finite_poses():
    a, b = _street(0), _street(1)
    src, tgt = torch.stack([a, a]), torch.stack([b, b])
    mask_s = torch.ones(src.shape[:2], dtype=torch.bool)
    mask_t = torch.ones(tgt.shape[:2], dtype=torch.bool)
    check = FreeSpaceCheck()
    T = torch.stack([_shift(0.0), _shift(8.0)])[None].repeat(2, 1, 1, 1)
    T[1, 1, 0, 0] = math.nan
    score = check(src, mask_s, tgt, mask_t, T)
    assert score.shape == (2, 2)
    assert torch.allclose(score[0, 0], score[1, 0]) and float(score[1, 1]) == 0.0  # NaN pose: 0
    # masked-out points take no part: the source without its walls lays no structure
    no_walls = mask_s.clone()
    no_walls[:, : a.shape[0] - 120 * 23] = False
    assert float(check(src, no_walls, tgt, mask_t, T)[0, 0]) == 0.0
    # the seen free space: the street ahead up to its farthest return, not past the walls to the side
    free = seen_free_map(tgt[:1], mask_t[:1])[0]  # 1 m cells over +-40 m, the sensor at (40, 40)
    assert bool(free[40 + 20, 40]) and not bool(free[40 + 35, 40])
    assert not bool(free[40, 40 + 10]) and not bool(free[40, 40 - 10])
    assert bool(free[40 + 3, 40]) and float(free.float().mean()) < 0.2


def _dead_end(origin_x: float, seed: int) -> torch.Tensor:
    """A street along x (walls at y = +-6 m from x = -70 to 55 m, its ground) closed by a wall at
    x = 55 m, seen from (origin_x, 0): points in that sensor's frame."""
    g = torch.Generator().manual_seed(seed)
    x, y = torch.arange(-70.0, 55.0, 0.25), torch.arange(-6.0, 6.01, 0.25)
    parts = []
    for z in torch.arange(-1.5, 2.0, 0.25):
        for side in (-6.0, 6.0):
            parts.append(torch.stack([x, torch.full_like(x, side), torch.full_like(x, float(z))], 1))
        parts.append(torch.stack([torch.full_like(y, 55.0), y, torch.full_like(y, float(z))], 1))
    gx, gy = torch.meshgrid(torch.arange(-70.0, 55.0, 0.5), torch.arange(-5.5, 5.6, 0.5), indexing="ij")
    parts.append(torch.stack([gx.flatten(), gy.flatten(), torch.full((gx.numel(),), -1.7)], 1))
    pts = torch.cat(parts) - torch.tensor([origin_x, 0.0, 0.0])
    return pts + 0.01 * torch.randn(pts.shape, generator=g)


def test_a_larger_extent_sees_the_structure_of_far_pairs():
    # scans 30 m apart along a street: the right placement and one 10 m short lay the same walls
    # within 40 m of the target; only the street's end, 55 m ahead, tells them apart (laid on the
    # target's end wall, or in the free street before it)
    src, tgt = _dead_end(30.0, 0)[None], _dead_end(0.0, 1)[None]
    mask_s, mask_t = torch.ones(src.shape[:2], dtype=torch.bool), torch.ones(tgt.shape[:2], dtype=torch.bool)
    T = torch.stack([_shift(0.0), _shift(0.0)])
    T[0, 0, 3], T[1, 0, 3] = 30.0, 20.0
    near, far = (FreeSpaceCheck(extent=e, prior=10.0, both_ways=False)(src, mask_s, tgt, mask_t, T[None])[0]
                 for e in (40.0, 60.0))
    assert abs(float(near[0] - near[1])) < 1e-6  # a tie within 40 m
    assert float(far[0]) > float(far[1]) + 0.02  # the end wall on the end wall, not in the street


def test_the_margin_score_counts_overlap_less_the_structure_laid_in_seen_free_space():
    src, tgt = _street(0)[None], _street(1)[None]
    mask_s, mask_t = torch.ones(src.shape[:2], dtype=torch.bool), torch.ones(tgt.shape[:2], dtype=torch.bool)
    T = torch.stack([_shift(0.0), _shift(8.0)])[None]
    T_bad = T.clone()
    T_bad[0, 1, 0, 0] = math.nan
    for both in (False, True):
        margin = FreeSpaceCheck(score="margin", free_weight=0.5, both_ways=both)
        got = margin(src, mask_s, tgt, mask_t, T)[0]
        overlap, free, _ = margin._counts(src, mask_s, tgt, mask_t, T)  # free: the margin's violations
        if both:
            back = margin._counts(tgt, mask_t, src, mask_s, torch.linalg.inv(T))
            overlap, free = overlap + back[0], free + back[1]
        assert torch.allclose(got, (overlap - 0.5 * free)[0])
        assert float(free[0, 0]) == 0.0 and float(free[0, 1]) > 20  # a wall in the street the target saw down
        assert float(got[0]) > float(got[1])
        assert float(margin(src, mask_s, tgt, mask_t, T_bad)[0, 1]) == float("-inf")  # never picked
    # the violations of the ratio also count the target's own structure seen past; "free" does not
    _, violations, _ = FreeSpaceCheck()._counts(src, mask_s, tgt, mask_t, T)
    _, free, _ = FreeSpaceCheck(score="margin")._counts(src, mask_s, tgt, mask_t, T)
    assert bool((free <= violations).all())
    with pytest.raises(ValueError, match="score"):
        FreeSpaceCheck(score="difference")


def test_bad_input_is_named():
    check = FreeSpaceCheck()
    src, mask = torch.zeros(1, 10, 3), torch.ones(1, 10, dtype=torch.bool)
    with pytest.raises(ValueError, match="transforms must be"):
        check(src, mask, src, mask, torch.eye(4)[None])
    with pytest.raises(ValueError, match="FreeSpaceCheck"):
        FreeSpaceCheck(margin=-1.0)


def test_the_far_search_picks_with_it_in_the_recipe():
    import recipes
    from recipes.configs import RegFormerConfig

    model = recipes.create_model("regformer_pp_kitti_bev", pretrained=False, bev_far_judge="free_space")
    assert isinstance(model.coarse_search.pick, FreeSpaceCheck)
    assert model.coarse_search.judge is model.confidence  # the confidence still decides the retry
    with pytest.raises(ValueError, match="bev_far_judge"):
        RegFormerConfig(bev_far_judge="nearest")
    # where the confidence doubts, with a prior: the settings reach the modules
    model = recipes.create_model("regformer_pp_kitti_bev", pretrained=False, bev_far_judge="free_space",
                                 bev_pick_below=0.25, bev_free_space_prior=10.0)
    assert model.coarse_search.pick_below == 0.25 and model.coarse_search.pick.prior == 10.0
    assert model.coarse_search.pick.both_ways  # the default: both scans' free space
    one_way = recipes.create_model("regformer_pp_kitti_bev", pretrained=False, bev_far_judge="free_space",
                                   bev_free_space_both_ways=False)
    assert not one_way.coarse_search.pick.both_ways
    assert model.coarse_search.pick.extent == model.config.bev_extent  # by default, the search's maps
    wide = recipes.create_model("regformer_pp_kitti_bev", pretrained=False, bev_far_judge="free_space",
                                bev_free_space_extent=60.0)
    assert wide.coarse_search.pick.extent == 60.0
    with pytest.raises(ValueError, match="bev_free_space_extent"):
        RegFormerConfig(bev_free_space_extent=0.0)
    margin = recipes.create_model("regformer_pp_kitti_bev", pretrained=False, bev_far_judge="free_space",
                                  bev_free_space_score="margin", bev_free_space_weight=0.25)
    assert margin.coarse_search.pick.score == "margin" and margin.coarse_search.pick.free_weight == 0.25
    assert model.coarse_search.pick.score == "ratio"  # the default
    # the bundled recipe picks by the margin, on the far search's maps
    planes = recipes.create_model("regformer_pp_kitti_bev_planes", pretrained=False).coarse_search.pick
    assert (planes.score, planes.free_weight, planes.extent) == ("margin", 0.5, 60.0)
    with pytest.raises(ValueError, match="bev_free_space_score"):
        RegFormerConfig(bev_free_space_score="difference")
    for bad in (dict(bev_pick_below=1.5), dict(bev_free_space_prior=0.0)):
        with pytest.raises(ValueError, match="bev_pick_below"):
            RegFormerConfig(**bad)


def test_a_prior_holds_down_a_pose_that_lays_few_cells():
    src, tgt = _street(0)[None], _street(1)[None]
    mask_s, mask_t = torch.ones(src.shape[:2], dtype=torch.bool), torch.ones(tgt.shape[:2], dtype=torch.bool)
    few = (src[..., 1] < -5.8) & (src[..., 0] < -27.0)  # three metres of one wall: a few cells
    T = _shift(0.0)[None, None]
    bare, held = FreeSpaceCheck(both_ways=False), FreeSpaceCheck(prior=10.0, both_ways=False)  # the source's view
    full_bare, full_held = float(bare(src, mask_s, tgt, mask_t, T)), float(held(src, mask_s, tgt, mask_t, T))
    few_bare, few_held = float(bare(src, few, tgt, mask_t, T)), float(held(src, few, tgt, mask_t, T))
    assert full_held > 0.8 and abs(full_bare - full_held) < 0.1  # many cells: the prior hardly matters
    # a few cells and no violation: by the bare ratio nearly the whole street's score, held down by the prior
    assert few_bare > 0.9 * full_bare and few_held < 0.6 * full_held
    with pytest.raises(ValueError, match="prior"):
        FreeSpaceCheck(prior=0.0)


def _one_wall(seed: int = 2) -> torch.Tensor:
    """An open square seen from the origin: one wall at y = 6 m (x in [0, 20)) and ground out to
    30 m on this side of it, so the sensor saw free space where the street's other wall (y = -6 m) stands."""
    g = torch.Generator().manual_seed(seed)
    x = torch.arange(0.0, 20.0, 0.25)
    wall = [torch.stack([x, torch.full_like(x, 6.0), torch.full_like(x, float(z))], 1)
            for z in torch.arange(-1.5, 2.0, 0.25)]
    r, az = torch.meshgrid(torch.arange(2.0, 30.0, 0.5), torch.arange(0.0, 2 * math.pi, 0.02), indexing="ij")
    ground = torch.stack([r * torch.cos(az), r * torch.sin(az), torch.full_like(r, -1.7)], -1).reshape(-1, 3)
    ground = ground[ground[:, 1] < 5.5]  # nothing seen past the wall
    pts = torch.cat(wall + [ground])
    return pts + 0.01 * torch.randn(pts.shape, generator=g)


def test_both_ways_sees_the_target_standing_in_the_source_free_space():
    src, tgt = _one_wall()[None], _street(1)[None]
    mask_s, mask_t = torch.ones(src.shape[:2], dtype=torch.bool), torch.ones(tgt.shape[:2], dtype=torch.bool)
    T = _shift(0.0)[None, None]
    one_way = float(FreeSpaceCheck(both_ways=False)(src, mask_s, tgt, mask_t, T))
    both = float(FreeSpaceCheck()(src, mask_s, tgt, mask_t, T))
    assert one_way > 0.8  # the source's one wall lies on the target's, nothing in the target's street
    assert both < 0.6  # the target's other wall stands where the source saw the ground through
    # both ways, a pose scores as its inverse with the scans swapped
    a, b = _street(0)[None], _street(1)[None]
    ma, mb = torch.ones(a.shape[:2], dtype=torch.bool), torch.ones(b.shape[:2], dtype=torch.bool)
    c, s_ = math.cos(0.3), math.sin(0.3)
    M = torch.tensor([[c, -s_, 0.0, 2.0], [s_, c, 0.0, -3.0], [0.0, 0.0, 1.0, 0.1], [0.0, 0.0, 0.0, 1.0]])
    check = FreeSpaceCheck(prior=10.0)
    forward = check(a, ma, b, mb, torch.stack([M, _shift(8.0)])[None])
    backward = check(b, mb, a, ma, torch.stack([torch.linalg.inv(M), _shift(-8.0)])[None])
    assert torch.allclose(forward, backward, atol=0.02), (forward, backward)
