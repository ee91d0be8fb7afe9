"""The classical pipelines: coarse-to-fine GICP beyond single-scale GICP's reach, the GICP polish
of another method's estimate (``--refine gicp``), names and errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from lidarreg.evaluation.baselines import (
    BASELINES,
    MULTISCALE_STAGES,
    REFINE_STAGES,
    MultiScaleGICP,
    Refined,
    SmallGICP,
    baseline_name,
    make_baseline,
    make_refiner,
)
from lidarreg.evaluation.metrics import registration_errors


def rte(T: np.ndarray, gt: np.ndarray) -> float:
    """RTE (m) of one (4, 4) estimate."""
    return float(registration_errors(T, gt)[0][0])


def rre(T: np.ndarray, gt: np.ndarray) -> float:
    """RRE (degrees) of one (4, 4) estimate."""
    return float(registration_errors(T, gt)[1][0])


@pytest.fixture(scope="module")
def far_pair():
    """A simulated VLP-16 pair 10 frames (3.6 m) apart that GICP from the identity misses."""
    from lidarreg.data.sim import SimulatedPairs

    ds = SimulatedPairs("vlp16", frame_gap=10, seed=4, length=3, pairs_per_world=3, stride=8)
    src, tgt, T = ds[2]
    return src.numpy(), tgt.numpy(), T.numpy().astype(np.float64)


@pytest.fixture(scope="module")
def near_pair():
    """A simulated VLP-16 pair 3 frames apart (both GICP variants converge from the identity)."""
    from lidarreg.data.sim import SimulatedPairs

    src, tgt, T = SimulatedPairs("vlp16", frame_gap=3, seed=2, length=1)[0]
    return src.numpy(), tgt.numpy(), T.numpy().astype(np.float64)


class TruthPlusOffset:
    """A stand-in network: the pair's ground truth, moved by 1 m along x and turned by 2 deg about z."""

    name = "fake"
    uses_init = False

    def __init__(self, truth: np.ndarray) -> None:
        self.truth = truth
        self.seen_init = "not called"

    def __call__(self, source, target, init=None):
        self.seen_init = init
        a = np.deg2rad(2.0)
        E = np.eye(4)
        E[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        E[:3, 3] = [1.0, 0.0, 0.0]
        return E @ self.truth


# ------------------------------------------------------------------------- multi-scale GICP
def test_multiscale_gicp_recovers_a_pair_single_scale_gicp_misses(far_pair):
    src, tgt, gt = far_pair
    assert np.linalg.norm(gt[:3, 3]) > 3.0  # a 10-frame motion, beyond the 1 m correspondences
    single = make_baseline("gicp")(src, tgt)
    assert rte(single, gt) > 2.0  # stuck in a local minimum: a failed pair
    multi = make_baseline("gicp-multiscale")(src, tgt)
    assert rte(multi, gt) < 0.1 and rre(multi, gt) < 0.5
    assert multi.shape == (4, 4) and multi.dtype == np.float64


def test_multiscale_gicp_keeps_single_scale_accuracy_on_small_motions(near_pair):
    src, tgt, gt = near_pair
    single = make_baseline("gicp")(src, tgt)
    multi = make_baseline("gicp-multiscale")(src, tgt)
    assert rte(single, gt) < 0.05
    assert rte(multi, gt) < 0.05 and rre(multi, gt) < 0.2
    # from the ground truth it stays there
    assert rte(make_baseline("gicp-multiscale")(src, tgt, gt), gt) < 0.05


def test_multiscale_gicp_stages_and_names():
    m = make_baseline("gicp-multiscale")
    assert isinstance(m, MultiScaleGICP) and m.name == "gicp-multiscale" and m.uses_init
    assert m.stages == MULTISCALE_STAGES == ((3.0, 15.0), (1.5, 6.0), (0.5, 2.0), (0.25, 1.0))
    # every stage is the single-scale method with that stage's voxel and distance
    assert [(s.voxel, s.max_corr, s.max_iterations) for s in m._stages] == [(v, c, 50) for v, c in MULTISCALE_STAGES]
    assert all(isinstance(s, SmallGICP) and s.registration_type == "gicp" for s in m._stages)
    assert "gicp-multiscale" in BASELINES
    for alias in ("gicp_multiscale", "multiscale-gicp"):
        assert baseline_name(alias) == "gicp-multiscale"
        assert isinstance(make_baseline(alias), MultiScaleGICP)
    assert baseline_name("kiss_icp") == "kiss-icp" and baseline_name("pretrained") is None
    assert baseline_name(None) is None
    icp = MultiScaleGICP(stages=((2.0, 8.0), (0.5, 1.0)), registration_type="icp", name="icp-2")
    assert icp.name == "icp-2" and [s.registration_type for s in icp._stages] == ["icp", "icp"]


def test_multiscale_gicp_errors(near_pair):
    with pytest.raises(ValueError, match="stages"):
        MultiScaleGICP(stages=())
    with pytest.raises(ValueError, match="stages"):
        MultiScaleGICP(stages=((1.0, 2.0, 3.0),))
    with pytest.raises(ValueError, match="voxel and max_corr must be positive"):
        MultiScaleGICP(stages=((1.0, 2.0), (-0.5, 1.0)))
    with pytest.raises(ValueError, match="registration_type"):
        MultiScaleGICP(registration_type="ndt")
    with pytest.raises(ValueError, match="source: no points"):
        make_baseline("gicp-multiscale")(np.zeros((0, 3)), near_pair[1])
    with pytest.raises(ValueError, match="init"):
        make_baseline("gicp-multiscale")(near_pair[0], near_pair[1], np.eye(3))


# ---------------------------------------------------------------------------------- refine
def test_gicp_polish_pulls_a_1m_off_estimate_onto_the_truth(far_pair):
    src, tgt, gt = far_pair
    fake = TruthPlusOffset(gt)
    assert rte(fake(src, tgt), gt) > 0.9 and rre(fake(src, tgt), gt) == pytest.approx(2.0, abs=1e-6)
    polished = Refined(fake, make_refiner("gicp"))
    T = polished(src, tgt)
    assert rte(T, gt) < 0.05 and rre(T, gt) < 0.2
    assert polished.name == "fake + gicp" and polished.uses_init is False
    # the init goes to the method, the refiner starts from the method's estimate
    init = np.eye(4)
    init[0, 3] = 0.5
    polished(src, tgt, init)
    np.testing.assert_array_equal(fake.seen_init, init)


def test_refiner_and_refined_details(near_pair):
    r = make_refiner("gicp")
    assert isinstance(r, MultiScaleGICP) and r.name == "gicp" and r.stages == REFINE_STAGES == ((1.0, 3.0), (0.25, 1.0))
    assert make_refiner("gicp", max_iterations=20)._stages[0].max_iterations == 20
    with pytest.raises(ValueError, match="unknown refiner 'ndt'"):
        make_refiner("ndt")
    gicp = make_baseline("gicp")
    assert Refined(gicp, r).uses_init is True and Refined(gicp, r, name="x").name == "x"

    def broken(source, target, init=None):
        return np.full((4, 4), np.nan)

    # a failed estimate stays a failure (nothing to start GICP from)
    out = Refined(broken, r)(near_pair[0], near_pair[1])
    assert out.shape == (4, 4) and np.isnan(out).all()
    assert Refined(broken, r).name == "broken + gicp"


def test_kiss_icp_is_a_pairwise_method_or_a_clear_import_error(monkeypatch, near_pair):
    try:
        import kiss_icp  # noqa: F401
    except ImportError:
        pass
    else:
        m = make_baseline("kiss-icp")
        src, tgt, gt = near_pair
        T = m(src, tgt)
        assert m.name == "kiss-icp" and rte(T, gt) < 0.2
    monkeypatch.setitem(sys.modules, "kiss_icp", None)
    with pytest.raises(ImportError, match="pip install kiss-icp"):
        make_baseline("kiss-icp")


# ------------------------------------------------------------------------- the BEV search alone
@pytest.fixture(scope="module")
def hdl64_pair():
    """A simulated HDL-64 pair 10 frames apart (seed 1000, the demo's drive)."""
    from lidarreg.data.sim import Simulator

    frames = Simulator("hdl64", seed=1000).sequence(11)
    (src, Ps), (tgt, Pt) = frames[0], frames[10]
    return src, tgt, np.linalg.inv(Pt) @ Ps


def test_bev_search_is_the_bundled_networks_search_without_its_learned_layers(hdl64_pair):
    import torch

    import recipes
    from lidarreg.evaluation.baselines import BEVSearchRegistration

    src, tgt, gt = hdl64_pair
    method = make_baseline("bev-search")
    assert isinstance(method, BEVSearchRegistration) and method.name == "bev-search" and "bev-search" in BASELINES
    assert baseline_name("bev_search") == "bev-search" and not method.uses_init
    T = method(src, tgt)
    assert T.shape == (4, 4) and T.dtype == np.float64
    assert rte(T, gt) < 1.0 and rre(T, gt) < 1.0
    # the settings are read from the weights: the same modules as the network's
    net = recipes.load_pretrained()
    assert repr(method.search) == repr(net.coarse_search) and method.search.full_circle
    assert method.search.tilt == net.config.bev_tilt == "ground"
    with torch.no_grad():
        out = net([torch.from_numpy(src[:, :3])], [torch.from_numpy(tgt[:, :3])])
    # level 3 of the network: the search's rotation (levelled by the ground; the yaw candidates start
    # at the head's yaw instead of the identity's, so within a yaw step) and the search's translation
    # plus the head's learned residual
    T3 = out.transforms[3][0].double().numpy()
    assert rre(T3, T) < 1.5 and rte(T3, T) < 0.5
    e = method.estimate(src, tgt)
    assert np.array_equal(e.transform, T) and e.accepted and 0.45 < e.confidence <= 1.0
    # an init moves the source first and is composed after
    init = np.eye(4)
    init[:3, 3] = [2.0, -1.0, 0.0]
    assert rte(method(src, tgt, init), gt) < 1.0


def test_bev_search_rejects_weights_without_a_search():
    from lidarreg.evaluation.baselines import BEVSearchRegistration

    import recipes

    with pytest.raises(ValueError, match="no BEV search"):
        BEVSearchRegistration(model=recipes.create_model("regformer_pp_kitti"))
