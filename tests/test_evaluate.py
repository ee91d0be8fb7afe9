"""The harness: every method on the same pairs, timed and scored by the same code."""

from __future__ import annotations

import pickle
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from lidarreg.evaluation.baselines import (
    KissICPRegistration,
    MultiScaleGICP,
    Refined,
    SmallGICP,
    make_baseline,
    make_refiner,
)
from lidarreg.data.datasets import KITTIOdometry
from lidarreg.evaluation.harness import (
    DataError,
    LearnedMethod,
    evaluate,
    evaluate_methods,
    get_method,
    open_kitti,
    parse_protocol,
    sequence_label,
)
from lidarreg.data.pairs import FrameGap, relative_transform


@pytest.fixture(scope="module")
def sim_seq(tmp_path_factory) -> Path:
    """25 frames of a VLP-16 drive (what `lidarreg simulate --frames 25 --seed 1 --sensor vlp16` writes)."""
    from lidarreg.data.sim import Simulator, write_kitti_sequence

    out = tmp_path_factory.mktemp("sim") / "seq"
    sim = Simulator("vlp16", seed=1)
    write_kitti_sequence(out, ((s.points, s.pose) for s in sim.scans(25)), times=sim.trajectory(25).times)
    return out


@pytest.fixture(scope="module")
def kitti_root(sim_seq, tmp_path_factory) -> Path:
    """The official layout (sequences/XX, poses/XX.txt) with the simulated drive as 08 and 09."""
    root = tmp_path_factory.mktemp("kitti")
    (root / "sequences").mkdir()
    (root / "poses").mkdir()
    for seq in ("08", "09"):
        (root / "sequences" / seq).symlink_to(sim_seq, target_is_directory=True)
        (root / "poses" / f"{seq}.txt").symlink_to(sim_seq / "poses.txt")
    return root


class Oracle:
    """Returns the ground truth of the pair (looked up by the clouds' identity)."""

    name = "oracle"
    uses_init = False

    def __init__(self, ds):
        self.ds = ds
        self.key = {}
        for i in range(len(ds)):
            self.key[ds[i].points[:5].tobytes()] = i

    def __call__(self, source, target, init=None):
        i, j = self.key[source[:5].tobytes()], self.key[target[:5].tobytes()]
        return relative_transform(self.ds.poses[i], self.ds.poses[j])


def identity(source, target, init=None):
    return np.eye(4)


def test_gicp_is_near_perfect_on_consecutive_frames(sim_seq):
    ds = KITTIOdometry(sim_seq)
    res = evaluate(ds, "consecutive", "gicp")
    s = res.summary
    assert s.pairs == 24 and len(res.records) == 24
    assert s.rr == 1.0 and s.successes == 24
    assert s.rte_mean_all < 0.1 and s.rre_mean_all < 0.5
    assert s.rte_mean_all == s.rte_mean_success  # every pair succeeded
    assert res.ms_per_pair > 0 and res.seconds_total == pytest.approx(sum(r.seconds for r in res.records))
    assert list(res.per_sequence) == ["seq"] and res.per_sequence["seq"].pairs == 24
    d = res.to_dict()
    for k in ("pairs", "rr", "rte_mean_success", "rre_mean_success", "rte_mean_all", "rre_mean_all", "ms_per_pair"):
        assert k in d
    assert "over all pairs" in res.format() and "ms/pair" in res.format()


def test_scoring_is_the_methods_error(sim_seq):
    """Identity estimates: RTE is the ground-truth translation, RRE its rotation angle; the oracle scores 0."""
    ds = KITTIOdometry(sim_seq)
    results = evaluate_methods(ds, FrameGap(3), [identity, Oracle(ds)], warmup=0)
    ident, oracle = results
    assert [(r.source_index, r.target_index) for r in ident.records] == [(r.source_index, r.target_index) for r in oracle.records]
    pairs = FrameGap(3).pairs(ds)
    np.testing.assert_allclose(ident.rte, [np.linalg.norm(p.T_source_to_target[:3, 3]) for p in pairs], rtol=1e-12)
    from scipy.spatial.transform import Rotation

    # (the LiDAR poses of a KITTI-format sequence are orthonormal to ~2e-7 only, through
    # calib.txt's Tr, so arccos((tr - 1) / 2) is off by ~1e-3 degrees here; scipy projects first)
    angles = [np.degrees(Rotation.from_matrix(p.T_source_to_target[:3, :3]).magnitude()) for p in pairs]
    np.testing.assert_allclose(ident.rre, angles, atol=1e-4)
    assert ident.summary.rr == 0.0  # the car drives ~1.4 m per frame: 3 frames > 2 m
    assert oracle.summary.rr == 1.0 and oracle.summary.rte_mean_all < 1e-9
    assert ident.method == "identity" and oracle.method == "oracle"


