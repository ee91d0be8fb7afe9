"""The confidence of a pose (lidarreg.layers.confidence) and its summaries: the true pose scores
high, wrong and non-overlapping poses low, cropped scans as high as full ones; AUROC by hand;
every method and the bundled network report one, and the commands show it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from lidarreg.evaluation.metrics import auroc, summarize_confidence
from lidarreg.layers.confidence import DEFAULT_THRESHOLD, PoseConfidence
from tests.test_bev_search import _pair, _rz


def _bundled_identity() -> tuple[str, str, int]:
    """(recipe, sensor, output level) of the bundled network, as `register --json` reports them."""
    import recipes

    model = recipes.load_pretrained()
    return model.checkpoint_spec().name, model.config.sensor, model.config.output_level


def _conf(pc, src, tgt, T):
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    s, t = src[None], tgt[None]
    return float(pc(s, ones(s), t, ones(t), T[None].float())[0])


def _moved(T, dx=0.0, dy=0.0, yaw=0.0):
    M = torch.eye(4)
    M[:3, :3] = _rz(yaw)
    M[0, 3], M[1, 3] = dx, dy
    return M @ T


def test_the_true_pose_scores_high_and_wrong_poses_low():
    src, tgt, T = _pair(3, 7.0, (-9.5, 1.2))
    pc = PoseConfidence()
    true = _conf(pc, src, tgt, T)
    assert true > 0.7 and pc.accept(torch.tensor([true]))[0]
    assert _conf(pc, src, tgt, _moved(T, 0.4, -0.3, 0.5)) > 0.6  # within a cell of the truth
    for wrong in (_moved(T, 6.0), _moved(T, 0.0, -9.0), _moved(T, yaw=90.0), _moved(T, yaw=180.0)):
        c = _conf(pc, src, tgt, wrong)
        assert c < DEFAULT_THRESHOLD and c < 0.5 * true
    # scans that do not overlap at all: nothing to lay onto each other
    assert _conf(pc, src, tgt, _moved(T, 500.0)) == 0.0
    bad = T.clone()
    bad[0, 3] = float("nan")
    assert _conf(pc, src, tgt, bad) == 0.0


def test_a_cropped_scan_scores_as_its_overlap_not_its_size():
    src, tgt, T = _pair(4, -5.0, (6.0, 2.0))
    pc = PoseConfidence()
    full = _conf(pc, src, tgt, T)
    az = torch.atan2(src[:, 1], src[:, 0])
    quarter = src[(az > 0) & (az < math.pi / 2)]
    assert _conf(pc, quarter, tgt, T) > 0.8 * full
    assert _conf(pc, quarter, tgt, _moved(T, 8.0, 4.0)) < DEFAULT_THRESHOLD


def test_few_cells_cannot_score_high_by_chance():
    # a pole and a wall: two structure cells that the pose lays onto each other exactly
    pole = torch.tensor([[3.2, -4.6, z] for z in np.linspace(-1.7, 2.0, 20)] +
                        [[-6.5, 2.5, z] for z in np.linspace(-1.7, 2.0, 20)], dtype=torch.float32)
    assert _conf(PoseConfidence(), pole, pole, torch.eye(4)) < DEFAULT_THRESHOLD
    assert _conf(PoseConfidence(prior=0.0, rival_shift=0.0), pole, pole, torch.eye(4)) == 1.0
    # and two cells are as well laid onto each other by the turn that swaps them: a rival
    assert _conf(PoseConfidence(prior=0.0), pole, pole, torch.eye(4)) == 0.5


def _facades(starts, length: float = 3.0, lateral: float = 6.0) -> torch.Tensor:
    """Houses ``length`` m long along x (starting at the given x, metres) and 2 m deep on both
    sides of a street."""
    z = np.linspace(-1.7, 2.0, 8)
    pts = [[x0 + dx, side * (lateral + dy), h] for side in (1.0, -1.0)
           for x0 in starts for dx in np.arange(0.25, length, 0.5) for dy in (0.25, 1.25) for h in z]
    return torch.tensor(pts, dtype=torch.float32)


def test_rivals_are_the_best_placements_away_from_the_pose():
    src, tgt, T = _pair(3, 7.0, (-9.5, 1.2))
    pc = PoseConfidence()
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    from lidarreg.layers.bev_search import bev_structure_map

    kw = dict(cell=1.0, extent=40.0, min_height=0.3)
    moved = src[None] @ T[:3, :3].T + T[:3, 3]
    smap = bev_structure_map(moved, ones(moved), **kw)[0]
    tmap = bev_structure_map(tgt[None], ones(tgt[None]), **kw)[0]
    rival = float(pc.rivals(smap[None], tmap[None])[0])
    # by hand: the set cells' centres turned about the map's centre (every 3 degrees), moved to
    # the cell they fall in, and counted on the target's cells for every shift within 16 cells,
    # the placements within 10 degrees and 3 cells of the pose left out
    cells = np.argwhere(smap.numpy() > 0) + 0.5 - 40.0
    target = tmap.numpy() > 0
    di, dj = (d.ravel() for d in np.meshgrid(np.arange(-16, 17), np.arange(-16, 17), indexing="ij"))
    best = 0
    for psi in np.arange(120) * (2 * np.pi / 120) - np.pi:
        c, s_ = np.cos(np.float32(psi)), np.sin(np.float32(psi))
        turned = np.floor(np.stack([c * cells[:, 0] - s_ * cells[:, 1], s_ * cells[:, 0] + c * cells[:, 1]], 1) + 40.0)
        turned = np.unique(turned[((turned >= 0) & (turned < 80)).all(1)].astype(int), axis=0)
        i, j = turned[:, 0][None] + di[:, None], turned[:, 1][None] + dj[:, None]  # (shifts, cells)
        inside = (i >= 0) & (i < 80) & (j >= 0) & (j < 80)
        counts = (target[i.clip(0, 79), j.clip(0, 79)] & inside).sum(1)
        if abs(np.degrees(psi)) < 10.0:
            counts[(np.abs(di) <= 3) & (np.abs(dj) <= 3)] = 0
        best = max(best, int(counts.max()))
    assert rival == best > 0
    share = _conf(PoseConfidence(rival_shift=0.0), src, tgt, T)
    overlap = float((smap * tmap).sum())
    assert _conf(pc, src, tgt, T) == pytest.approx(share * min(1.0, overlap / (2.0 * rival)), rel=1e-6)


def test_a_pose_with_an_equal_rival_loses_half_its_share():
    # a street of identical facades every 8 m: the pose one house off lays as much structure as the truth
    regular = np.arange(-36.0, 36.0, 8.0) + 0.3
    street = _facades(regular)
    part = street[street[:, 0].abs() < 21.0]  # the source sees the middle houses only
    T = torch.eye(4)
    share = _conf(PoseConfidence(rival_shift=0.0), part, street, T)
    assert share > 0.5
    assert _conf(PoseConfidence(), part, street, T) == pytest.approx(0.5 * share)
    assert _conf(PoseConfidence(rival_shift=0.0), part, street, _moved(T, 8.0)) == pytest.approx(share)
    # a scene of varied structure: the truth has no rival near its overlap, and keeps its share
    src, tgt, T = _pair(4, -5.0, (6.0, 2.0))
    share = _conf(PoseConfidence(rival_shift=0.0), src, tgt, T)
    assert share > 0.8 and _conf(PoseConfidence(), src, tgt, T) == share


def test_candidates_of_a_pair_score_as_pairs_of_their_own():
    src, tgt, T = _pair(3, 7.0, (-9.5, 1.2))
    pc = PoseConfidence()
    cands = torch.stack([T, _moved(T, 6.0), _moved(T, yaw=90.0), _moved(T, 0.4, -0.3, 0.5)])
    bad = cands[1].clone()
    bad[0, 3] = float("nan")
    cands = torch.cat([cands, bad[None]])
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    s, t = src[None], tgt[None]
    scores = pc(s, ones(s), t, ones(t), cands[None])
    assert scores.shape == (1, 5)
    assert torch.equal(scores[0], torch.tensor([_conf(pc, src, tgt, c) for c in cands]))
    assert int(scores.argmax()) == 0 and scores[0, 4] == 0.0
    with pytest.raises(ValueError, match=r"\(B, K, 4, 4\)"):
        pc(s, ones(s), t, ones(t), cands[None, :, :3])


def test_above_decides_every_comparison_exactly_and_skips_rivals_below_it():
    """With ``above``, a pose whose confidence is above its entry gets its confidence; every
    other result is at most its entry (and at least the confidence: the share bounds it), so
    ``result > above`` is ``confidence > above`` for every pose. Where the share is below
    ``above`` no rival search runs."""
    src, tgt, T = _pair(3, 7.0, (-9.5, 1.2))
    pc = PoseConfidence()
    cands = torch.stack([T, _moved(T, 6.0), _moved(T, yaw=90.0), _moved(T, 0.4, -0.3, 0.5), _moved(T, 0.0, -9.0)])
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    s, t = src[None], tgt[None]
    exact = pc(s, ones(s), t, ones(t), cands[None])
    calls = []
    rivals = pc.rivals
    pc.rivals = lambda smap, tmap: calls.append(smap.shape[0]) or rivals(smap, tmap)
    searched = {}
    for level in (0.0, 0.1, 0.3, 0.6, 0.9, 1.0):
        above = torch.full_like(exact, level)
        calls.clear()
        got = pc(s, ones(s), t, ones(t), cands[None], above=above)
        searched[level] = sum(calls)
        assert torch.equal(got > above, exact > above)
        assert torch.equal(got[exact > above], exact[exact > above])
        assert bool((got >= exact).all()) and bool((got[exact <= above] <= level).all())
    assert searched[0.0] == 5 and searched[1.0] == 0  # every pose's share is above 0, none above 1
    with pytest.raises(ValueError, match="above"):
        pc(s, ones(s), t, ones(t), cands[None], above=torch.zeros(5))


def test_a_target_map_drawn_once_scores_alike():
    src, tgt, T = _pair(3, 7.0, (-9.5, 1.2))
    pc = PoseConfidence()
    ones = lambda x: torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
    s, t = src[None], tgt[None]
    tmap = pc.target_map(t, ones(t))
    assert tmap.shape == (1, 80, 80) and int(tmap.sum()) > 50
    for pose in (T, _moved(T, 6.0), _moved(T, yaw=90.0)):
        want = pc(s, ones(s), t, ones(t), pose[None].float())
        assert torch.equal(pc(s, ones(s), t, ones(t), pose[None].float(), target_map=tmap), want)
    cands = torch.stack([T, _moved(T, 6.0)])[None].float()
    assert torch.equal(pc(s, ones(s), t, ones(t), cands, target_map=tmap), pc(s, ones(s), t, ones(t), cands))
    with pytest.raises(ValueError, match="target_map"):
        pc(s, ones(s), t, ones(t), T[None].float(), target_map=tmap[:, :40])


def test_rival_settings_are_checked():
    for bad in (dict(rival_shift=-1.0), dict(rival_yaw_step_deg=0.0), dict(margin=0.0), dict(exclude_shift=-1.0)):
        with pytest.raises(ValueError, match="rival_shift"):
            PoseConfidence(**bad)


def test_bad_input_is_named():
    src, tgt, T = _pair(3, 0.0, (1.0, 0.0))
    pc = PoseConfidence()
    ones = torch.ones(1, src.shape[0], dtype=torch.bool)
    with pytest.raises(ValueError, match="transform"):
        pc(src[None], ones, tgt[None], torch.ones(1, tgt.shape[0], dtype=torch.bool), T[:3].float()[None])
    with pytest.raises(ValueError, match="threshold"):
        PoseConfidence(threshold=1.5)
    with pytest.raises(ValueError, match="prior"):
        PoseConfidence(prior=-1.0)


def test_auroc_against_a_hand_case_and_the_pairwise_definition():
    assert auroc([0.9, 0.8, 0.3, 0.1], [1, 1, 0, 0]) == 1.0
    assert auroc([0.9, 0.2, 0.3, 0.1], [1, 1, 0, 0]) == 0.75  # 3 of the 4 (success, failure) pairs ordered
    assert auroc([0.1, 0.2, 0.8, 0.9], [1, 1, 0, 0]) == 0.0
    assert auroc([0.5, 0.5, 0.5], [1, 0, 0]) == 0.5  # ties count half
    assert math.isnan(auroc([0.5, 0.6], [1, 1]))
    rng = np.random.default_rng(0)
    s = rng.integers(0, 10, 60) / 10.0  # many ties
    y = rng.random(60) < 0.4
    pos, neg = s[y], s[~y]
    pairwise = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg))
    assert auroc(s, y) == pytest.approx(pairwise, abs=1e-12)
    with pytest.raises(ValueError, match="same length"):
        auroc([0.1, 0.2], [True])


def test_confidence_summary_counts():
    c = summarize_confidence([0.9, 0.8, 0.2, 0.6, 0.1], [True, True, False, True, False], [True, True, True, False, False])
    assert (c.successes, c.failures) == (3, 2)
    assert c.accepted == pytest.approx(0.6) and c.accepted_successes == pytest.approx(2 / 3)
    assert c.accepted_failures == pytest.approx(0.5) and c.auroc == pytest.approx(5 / 6)
    assert "AUROC 0.833" in c.format() and c.to_dict()["failures"] == 2


# --------------------------------------------------------------------- methods and commands
@pytest.fixture(scope="module")
def hdl64_pair():
    """A simulated HDL-64 pair 10 frames apart (seed 1000, the demo's drive) and the truth."""
    from lidarreg.data.sim import Simulator

    frames = Simulator("hdl64", seed=1000).sequence(11)
    (src, Ps), (tgt, Pt) = frames[0], frames[10]
    return src, tgt, np.linalg.inv(Pt) @ Ps


def _far_away(points: np.ndarray) -> np.ndarray:
    out = points.copy()
    out[:, 0] += 400.0  # the same scan, 400 m away: nothing overlaps
    return out


def test_the_bundled_network_reports_a_confidence_in_inference(hdl64_pair):
    import recipes

    src, tgt, _ = hdl64_pair
    net = recipes.load_pretrained()
    with torch.no_grad():
        out = net([torch.from_numpy(src[:, :3])] * 2, [torch.from_numpy(tgt[:, :3]), torch.from_numpy(_far_away(tgt)[:, :3])])
    assert out.confidence.shape == (2,) and out.accepted.dtype == torch.bool
    assert out.confidence[0] > DEFAULT_THRESHOLD + 0.1 and out.accepted[0]
    assert out.confidence[1] < 0.1 and not out.accepted[1]
    net.train()
    assert net([torch.from_numpy(src[:, :3])], [torch.from_numpy(tgt[:, :3])]).confidence is None


@pytest.mark.slow
def test_every_method_gives_a_confidence(hdl64_pair):
    from lidarreg.evaluation.baselines import estimate, make_baseline
    from lidarreg.evaluation.harness import get_method

    src, tgt, gt = hdl64_pair
    for method in (make_baseline("gicp-multiscale"), get_method("pretrained"), get_method("bev-search"),
                   get_method("pretrained", refine="gicp")):
        e = estimate(method, src, tgt)
        assert e.accepted and DEFAULT_THRESHOLD + 0.1 < e.confidence <= 1.0, method.name
        far = estimate(method, src, _far_away(tgt))
        assert not far.accepted and far.confidence < DEFAULT_THRESHOLD, method.name
    # GICP from the identity does not reach a pair 10 m apart, and its confidence says so
    e = estimate(make_baseline("gicp"), src, tgt)
    assert np.linalg.norm(e.transform[:3, 3] - gt[:3, 3]) > 2.0 and not e.accepted


def test_register_json_says_what_it_did_and_warns_when_not_accepted(tmp_path, hdl64_pair):
    from typer.testing import CliRunner

    from lidarreg.cli import app
    from lidarreg.data.io import write_points

    src, tgt, _ = hdl64_pair
    a, b, c = tmp_path / "a.bin", tmp_path / "b.bin", tmp_path / "c.bin"
    write_points(a, src)
    write_points(b, tgt)
    write_points(c, _far_away(tgt))
    runner = CliRunner()
    res = runner.invoke(app, ["register", str(a), str(b), "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout[res.stdout.index("{"):])
    assert data["accepted"] is True and DEFAULT_THRESHOLD + 0.1 < data["confidence"] <= 1.0
    assert (data["model"], data["sensor"], data["output_level"]) == _bundled_identity()
    assert data["warnings"] == []
    res = runner.invoke(app, ["register", str(a), str(c)])
    assert res.exit_code == 0
    assert "warning: the pose is not accepted" in res.stderr and "NOT accepted" in res.stdout
    assert "sensor hdl64" in res.stdout


def test_eval_and_odometry_report_the_confidence(tmp_path, hdl64_pair):
    from lidarreg.data.datasets import KITTIOdometry
    from lidarreg.evaluation.harness import evaluate
    from lidarreg.evaluation.odometry import PairwiseOdometry, run_odometry
    from lidarreg.data.sim import write_kitti_sequence

    src, tgt, gt = hdl64_pair

    def the_truth(source, target, init=None):
        return gt

    the_truth.name = "the-truth"
    folder = tmp_path / "seq"
    write_kitti_sequence(folder, [(src, np.linalg.inv(gt)), (tgt, np.eye(4)), (_far_away(tgt), np.eye(4))])
    from lidarreg.data.pairs import Pair

    # the second pair's scans do not overlap: the same "right" transform is not accepted there
    res = evaluate(KITTIOdometry(folder), [Pair(0, 1, gt), Pair(2, 1, gt)], the_truth, warmup=0)
    assert [r.accepted for r in res.records] == [True, False] and all(r.success for r in res.records)
    c = res.confidence
    assert (c.successes, c.failures, c.accepted_successes) == (2, 0, 0.5) and math.isnan(c.auroc)
    out = res.to_dict(pairs=True)
    assert out["confidence"]["accepted_successes"] == 0.5 and out["confidence"]["auroc"] is None
    assert [p["accepted"] for p in out["per_pair"]] == [True, False] and "AUROC n/a" in res.format()
    # odometry: the motion to a frame that is not accepted is marked
    odo = PairwiseOdometry(lambda s, t, init=None: np.eye(4))
    run_odometry([src, src, _far_away(src)], odo)
    assert odo.accepted == [True, True, False] and odo.confidences[2] < DEFAULT_THRESHOLD


# ------------------------------------------------------------------ register says what it did
def test_the_search_reads_every_point_not_only_the_projected_ones():
    import lidarreg
    import recipes

    sensor = lidarreg.Sensor(32, 512, 3.0, -25.0, 80.0, rows="elevation", name="small32x512")
    net = recipes.create_model("regformer_pp_kitti_bev", sensor=sensor).eval()
    seen = []
    search = net.coarse_search.forward
    net.coarse_search.forward = lambda *a: seen.append([x.shape for x in a[:4]] + [int(a[1].sum())]) or search(*a)
    src, tgt, _ = _pair(3, 5.0, (4.0, 1.0))
    src = torch.cat([src, torch.tensor([[5.0, 0.0, 30.0], [float("nan"), 0.0, 0.0]])])  # far above the field of view
    with torch.no_grad():
        net([src], [tgt])
    (s_shape, _, t_shape, _, valid), = seen
    n = max(src.shape[0], tgt.shape[0])  # both padded to one size (one batch for the search)
    assert s_shape == (1, n, 3) and t_shape == (1, n, 3)
    assert valid == src.shape[0] - 1  # every finite point, not the 32 x 512 pixels the projection keeps
    seen.clear()
    with torch.no_grad():  # given range images, the search reads their pixels
        net(net.project([src]), net.project([tgt]))
    assert seen[0][0] == (1, 32 * 512, 3)


def test_the_fallback_keeps_the_coarse_pose_where_the_refined_one_lays_less_structure():
    import lidarreg
    import recipes
    from lidarreg.geometry import se3_to_qt

    sensor = lidarreg.Sensor(32, 512, 3.0, -25.0, 80.0, rows="elevation", name="small32x512")
    src, tgt, T = _pair(3, 5.0, (4.0, 1.0))
    start = se3_to_qt(T[None].float())  # the true pose as the coarse pose
    flat = lambda img: (img.xyz.flatten(1, 2), img.mask.flatten(1))  # noqa: E731
    for margin, shift in ((None, 6.0), (0.05, 6.0), (0.05, 0.0), (1.0, 6.0)):
        torch.manual_seed(0)
        net = recipes.create_model("regformer_pp_kitti_bev", sensor=sensor, refine_fallback_margin=margin).eval()
        refine = net.refiner.forward

        def moved(*a, refine=refine, shift=shift, **k):  # the refined poses, moved `shift` metres along x
            out = refine(*a, **k)
            out.poses[0] = (out.poses[0][0], out.poses[0][1] + torch.tensor([shift, 0.0, 0.0]))
            return out

        net.refiner.forward = moved
        with torch.no_grad():
            out = net([src], [tgt], init_pose=start)
            coarse, refined = out.transforms[3], out.transforms[0]
            s_img, t_img = net.project([src]), net.project([tgt])
            c_ref, c_coarse = (float(net.confidence(*flat(s_img), *flat(t_img), X)[0]) for X in (refined, coarse))
        assert torch.allclose(coarse, T[None].float(), atol=1e-4)
        back = margin is not None and c_coarse > c_ref + margin
        assert back == (margin == 0.05 and shift == 6.0), (margin, shift, c_ref, c_coarse)
        assert torch.equal(out.transform, coarse if back else refined)
        assert float(out.confidence[0]) == pytest.approx(c_coarse if back else c_ref, abs=1e-6)
    with pytest.raises(ValueError, match="refine_fallback_margin"):
        recipes.create_model("regformer_pp_kitti_bev", sensor=sensor, refine_fallback_margin=-0.1)


def test_register_names_a_sensor_mismatch_with_the_retained_fraction():
    from pathlib import Path

    from typer.testing import CliRunner

    from lidarreg.cli import app

    data = Path(__file__).resolve().parents[2] / "shared" / "data" / "fastgicp_pcd"
    if not data.is_dir():
        pytest.skip(f"the real scans are not there ({data})")
    a, b = sorted(data.glob("*.pcd"))
    res = CliRunner().invoke(app, ["register", str(a), str(b), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{"):])
    assert (out["model"], out["sensor"], out["output_level"]) == _bundled_identity()
    mismatch = [w for w in out["warnings"] if "does not fit the hdl64 sensor" in w]
    assert len(mismatch) == 2 and all("--sensor" in w and "hdl32" in w and "% of its points" in w for w in mismatch)
    assert "ring index" not in res.stderr  # the raw torch warning is not printed besides
