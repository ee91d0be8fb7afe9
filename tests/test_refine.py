"""Tests for lidarreg.evaluation.ground_truth: ICP refinement of ground-truth poses, with an on-disk cache."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

small_gicp = pytest.importorskip("small_gicp", reason="lidarreg.evaluation.ground_truth needs small_gicp")

from lidarreg.evaluation.ground_truth import RefineResult, refine_ground_truth, registration_fitness  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def kitti(frame: int) -> np.ndarray:
    path = DATA / "kitti_hdl64_6frames" / f"{frame:06d}.bin"
    if not path.exists():
        pytest.skip(f"real data not found: {path} (../shared/data must sit beside the repository)")
    return np.fromfile(path, np.float32).reshape(-1, 4)


def pose(rotvec_deg, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


def errors(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(T_ref) @ T
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()))


def test_recovers_a_known_pose_on_a_real_scan():
    src = kitti(0)
    T_true = pose([1.0, -2.0, 20.0], [1.5, -0.7, 0.2])
    tgt = src.copy()
    tgt[:, :3] = (src[:, :3].astype(np.float64) @ T_true[:3, :3].T + T_true[:3, 3]).astype(np.float32)
    T_init = pose([0.1, 0.2, 0.5], [0.08, -0.05, 0.03]) @ T_true  # 10 cm, 0.55 deg off
    r = refine_ground_truth(src, tgt, T_init)
    assert isinstance(r, RefineResult) and r.converged and not r.cached
    dt, dr = errors(r.T, T_true)
    assert dt < 0.01 and dr < 0.05  # 1 cm, 0.05 deg
    assert errors(T_init, T_true)[0] > 0.09
    assert r.fitness > r.fitness_init and r.fitness > 0.99 and r.rmse < r.rmse_init
    assert r.params["method"] == "icp" and r.params["voxel"] == 0.05 and r.params["max_corr"] == 0.2
    assert r.params["max_iterations"] == 200


def test_consecutive_real_frames_converge_and_fitness_improves():
    src, tgt = kitti(0), kitti(1)
    T_init = pose([0, 0, 0], [-0.6, 0, 0])  # a rough constant-velocity prior: the car drives ~0.7 m per frame
    r = refine_ground_truth(src, tgt, T_init)
    assert r.converged and 1 <= r.iterations < 200
    assert r.fitness > r.fitness_init and r.rmse < r.rmse_init
    coarse = refine_ground_truth(src, tgt, np.eye(4), method="gicp")  # GICP from the identity, larger basin
    assert coarse.converged and coarse.params["voxel"] == 0.25 and coarse.params["max_corr"] == 1.0
    dt, dr = errors(r.T, coarse.T)
    assert dt < 0.03 and dr < 0.25  # point-to-point ICP vs GICP on real scans: ~1 cm, ~0.15 deg
    assert -0.75 < r.T[0, 3] < -0.6  # the scanner moved forward ~0.68 m


def test_fitness_definition():
    src = np.array([[0.0, 0, 0], [1, 0, 0], [5, 0, 0]])
    tgt = np.array([[0.1, 0, 0], [1, 0, 0]])
    fit, rmse = registration_fitness(src, tgt, np.eye(4), 0.2)
    assert fit == pytest.approx(2 / 3) and rmse == pytest.approx(np.sqrt(0.01 / 2))


def synthetic_pair(seed: int = 0):
    rng = np.random.default_rng(seed)
    # a box room: planes make ICP well posed
    n = 3000
    pts = np.concatenate([
        np.c_[rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), np.zeros(n)],
        np.c_[np.full(n, 10.0), rng.uniform(-10, 10, n), rng.uniform(0, 3, n)],
        np.c_[rng.uniform(-10, 10, n), np.full(n, 10.0), rng.uniform(0, 3, n)],
        np.c_[np.full(n, -10.0), rng.uniform(-10, 10, n), rng.uniform(0, 3, n)],
    ])  # fmt: skip
    T = pose([0, 0, 3], [0.3, -0.2, 0.0])
    return pts, pts @ T[:3, :3].T + T[:3, 3], T


def test_cache_reuses_results(tmp_path, monkeypatch):
    src, tgt, T = synthetic_pair()
    calls = []
    real_align = small_gicp.align

    def counting_align(*args, **kwargs):
        calls.append(1)
        return real_align(*args, **kwargs)

    monkeypatch.setattr(small_gicp, "align", counting_align)
    kw = dict(voxel=0.1, max_corr=1.0, cache_dir=tmp_path / "cache")
    a = refine_ground_truth(src, tgt, np.eye(4), **kw)
    assert len(calls) == 1 and not a.cached
    files = list((tmp_path / "cache").glob("*.json"))
    assert len(files) == 1 and len(files[0].stem) == 64
    b = refine_ground_truth(src, tgt, np.eye(4), **kw)
    assert len(calls) == 1 and b.cached  # read from the cache, small_gicp not called
    assert np.array_equal(a.T, b.T) and a.fitness == b.fitness and a.iterations == b.iterations
    assert b.params == a.params
    # the same values in another dtype / layout hash the same (x, y, z as float64)
    refine_ground_truth(np.asfortranarray(src), tgt.astype(np.float64), np.eye(4), **kw)
    assert len(calls) == 1
    # any change in points, T_init or parameters recomputes
    src2 = src.copy()
    src2[0, 0] += 1e-9
    refine_ground_truth(src2, tgt, np.eye(4), **kw)
    refine_ground_truth(src, tgt, pose([0, 0, 0], [0.01, 0, 0]), **kw)
    refine_ground_truth(src, tgt, np.eye(4), **(kw | {"max_corr": 0.9}))
    refine_ground_truth(src, tgt, np.eye(4), **(kw | {"method": "gicp"}))
    assert len(calls) == 5 and len(list((tmp_path / "cache").glob("*.json"))) == 5
    np.testing.assert_allclose(a.T, T, atol=1e-3)
    # a corrupted file is ignored with a warning and rewritten
    files[0].write_text("{not json")
    with pytest.warns(UserWarning, match="unreadable cache"):
        c = refine_ground_truth(src, tgt, np.eye(4), **kw)
    assert len(calls) == 6 and not c.cached and np.array_equal(c.T, a.T)
    assert json.loads(files[0].read_text())["T"] == a.T.tolist()


def test_bad_inputs():
    src, tgt, _ = synthetic_pair()
    with pytest.raises(ValueError, match="source"):
        refine_ground_truth(src[:, :2], tgt, np.eye(4))
    with pytest.raises(ValueError, match="target"):
        refine_ground_truth(src, np.zeros((0, 3)), np.eye(4))
    with pytest.raises(ValueError, match="T_init"):
        refine_ground_truth(src, tgt, np.eye(3))
    with pytest.raises(ValueError, match="last row"):
        refine_ground_truth(src, tgt, np.ones((4, 4)))
    with pytest.raises(ValueError, match="method"):
        refine_ground_truth(src, tgt, np.eye(4), method="ndt")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="finite"):
        bad = src.copy()
        bad[3, 1] = np.nan
        refine_ground_truth(bad, tgt, np.eye(4))
    with pytest.raises(ValueError, match="positive"):
        refine_ground_truth(src, tgt, np.eye(4), voxel=0.0)