def test_rte_rre_thresholds_reach_the_summary(sim_seq):
    ds = KITTIOdometry(sim_seq)
    res = evaluate(ds, FrameGap(1), identity, rte_threshold=10.0, rre_threshold=10.0, warmup=0)
    assert res.summary.rr == 1.0 and res.summary.rte_threshold == 10.0
    res = evaluate(ds, FrameGap(1), identity, rte_threshold=0.5, warmup=0)
    assert res.summary.rr == 0.0 and res.summary.rte_mean_success != res.summary.rte_mean_success  # NaN
    with pytest.raises(ValueError, match="rte_threshold"):
        evaluate(ds, FrameGap(1), identity, rte_threshold=-1)


def test_non_finite_estimates_count_as_failures(sim_seq):
    ds = KITTIOdometry(sim_seq)

    def broken(source, target, init=None):
        return np.full((4, 4), np.nan)

    res = evaluate(ds, "consecutive", broken, limit=5, warmup=0)
    assert res.summary.pairs == 5 and res.summary.invalid == 5 and res.summary.rr == 0.0
    assert res.to_dict()["rte_mean_all"] is None


def test_hregnet_list_gives_the_same_pairs_as_the_protocol(sim_seq, tmp_path):
    ds = KITTIOdometry(sim_seq)
    pairs = FrameGap(2).pairs(ds)
    path = tmp_path / "kitti_list_08.txt"
    with open(path, "w") as f:
        for p in pairs:
            f.write(f"{p.source_index} {p.target_index} " + " ".join(repr(float(x)) for x in p.T_source_to_target[:3].ravel()) + "\n")
    listed = evaluate(open_kitti(sim_seq, ["08"]), parse_protocol(f"list:{path}"), "gicp")
    direct = evaluate(ds, FrameGap(2), "gicp")
    assert listed.summary.pairs == direct.summary.pairs == len(pairs)
    assert list(listed.per_sequence) == ["08"]
    np.testing.assert_allclose(listed.rte, direct.rte, atol=1e-9)


def test_geotransformer_pkl_on_a_kitti_root_gives_per_sequence_rows(sim_seq, kitti_root, tmp_path):
    ds = KITTIOdometry(sim_seq)
    items = []
    for seq, (i, j) in [(8, (0, 1)), (8, (5, 6)), (9, (10, 11)), (9, (3, 20))]:
        # GeoTransformer: frame0 > frame1, pcd1 is the source
        items.append({"seq_id": seq, "frame0": j, "frame1": i,
                      "transform": relative_transform(ds.poses[i], ds.poses[j]),
                      "pcd0": f"{seq}/{j}.npy", "pcd1": f"{seq}/{i}.npy"})
    pkl = tmp_path / "test.pkl"
    pkl.write_bytes(pickle.dumps(items))
    pairs = parse_protocol(f"list:{pkl}")
    res = evaluate(open_kitti(kitti_root, ["08", "09"]), pairs, Oracle(ds))
    assert list(res.per_sequence) == ["08", "09"]
    assert res.per_sequence["08"].pairs == 2 and res.per_sequence["09"].pairs == 2
    assert res.summary.rr == 1.0
    only9 = evaluate(open_kitti(kitti_root, ["08", "09"]), pairs, identity, sequences=["9"])
    assert only9.summary.pairs == 2 and list(only9.per_sequence) == ["09"]
    # a list of two sequences on one sequence folder is ambiguous
    with pytest.raises(DataError, match="08, 09"):
        evaluate(open_kitti(sim_seq), pairs, identity)


