"""The KITTI devkit metric (vs KISS-ICP's port, on the real trajectories), alignment, errors, the runner."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from lidarreg.data.datasets import write_kitti_poses
from lidarreg.evaluation.odometry import (
    KITTI_LENGTHS,
    PairwiseOdometry,
    absolute_trajectory_error,
    align_by_frames,
    camera_to_lidar_poses,
    evaluate_trajectory_files,
    kitti_odometry_error,
    kitti_segment_errors,
    lidar_to_camera_poses,
    load_trajectory_pair,
    run_odometry,
    trajectory_distances,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
POSES = DATA / "kitti_odometry_poses"
TRAJECTORIES = [(m, s) for m in ("a", "b", "c") for s in ("09", "10")]


def need_poses() -> Path:
    if not POSES.exists():
        pytest.skip(f"real data not found: {POSES} (the shared data folder sits beside the project root)")
    return POSES


def _yaw(a: float) -> np.ndarray:
    R = np.eye(3)
    R[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return R


def _straight(n: int, step: float = 1.0) -> np.ndarray:
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 2, 3] = np.arange(n) * step  # forward along z, like KITTI's camera frame
    return P


# ------------------------------------------------------------------- the metric on hand cases
def test_scaled_straight_line_hand_computed():
    """gt: 1 m per frame along z; est: 1 % longer steps. The devkit's last frame is the first
    *beyond* L, i.e. L + 1 m away, so each segment's error is 0.01 (L + 1) / L."""
    n = 350
    gt = _straight(n)
    est = _straight(n, 1.01)
    expected_t, expected_n = [], 0
    for first in range(0, n, 10):
        for L in KITTI_LENGTHS:
            last = first + int(L) + 1
            if last < n:
                expected_t.append(0.01 * (L + 1) / L)
                expected_n += 1
    res = kitti_odometry_error(gt, est)
    assert res.segments == expected_n
    assert res.t_rel == pytest.approx(100 * np.mean(expected_t), rel=1e-12)
    assert res.r_rel == pytest.approx(0.0, abs=1e-9)
    assert res.per_length[100.0]["segments"] == len(range(0, n - 101, 10))
    assert res.per_length[400.0]["segments"] == 0 and math.isnan(res.per_length[400.0]["t_rel"])
    assert res.frames == n and res.length_m == pytest.approx(n - 1)


def test_rotation_drift_hand_computed():
    """A constant yaw error of e rad per frame: a segment of k frames is off by k e."""
    n, e = 250, 1e-4
    gt = _straight(n)
    est = gt.copy()
    for i in range(n):
        est[i, :3, :3] = _yaw(i * e)
    seg = kitti_segment_errors(gt, est)
    k = seg.last_frame - seg.first_frame
    np.testing.assert_allclose(seg.r_err, k * e / seg.length, rtol=1e-6)
    res = kitti_odometry_error(gt, est)
    assert res.r_rel == pytest.approx(np.mean(k * e / seg.length) * 180 / math.pi * 100, rel=1e-9)


def test_metric_is_invariant_to_a_rigid_transform_of_the_estimate():
    rng = np.random.default_rng(1)
    n = 260
    gt = _straight(n)
    est = gt.copy()
    est[:, :3, 3] += rng.normal(0, 0.05, (n, 3))
    W = np.eye(4)
    W[:3, :3] = _yaw(0.7)
    W[:3, 3] = [10, -3, 4]
    a, b = kitti_odometry_error(gt, est), kitti_odometry_error(gt, W @ est)
    assert a.segments > 0
    assert b.t_rel == pytest.approx(a.t_rel, rel=1e-9) and b.r_rel == pytest.approx(a.r_rel, rel=1e-9)
    assert b.ate == pytest.approx(a.ate, rel=1e-6)


def test_short_trajectory_has_no_segments():
    res = kitti_odometry_error(_straight(50), _straight(50))
    assert res.segments == 0 and math.isnan(res.t_rel) and res.to_dict()["t_rel"] is None
    assert "no KITTI segment" in res.format()


def test_trajectory_distances():
    np.testing.assert_allclose(trajectory_distances(_straight(4, 2.0)), [0, 2, 4, 6])