def test_protocols_on_a_kitti_root(kitti_root):
    data = open_kitti(kitti_root, [8, "09"])
    assert list(data) == ["08", "09"]
    res = evaluate(data, "frame-gap:10", identity, warmup=0)
    assert res.summary.pairs == 30 and res.per_sequence["08"].pairs == 15
    with pytest.raises(ValueError, match="name the sequence"):
        open_kitti(kitti_root)


def test_pairs_beyond_the_sequence_and_empty_scans(sim_seq, tmp_path):
    ds = KITTIOdometry(sim_seq)
    path = tmp_path / "list_08.txt"
    path.write_text("0 40 " + " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]) + "\n")
    with pytest.raises(DataError, match="frame 40.*25 scans"):
        evaluate(ds, parse_protocol(f"list:{path}"), identity)
    with pytest.raises(DataError, match="no pairs"):
        evaluate(ds, FrameGap(100), identity)


def test_parse_protocol():
    assert parse_protocol("frame-gap:10").k == 10
    assert parse_protocol("frame_gap:3").k == 3
    assert parse_protocol("min-distance:10").d == 10.0
    assert parse_protocol("consecutive").k == 1
    with pytest.raises(ValueError, match="unknown protocol"):
        parse_protocol("nearest:3")
    with pytest.raises(ValueError, match="frame-gap"):
        parse_protocol("frame-gap:x")
    with pytest.raises(FileNotFoundError):
        parse_protocol("list:/nonexistent/list.txt")


def test_open_kitti_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such folder"):
        open_kitti(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="not a KITTI sequence"):
        open_kitti(tmp_path)


def test_sequence_label():
    assert sequence_label(8) == "08" and sequence_label("8") == "08" and sequence_label("10") == "10"
    assert sequence_label("scene-0061") == "scene-0061"


# --------------------------------------------------------------------------------- methods
def test_methods_share_one_interface(sim_seq):
    ds = KITTIOdometry(sim_seq)
    src, tgt = ds[1].points, ds[0].points
    gt = relative_transform(ds.poses[1], ds.poses[0])
    for m in (make_baseline("gicp"), make_baseline("icp"), SmallGICP("gicp", voxel=0.5)):
        T = m(src, tgt)
        assert T.shape == (4, 4) and T.dtype == np.float64
        assert np.linalg.norm(T[:3, 3] - gt[:3, 3]) < 0.2
        # from the ground truth as init it stays there
        assert np.linalg.norm(m(src, tgt, gt)[:3, 3] - gt[:3, 3]) < 0.1
    with pytest.raises(ValueError, match="source: no points"):
        make_baseline("gicp")(np.zeros((0, 3)), tgt)
    with pytest.raises(ValueError, match="unknown baseline"):
        make_baseline("ndt")


def test_kiss_icp_pairwise(sim_seq):
    pytest.importorskip("kiss_icp", reason="kiss-icp (an optional extra) is not installed")
    ds = KITTIOdometry(sim_seq)
    T = KissICPRegistration()(ds[1].points, ds[0].points)
    gt = relative_transform(ds.poses[1], ds.poses[0])
    assert np.linalg.norm(T[:3, 3] - gt[:3, 3]) < 0.2


def test_kiss_icp_missing_is_a_clear_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "kiss_icp", None)
    with pytest.raises(ImportError, match="pip install kiss-icp"):
        get_method("kiss-icp")


def test_learned_method_applies_init():
    class Fake:
        def __init__(self):
            self.seen = None

        def register(self, source, target):
            self.seen = source.copy()
            T = np.eye(4)
            T[:3, 3] = [0.0, 0.0, 1.0]
            return T

    fake = Fake()
    m = LearnedMethod(fake, "fake")
    pts = np.array([[1.0, 2.0, 3.0, 9.0]], dtype=np.float32)
    init = np.eye(4)
    init[:3, 3] = [10.0, 0.0, 0.0]
    T = m(pts, pts, init)
    np.testing.assert_allclose(fake.seen, [[11.0, 2.0, 3.0]])  # the source moved by init, xyz only
    np.testing.assert_allclose(T[:3, 3], [10.0, 0.0, 1.0])  # T_model @ init
    np.testing.assert_allclose(m(pts, pts)[:3, 3], [0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory) -> Path:
    import lidarreg
    import recipes

    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    model = recipes.create_model("regformer_pp_kitti", sensor=lidarreg.Sensor(16, 256, 15.0, -15.0, 60.0),
                                 rows="elevation", ot_iters=5)
    return recipes.save_model(model, tmp_path_factory.mktemp("ckpt") / "small.safetensors")


def test_learned_checkpoint_in_the_harness(sim_seq, small_checkpoint):
    ds = KITTIOdometry(sim_seq)
    m = get_method(str(small_checkpoint))
    assert isinstance(m, LearnedMethod) and m.name == "small.safetensors"
    res = evaluate(ds, "frame-gap:5", m, limit=2)
    assert res.summary.pairs == 2 and res.summary.invalid == 0
    for r in res.records:
        R = r.transform[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
    assert get_method(checkpoint=small_checkpoint).name == "small.safetensors"


class OffsetOracle(Oracle):
    """The ground truth moved by 1 m along x: a network whose estimate is 1 m off."""

    name = "offset"

    def __call__(self, source, target, init=None):
        T = super().__call__(source, target, init)
        T[0, 3] += 1.0
        return T


def test_refine_gicp_pulls_a_1m_off_method_onto_the_truth(sim_seq):
    """From 1 m off, the GICP polish lands where GICP started from the ground truth lands
    (GICP's own accuracy on sparse VLP-16 scans, 0.01-0.1 m); GICP from the identity fails."""
    ds = KITTIOdometry(sim_seq)
    base = OffsetOracle(ds)
    methods = [base, Refined(base, make_refiner("gicp")), Refined(Oracle(ds), make_baseline("gicp")), "gicp"]
    alone, polished, floor, gicp = evaluate_methods(ds, "frame-gap:5", methods, limit=4, warmup=0)
    np.testing.assert_allclose(alone.rte, 1.0, atol=1e-6)
    assert polished.method == "offset + gicp" and polished.summary.rr == 1.0
    np.testing.assert_allclose(polished.rte, floor.rte, atol=0.01)
    np.testing.assert_allclose(polished.rre, floor.rre, atol=0.05)
    assert polished.rte.max() < 0.1 and polished.rre.max() < 1.0
    assert gicp.summary.rr == 0.0 and gicp.rte.min() > 4.0  # 7 m apart: out of GICP's reach from the identity
    assert [(r.source_index, r.target_index) for r in polished.records] == [(0, 5), (1, 6), (2, 7), (3, 8)]


def test_get_method_refine():
    m = get_method("gicp", refine="gicp")
    assert isinstance(m, Refined) and isinstance(m.method, SmallGICP) and isinstance(m.refiner, MultiScaleGICP)
    assert m.name == "gicp + gicp" and m.uses_init
    assert m.refiner.stages == ((1.0, 3.0), (0.25, 1.0))
    assert isinstance(get_method("gicp", refine="none"), SmallGICP)
    assert isinstance(get_method("gicp_multiscale"), MultiScaleGICP)
    with pytest.raises(ValueError, match="unknown refiner 'ndt'"):
        get_method("gicp", refine="ndt")


def test_get_method_errors(tmp_path):
    import recipes

    with pytest.raises(ValueError, match="unknown method"):
        get_method("not-a-method")
    with pytest.raises(ValueError, match="only one"):
        get_method("gicp", checkpoint="x.safetensors")
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        get_method(str(tmp_path / "missing.safetensors"))
    try:
        recipes.pretrained_path()
    except FileNotFoundError:
        with pytest.raises(FileNotFoundError, match="bundled weights"):
            get_method()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        m = get_method(model="regformer_pp_kitti", sensor="vlp16")
    assert any("random weights" in str(x.message) for x in w)
    assert m.model.config.sensor == "vlp16"