# ------------------------------------------------------ the metric vs KISS-ICP on real trajectories
@pytest.mark.real_data
@pytest.mark.parametrize("method,seq", TRAJECTORIES)
def test_devkit_metric_agrees_with_kiss_icp(method, seq):
    """kiss_icp.metrics.sequence_error(gt, est) -> (t %, r deg/m computed with 180 / 3.14), float32."""
    root = need_poses()
    metrics = pytest.importorskip("kiss_icp.metrics", reason="kiss-icp (an optional extra) is not installed")
    gt, est, frames, missing = load_trajectory_pair(root / "gt" / f"{seq}.txt", root / "estimates" / method / f"{seq}.txt")
    res = kitti_odometry_error(gt, est, missing_frames=missing)
    t_kiss, r_kiss = metrics.sequence_error(gt, est)
    assert res.segments > 400
    assert res.t_rel == pytest.approx(t_kiss, rel=1e-6)
    assert res.r_rel == pytest.approx(100 * r_kiss * 3.14 / math.pi, rel=1e-6)
    _, ate_kiss = metrics.absolute_trajectory_error(gt, est)
    assert res.ate == pytest.approx(ate_kiss, rel=1e-6)


@pytest.mark.real_data
def test_13_column_estimate_is_aligned_by_frame_index():
    root = need_poses()
    gt_all = np.loadtxt(root / "gt" / "09.txt")
    raw = np.loadtxt(root / "estimates" / "b" / "09.txt")
    assert raw.shape[1] == 13 and len(raw) == len(gt_all) - 2
    gt, est, frames, missing = load_trajectory_pair(root / "gt" / "09.txt", root / "estimates" / "b" / "09.txt")
    np.testing.assert_array_equal(frames, raw[:, 0].astype(int))
    assert missing == 2 and len(gt) == len(est) == len(raw)
    np.testing.assert_allclose(gt[:, :3, :].reshape(-1, 12), gt_all[frames])
    res = evaluate_trajectory_files(root / "gt" / "09.txt", root / "estimates" / "b" / "09.txt")
    assert res.frames == len(raw) and res.missing_frames == 2
    # b is a monocular estimate (arbitrary scale): aligning the scale makes it a usable trajectory
    scaled = evaluate_trajectory_files(root / "gt" / "09.txt", root / "estimates" / "b" / "09.txt", align="scale")
    assert scaled.scale > 10 and scaled.t_rel < 0.1 * res.t_rel
    assert scaled.r_rel == pytest.approx(res.r_rel, rel=1e-9)  # rotations do not depend on the scale


def test_13_column_alignment_with_gaps(tmp_path):
    rng = np.random.default_rng(0)
    n = 300
    gt = _straight(n)
    est = gt.copy()
    est[:, :3, 3] += rng.normal(0, 0.1, (n, 3))
    keep = np.setdiff1d(np.arange(n), [0, 1, 2, 150, 151])
    write_kitti_poses(tmp_path / "gt.txt", gt)
    write_kitti_poses(tmp_path / "est.txt", est[keep], frames=keep)
    res = evaluate_trajectory_files(tmp_path / "gt.txt", tmp_path / "est.txt")
    ref = kitti_odometry_error(gt[keep], est[keep])
    assert res.missing_frames == 5 and res.frames == len(keep)
    assert res.t_rel == ref.t_rel and res.r_rel == ref.r_rel and res.segments == ref.segments


def test_length_mismatch_is_an_error_naming_both_lengths(tmp_path):
    write_kitti_poses(tmp_path / "gt.txt", _straight(20))
    write_kitti_poses(tmp_path / "est.txt", _straight(18))
    with pytest.raises(ValueError, match=r"has 20 poses but .*est\.txt has 18"):
        evaluate_trajectory_files(tmp_path / "gt.txt", tmp_path / "est.txt")
    # a 13-column estimate with a frame the ground truth lacks
    write_kitti_poses(tmp_path / "est13.txt", _straight(3), frames=[5, 19, 20])
    with pytest.raises(ValueError, match=r"frame\(s\) \[20\]"):
        evaluate_trajectory_files(tmp_path / "gt.txt", tmp_path / "est13.txt")
    with pytest.raises(ValueError, match="gt has 20 poses, est has 18"):
        kitti_segment_errors(_straight(20), _straight(18))


def test_wrong_number_of_columns_names_the_line(tmp_path):
    write_kitti_poses(tmp_path / "gt.txt", _straight(5))
    lines = (tmp_path / "gt.txt").read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:11])
    (tmp_path / "bad.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"bad\.txt: line 3: expected 12 numbers"):
        evaluate_trajectory_files(tmp_path / "gt.txt", tmp_path / "bad.txt")
    (tmp_path / "ten.txt").write_text("1 2 3 4 5 6 7 8 9 10\n")
    with pytest.raises(ValueError, match=r"ten\.txt: line 1: .*got 10"):
        evaluate_trajectory_files(tmp_path / "gt.txt", tmp_path / "ten.txt")


def test_align_by_frames_without_indices_needs_equal_lengths():
    g, e, f, m = align_by_frames(_straight(4), None, _straight(4), None)
    assert m == 0 and list(f) == [0, 1, 2, 3]
    g, e, f, m = align_by_frames(_straight(6), None, _straight(2), np.array([1, 4]))
    np.testing.assert_array_equal(g[:, 2, 3], [1.0, 4.0])
    assert m == 4


def test_absolute_trajectory_error_is_rigid_invariant():
    rng = np.random.default_rng(3)
    gt = _straight(40)
    gt[:, 0, 3] = np.sin(np.arange(40) / 5.0)
    est = gt.copy()
    est[:, :3, 3] += rng.normal(0, 0.2, (40, 3))
    W = np.eye(4)
    W[:3, :3] = _yaw(2.0)
    W[:3, 3] = [5, 5, 5]
    assert absolute_trajectory_error(gt, W @ est) == pytest.approx(absolute_trajectory_error(gt, est), rel=1e-9)
    assert absolute_trajectory_error(gt, gt) == pytest.approx(0.0, abs=1e-9)


# ---------------------------------------------------------------------------------- frames
def test_lidar_camera_round_trip():
    from lidarreg.data.sim import KITTI_TR

    rng = np.random.default_rng(0)
    P = np.tile(np.eye(4), (5, 1, 1))
    for i in range(1, 5):
        P[i, :3, :3] = _yaw(rng.normal())
        P[i, :3, 3] = rng.normal(size=3)
    cam = lidar_to_camera_poses(P, KITTI_TR)
    np.testing.assert_allclose(cam[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(camera_to_lidar_poses(cam, KITTI_TR), P, atol=1e-12)


# ---------------------------------------------------------------------------------- runner
@pytest.fixture(scope="module")
def sim_sequence(tmp_path_factory) -> Path:
    from lidarreg.data.sim import Simulator, write_kitti_sequence

    out = tmp_path_factory.mktemp("sim") / "seq"
    sim = Simulator("vlp16", seed=1)
    write_kitti_sequence(out, ((s.points, s.pose) for s in sim.scans(12)))
    return out


def test_run_odometry_with_gicp_follows_the_simulated_drive(sim_sequence):
    from lidarreg.evaluation.baselines import make_baseline
    from lidarreg.data.datasets import KITTIOdometry

    ds = KITTIOdometry(sim_sequence)
    poses, secs = run_odometry(ds, make_baseline("gicp"), total=len(ds))
    assert poses.shape == (len(ds), 4, 4) and secs.shape == (len(ds),)
    np.testing.assert_allclose(poses[0], np.eye(4))
    # ground truth: the dataset's LiDAR poses relative to the first scan
    gt = np.linalg.inv(ds.poses[0]) @ ds.poses
    drift = np.linalg.norm(poses[-1, :3, 3] - gt[-1, :3, 3])
    travelled = trajectory_distances(gt)[-1]
    assert travelled > 10 and drift < 0.02 * travelled
    # in the camera frame the estimate is comparable with KITTI's files (poses.txt)
    np.testing.assert_allclose(lidar_to_camera_poses(gt, ds.Tr), ds.camera_poses, atol=1e-9)
    cam = lidar_to_camera_poses(poses, ds.Tr)
    assert np.linalg.norm(cam[-1, :3, 3] - ds.camera_poses[-1, :3, 3]) < 0.02 * travelled


def test_pairwise_odometry_chains_and_feeds_the_previous_motion():
    calls = []
    step = np.eye(4)
    step[0, 3] = 1.0

    class Fake:
        name = "fake"
        uses_init = True

        def __call__(self, source, target, init=None):
            calls.append(None if init is None else init.copy())
            return step

    odo = PairwiseOdometry(Fake())
    poses = [odo.step(np.zeros((3, 3))) for _ in range(4)]
    np.testing.assert_allclose([p[0, 3] for p in poses], [0, 1, 2, 3])
    np.testing.assert_allclose(calls[0], np.eye(4))
    np.testing.assert_allclose(calls[1], step)
    assert PairwiseOdometry(Fake(), constant_velocity=False).constant_velocity is False


def test_kiss_icp_odometry_pipeline(sim_sequence):
    pytest.importorskip("kiss_icp", reason="kiss-icp (an optional extra) is not installed")
    from lidarreg.data.datasets import KITTIOdometry
    from lidarreg.evaluation.odometry import KissICPOdometry

    ds = KITTIOdometry(sim_sequence)
    poses, _ = run_odometry(ds, KissICPOdometry(), total=len(ds))
    gt = np.linalg.inv(ds.poses[0]) @ ds.poses
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    assert np.linalg.norm(poses[-1, :3, 3] - gt[-1, :3, 3]) < 0.05 * trajectory_distances(gt)[-1]
