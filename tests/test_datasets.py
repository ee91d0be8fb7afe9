"""Tests for lidarreg.data.datasets: pose files, KITTI, nuScenes, Argoverse 2, generic folders."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidarreg.data.datasets import (
    Argoverse2,
    GenericFolder,
    KITTIOdometry,
    NuScenes,
    Scan,
    read_kitti_calib,
    read_kitti_poses,
    read_tum_poses,
    write_kitti_poses,
    write_tum_poses,
)
from lidarreg.data.io import read_points, write_points
from lidarreg.data.pairs import Consecutive, FrameGap

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def need(*parts: str) -> Path:
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not found: {path} (../shared/data must sit beside the repository)")
    return path


def random_pose(rng: np.random.Generator, scale: float = 5.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
    T[:3, 3] = rng.normal(size=3) * scale
    return T


def inv(T: np.ndarray) -> np.ndarray:
    return np.linalg.inv(T)


def move(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def kitti_row(T: np.ndarray) -> str:
    return " ".join(repr(float(x)) for x in T[:3, :].ravel())


# ----------------------------------------------------------------------------------------------
# pose files
# ----------------------------------------------------------------------------------------------


def test_real_kitti_gt_poses_parse_exactly():
    path = need("kitti_odometry_poses", "gt", "09.txt")
    P = read_kitti_poses(path)
    assert P.shape == (1591, 4, 4) and P.dtype == np.float64
    lines = path.read_text().splitlines()
    for k in (0, 1, 800, 1590):
        expected = np.array([float(t) for t in lines[k].split()]).reshape(3, 4)
        assert np.array_equal(P[k, :3, :], expected)
        assert np.array_equal(P[k, 3], [0, 0, 0, 1])
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-9)
    # rotations are rotations
    RtR = np.einsum("nji,njk->nik", P[:, :3, :3], P[:, :3, :3])
    np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-5)
    assert read_kitti_poses(need("kitti_odometry_poses", "gt", "10.txt")).shape == (1201, 4, 4)


def test_real_kitti_estimates_12_and_13_columns():
    for seq, n in (("09", 1591), ("10", 1201)):
        for method in ("a", "c"):
            P, frames = read_kitti_poses(need("kitti_odometry_poses", "estimates", method, f"{seq}.txt"), return_frames=True)
            assert P.shape == (n, 4, 4)
            assert np.array_equal(frames, np.arange(n))
    path = need("kitti_odometry_poses", "estimates", "b", "09.txt")
    P, frames = read_kitti_poses(path, return_frames=True)
    assert P.shape == (1589, 4, 4)  # 2 rows fewer than the ground truth
    assert np.array_equal(frames, np.arange(2, 1591))
    first = path.read_text().splitlines()[0].split()
    assert int(first[0]) == 2
    assert np.array_equal(P[0, :3, :].ravel(), [float(t) for t in first[1:]])
    assert read_kitti_poses(path).shape == (1589, 4, 4)
    P10, f10 = read_kitti_poses(need("kitti_odometry_poses", "estimates", "b", "10.txt"), return_frames=True)
    assert P10.shape == (1197, 4, 4) and f10[0] == 4 and f10[-1] == 1200 and np.all(np.diff(f10) > 0)


def test_kitti_pose_roundtrip_exact(tmp_path):
    rng = np.random.default_rng(0)
    P = np.array([random_pose(rng) for _ in range(7)])
    write_kitti_poses(tmp_path / "p.txt", P)
    assert np.array_equal(read_kitti_poses(tmp_path / "p.txt"), P)
    frames = np.array([0, 3, 4, 10, 11, 12, 20])
    write_kitti_poses(tmp_path / "q.txt", P, frames=frames)
    Q, f = read_kitti_poses(tmp_path / "q.txt", return_frames=True)
    assert np.array_equal(Q, P) and np.array_equal(f, frames)
    assert len((tmp_path / "q.txt").read_text().splitlines()[0].split()) == 13
    (tmp_path / "empty.txt").write_text("\n")
    assert read_kitti_poses(tmp_path / "empty.txt").shape == (0, 4, 4)


@pytest.mark.parametrize(
    "text, match",
    [
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", "line 2: expected 12 numbers"),  # truncated row
        ("1 0 0 0 0 1 0 0 0 0 1\n", "expected 12 numbers per row"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 5 6\n", "got 14"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n0 1 0 0 0 0 1 0 0 0 0 1 0\n", "line 2: expected 12 numbers"),  # 12 then 13
        ("1 0 0 0 0 1 0 0 0 0 1 x\n", "line 1: not a list of numbers"),
        ("1.5 1 0 0 0 0 1 0 0 0 0 1 0\n", "not a non-negative integer"),
        ("3 1 0 0 0 0 1 0 0 0 0 1 0\n2 1 0 0 0 0 1 0 0 0 0 1 0\n", "must increase"),
        ("1 0 0 nan 0 1 0 0 0 0 1 0\n", "non-finite"),
    ],
)
def test_kitti_poses_malformed(tmp_path, text, match):
    (tmp_path / "bad.txt").write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        read_kitti_poses(tmp_path / "bad.txt")
    assert "bad.txt" in str(err.value)


def test_write_kitti_poses_rejects_bad_shapes(tmp_path):
    with pytest.raises(ValueError, match="poses"):
        write_kitti_poses(tmp_path / "p.txt", np.zeros((3, 4)))
    with pytest.raises(ValueError, match="frames"):
        write_kitti_poses(tmp_path / "p.txt", np.tile(np.eye(4), (2, 1, 1)), frames=[0])


def test_tum_poses_convention_and_roundtrip(tmp_path):
    s = np.sqrt(0.5)
    # 90 degrees about z: scalar LAST in TUM files
    (tmp_path / "t.txt").write_text(f"# comment\n1.5 1 2 3 0 0 {s} {s}\n2.5 0 0 0 0 0 0 1\n")
    ts, P = read_tum_poses(tmp_path / "t.txt")
    assert np.array_equal(ts, [1.5, 2.5])
    np.testing.assert_allclose(P[0, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    assert np.array_equal(P[0, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(P[1], np.eye(4))
    rng = np.random.default_rng(1)
    Q = np.array([random_pose(rng) for _ in range(5)])
    write_tum_poses(tmp_path / "u.txt", np.arange(5) * 0.1, Q)
    ts2, Q2 = read_tum_poses(tmp_path / "u.txt")
    np.testing.assert_allclose(Q2, Q, atol=1e-12)
    assert np.array_equal(ts2, np.arange(5) * 0.1)
    (tmp_path / "bad.txt").write_text("1 2 3 4 0 0 0\n")
    with pytest.raises(ValueError, match="line 1: expected 8 numbers"):
        read_tum_poses(tmp_path / "bad.txt")
    (tmp_path / "zero.txt").write_text("1 2 3 4 0 0 0 0\n")
    with pytest.raises(ValueError, match="quaternion"):
        read_tum_poses(tmp_path / "zero.txt")


# ----------------------------------------------------------------------------------------------
# KITTI odometry
# ----------------------------------------------------------------------------------------------


def write_calib(path: Path, Tr: np.ndarray) -> None:
    P0 = "7.188560e+02 0 6.071928e+02 0 0 7.188560e+02 1.852157e+02 0 0 0 1 0"
    path.write_text("".join(f"P{i}: {P0}\n" for i in range(4)) + f"Tr: {kitti_row(Tr)}\n")


def make_kitti(seq_dir: Path, poses_path: Path | None, n: int = 4, seed: int = 0, with_calib: bool = True):
    """A tiny KITTI sequence: n scans of one synthetic world, LiDAR poses Q, calibration Tr."""
    rng = np.random.default_rng(seed)
    world = rng.uniform(-30, 30, size=(500, 3))
    Tr = random_pose(rng, 0.3)
    Q = [np.eye(4)] + [random_pose(rng) for _ in range(n - 1)]
    (seq_dir / "velodyne").mkdir(parents=True)
    scans = []
    for i in range(n):
        pts = np.zeros((len(world), 4), np.float32)
        pts[:, :3] = move(world, inv(Q[i]))
        pts[:, 3] = i / 10
        write_points(seq_dir / "velodyne" / f"{i:06d}.bin", pts)
        scans.append(pts)
    if with_calib:
        write_calib(seq_dir / "calib.txt", Tr)
    if poses_path is not None:
        poses_path.parent.mkdir(parents=True, exist_ok=True)
        cam = np.array([Tr @ q @ inv(Tr) for q in Q])  # what KITTI's pose files hold (camera 0)
        write_kitti_poses(poses_path, cam)
    (seq_dir / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(n)))
    return world, np.array(Q), Tr, scans


def test_kitti_official_layout_lidar_poses(tmp_path):
    world, Q, Tr, scans = make_kitti(tmp_path / "sequences" / "05", tmp_path / "poses" / "05.txt")
    ds = KITTIOdometry(tmp_path, 5)
    assert len(ds) == 4 and ds.sequence == "05" and ds.frame == "lidar"
    np.testing.assert_allclose(ds.Tr, Tr, atol=1e-15)
    np.testing.assert_allclose(ds.poses, Q, atol=1e-12)  # P_lidar = Tr^-1 P_cam Tr
    np.testing.assert_allclose(ds.poses[0], np.eye(4), atol=1e-14)
    np.testing.assert_allclose(ds.timestamps, [0.0, 0.1, 0.2, 0.3])
    for scan in ds:
        assert isinstance(scan, Scan)
        assert scan.names == ("x", "y", "z", "intensity")
        assert np.array_equal(scan.points, scans[scan.index])
        # every scan, moved by its pose, lands on the same world points
        np.testing.assert_allclose(move(scan.points, scan.pose), world, atol=1e-4)
    assert ds[-1].index == 3 and ds[-1].path.name == "000003.bin"
    assert [s.index for s in ds[1:3]] == [1, 2]
    with pytest.raises(IndexError):
        ds[4]
    with pytest.raises(TypeError):
        ds["0"]
    # the sequence may also be given as its folder name
    np.testing.assert_allclose(KITTIOdometry(tmp_path, "05").poses, Q, atol=1e-12)


def test_kitti_tr_conversion_by_hand(tmp_path):
    # velodyne x forward, y left, z up; camera z forward, x right, y down; lidar 0.27 m behind the camera
    Tr = np.eye(4)
    Tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    Tr[:3, 3] = [0.0, -0.08, -0.27]
    cam = np.tile(np.eye(4), (3, 1, 1))
    cam[1, 2, 3] = 1.0  # camera moved 1 m forward (its z)
    cam[2, :3, :3] = Rotation.from_euler("y", 90, degrees=True).as_matrix()  # camera turned about its y (down) axis
    d = tmp_path / "flat"
    (d / "velodyne").mkdir(parents=True)
    for i in range(3):
        write_points(d / "velodyne" / f"{i:06d}.bin", np.zeros((1, 4), np.float32))
    write_calib(d / "calib.txt", Tr)
    write_kitti_poses(d / "poses.txt", cam)
    ds = KITTIOdometry(d)
    np.testing.assert_allclose(ds.poses[1], np.array([[1, 0, 0, 1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), atol=1e-15)
    # a turn about the camera's +y (pointing down) is a turn about the LiDAR's -z
    R = ds.poses[2][:3, :3]
    np.testing.assert_allclose(R, Rotation.from_euler("z", -90, degrees=True).as_matrix(), atol=1e-15)
    # the LiDAR origin 0.27 m behind the camera swings around: t = R_lidar-frame of (Tr^-1 . cam . Tr)
    np.testing.assert_allclose(ds.poses[2], inv(Tr) @ cam[2] @ Tr, atol=1e-15)
    np.testing.assert_allclose(ds.camera_poses, cam)


def test_kitti_flat_layout_and_errors(tmp_path):
    world, Q, Tr, scans = make_kitti(tmp_path / "sim", tmp_path / "sim" / "poses.txt", n=3, seed=2)
    ds = KITTIOdometry(tmp_path / "sim")
    assert ds.sequence is None and len(ds) == 3
    np.testing.assert_allclose(ds.poses, Q, atol=1e-12)
    # fewer poses than scans
    write_kitti_poses(tmp_path / "sim" / "poses.txt", np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(ValueError, match=r"has 2 poses but .* has 3 scans"):
        KITTIOdometry(tmp_path / "sim")
    # truncated pose row
    (tmp_path / "sim" / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 2 + "1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="line 3"):
        KITTIOdometry(tmp_path / "sim")
    # poses but no calibration
    write_kitti_poses(tmp_path / "sim" / "poses.txt", Q)
    (tmp_path / "sim" / "calib.txt").unlink()
    with pytest.raises(FileNotFoundError, match="calib.txt"):
        KITTIOdometry(tmp_path / "sim")
    # no poses: scans without poses
    (tmp_path / "sim" / "poses.txt").unlink()
    ds = KITTIOdometry(tmp_path / "sim")
    assert ds.poses is None and ds[0].pose is None
    with pytest.raises(FileNotFoundError, match="velodyne"):
        KITTIOdometry(tmp_path, 7)
    (tmp_path / "c.txt").write_text("Tr: 1 2 3\n")
    with pytest.raises(ValueError, match="Tr: expected 12 numbers"):
        read_kitti_calib(tmp_path / "c.txt")


def test_kitti_real_scans_flat(tmp_path):
    src = need("kitti_hdl64_6frames")
    (tmp_path / "velodyne").mkdir()
    for f in sorted(src.glob("*.bin")):
        os.symlink(f, tmp_path / "velodyne" / f.name)
    ds = KITTIOdometry(tmp_path)
    assert len(ds) == 6 and ds.poses is None
    scan = ds[2]
    assert np.array_equal(scan.points, np.fromfile(src / "000002.bin", np.float32).reshape(-1, 4))
    assert scan.points.shape[0] > 100_000


# ----------------------------------------------------------------------------------------------
# nuScenes
# ----------------------------------------------------------------------------------------------


def quat_wxyz(R: np.ndarray) -> list[float]:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return [float(w), float(x), float(y), float(z)]


def make_nuscenes(root: Path, seed: int = 0, with_scenes: bool = True, real_sweep: Path | None = None):
    """Two scenes (A: 3 LIDAR_TOP records, B: 2), a camera record to be ignored, shuffled tables."""
    rng = np.random.default_rng(seed)
    tables = root / "v1.0-mini"
    tables.mkdir(parents=True)
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
    (root / "sweeps" / "LIDAR_TOP").mkdir(parents=True)
    sensor = [{"token": "s_lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
              {"token": "s_cam", "channel": "CAM_FRONT", "modality": "camera"}]  # fmt: skip
    cs_pose = random_pose(rng, 1.0)
    calibrated = [
        {"token": "cs_lidar", "sensor_token": "s_lidar", "translation": cs_pose[:3, 3].tolist(),
         "rotation": quat_wxyz(cs_pose[:3, :3]), "camera_intrinsic": []},
        {"token": "cs_cam", "sensor_token": "s_cam", "translation": [0, 0, 1], "rotation": [1, 0, 0, 0],
         "camera_intrinsic": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]},
    ]  # fmt: skip
    scenes = [{"token": "sceneA", "name": "scene-0103", "log_token": "l1"},
              {"token": "sceneB", "name": "scene-0061", "log_token": "l2"}]  # fmt: skip
    samples = [{"token": "smpA", "scene_token": "sceneA", "timestamp": 1000},
               {"token": "smpB", "scene_token": "sceneB", "timestamp": 9000}]  # fmt: skip
    # (token, sample, timestamp, keyframe, prev, next)
    recs = [("a0", "smpA", 1000, True, "", "a1"), ("a1", "smpA", 1050, False, "a0", "a2"),
            ("a2", "smpA", 1100, True, "a1", ""), ("b0", "smpB", 9000, True, "", "b1"),
            ("b1", "smpB", 9050, False, "b0", "")]  # fmt: skip
    ego_poses, sample_data, expected = [], [], {}
    for tok, smp, ts, key, prev, nxt in recs:
        E = random_pose(rng, 100.0)
        ego_poses.append({"token": "ep_" + tok, "timestamp": ts, "translation": E[:3, 3].tolist(),
                          "rotation": quat_wxyz(E[:3, :3])})  # fmt: skip
        folder = "samples" if key else "sweeps"
        filename = f"{folder}/LIDAR_TOP/n000__LIDAR_TOP__{ts}.pcd.bin"
        if real_sweep is not None and tok == "a1":
            os.symlink(real_sweep, root / filename)
        else:
            pts = rng.normal(size=(20, 5)).astype(np.float32)
            write_points(root / filename, pts)
        sample_data.append({"token": tok, "sample_token": smp, "ego_pose_token": "ep_" + tok,
                            "calibrated_sensor_token": "cs_lidar", "timestamp": ts, "fileformat": "pcd",
                            "is_key_frame": key, "height": 0, "width": 0, "filename": filename,
                            "prev": prev, "next": nxt})  # fmt: skip
        expected[tok] = E @ cs_pose
    sample_data.append({"token": "c0", "sample_token": "smpA", "ego_pose_token": "ep_a0",
                        "calibrated_sensor_token": "cs_cam", "timestamp": 1001, "fileformat": "jpg",
                        "is_key_frame": True, "height": 900, "width": 1600,
                        "filename": "samples/CAM_FRONT/x.jpg", "prev": "", "next": ""})  # fmt: skip
    order = rng.permutation(len(sample_data))
    tabs = {"sample_data": [sample_data[i] for i in order], "ego_pose": ego_poses[::-1],
            "calibrated_sensor": calibrated, "sensor": sensor}  # fmt: skip
    if with_scenes:
        tabs |= {"scene": scenes, "sample": samples}
    for name, table in tabs.items():
        (tables / f"{name}.json").write_text(json.dumps(table))
    return expected


def test_nuscenes_tables_poses_order_segments(tmp_path):
    expected = make_nuscenes(tmp_path)
    ds = NuScenes(tmp_path, "v1.0-mini")
    # scenes sorted by name (scene-0061 = B first), scans by timestamp; the camera is ignored
    assert ds.sample_data_tokens == ("b0", "b1", "a0", "a1", "a2")
    assert ds.segment_names == ("scene-0061", "scene-0103")
    assert ds.segment_ids.tolist() == [0, 0, 1, 1, 1]
    assert ds.is_key_frame.tolist() == [True, False, True, False, True]
    assert ds.timestamps_us.tolist() == [9000, 9050, 1000, 1050, 1100]
    np.testing.assert_allclose(ds.timestamps, [9000e-6, 9050e-6, 1000e-6, 1050e-6, 1100e-6])
    for i, tok in enumerate(ds.sample_data_tokens):
        np.testing.assert_allclose(ds.poses[i], expected[tok], atol=1e-9)  # ego_pose . calibrated_sensor
    scan = ds[3]
    assert scan.names == ("x", "y", "z", "intensity", "ring") and scan.points.shape == (20, 5)
    assert scan.path == tmp_path / "sweeps" / "LIDAR_TOP" / "n000__LIDAR_TOP__1050.pcd.bin"
    # pairs never cross scenes
    assert [(p.source_index, p.target_index) for p in Consecutive()(ds)] == [(0, 1), (2, 3), (3, 4)]
    assert [(p.source_index, p.target_index) for p in FrameGap(2)(ds)] == [(2, 4)]
    # splits
    assert NuScenes(tmp_path, split="scene-0103").sample_data_tokens == ("a0", "a1", "a2")
    with pytest.raises(ValueError, match=r"split 'mini_val': scenes \['scene-0916'\]"):
        NuScenes(tmp_path, split="mini_val")  # mini_val = scene-0103 + scene-0916: one is missing here
    assert NuScenes(tmp_path, split=["scene-0061"]).sample_data_tokens == ("b0", "b1")
    assert NuScenes(tmp_path, keyframes_only=True).sample_data_tokens == ("b0", "a0", "a2")
    with pytest.raises(ValueError, match="scene-9999"):
        NuScenes(tmp_path, split=["scene-9999"])
    with pytest.raises(FileNotFoundError, match="v1.0-trainval"):
        NuScenes(tmp_path, "v1.0-trainval")


def test_nuscenes_without_scene_tables_uses_chains(tmp_path):
    expected = make_nuscenes(tmp_path, seed=3, with_scenes=False)
    ds = NuScenes(tmp_path)
    assert ds.sample_data_tokens == ("a0", "a1", "a2", "b0", "b1")  # chains ordered by first timestamp
    assert ds.segment_ids.tolist() == [0, 0, 0, 1, 1]
    assert NuScenes(tmp_path, keyframes_only=True).segment_ids.tolist() == [0, 0, 1]
    np.testing.assert_allclose(ds.poses[4], expected["b1"], atol=1e-9)
    with pytest.raises(FileNotFoundError, match="scene.json"):
        NuScenes(tmp_path, split="mini_val")
    (tmp_path / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(FileNotFoundError, match="ego_pose.json"):
        NuScenes(tmp_path)


def test_nuscenes_real_sweep_file(tmp_path):
    sweep = next(need("nuscenes_sweep").glob("*.pcd.bin"))
    make_nuscenes(tmp_path, real_sweep=sweep)
    scan = NuScenes(tmp_path)[3]  # a1
    assert scan.points.shape == (34688, 5)
    assert np.array_equal(scan.points, read_points(sweep))


# ----------------------------------------------------------------------------------------------
# Argoverse 2
# ----------------------------------------------------------------------------------------------

AV2_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def av2_log(tmp_path: Path) -> Path:
    src = need("av2_pair")
    pytest.importorskip("pyarrow", reason="Argoverse 2 tables need pyarrow")
    log = tmp_path / "val" / AV2_LOG
    log.mkdir(parents=True)
    for name in ("sensors", "calibration", "city_SE3_egovehicle.feather"):
        os.symlink(src / name, log / name)
    return tmp_path


def av2_se3(table: dict, i: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([table[k][i] for k in ("qx", "qy", "qz", "qw")]).as_matrix()
    T[:3, 3] = [table[k][i] for k in ("tx_m", "ty_m", "tz_m")]
    return T


def test_argoverse2_real_pair_poses_and_frames(tmp_path):
    import pyarrow.feather as feather

    root = av2_log(tmp_path)
    ds = Argoverse2(root, "val")
    assert len(ds) == 2 and ds.log_ids == (AV2_LOG,) and ds.frame == "lidar"
    assert ds.timestamps_ns.tolist() == [315966265259836000, 315966265360032000]
    assert abs(ds.timestamps[1] - ds.timestamps[0] - 0.100196) < 1e-6
    # independent computation from the tables
    poses = feather.read_table(root / "val" / AV2_LOG / "city_SE3_egovehicle.feather").to_pydict()
    calib = feather.read_table(root / "val" / AV2_LOG / "calibration" / "egovehicle_SE3_sensor.feather").to_pydict()
    ego_lidar = av2_se3(calib, calib["sensor_name"].index("up_lidar"))
    for k, t in enumerate(ds.timestamps_ns):
        j = poses["timestamp_ns"].index(int(t))  # the exact timestamp is in the table
        np.testing.assert_allclose(ds.poses[k], av2_se3(poses, j) @ ego_lidar, atol=1e-9)
    raw = read_points(ds.paths[0])
    scan = ds[0]
    assert scan.names == ("x", "y", "z", "intensity", "laser_number", "offset_ns")
    np.testing.assert_allclose(move(scan.points, ego_lidar), raw[:, :3], atol=2e-5)  # points now in up_lidar
    assert np.array_equal(scan.points[:, 3:], raw[:, 3:])
    ego = Argoverse2(root, "val", frame="ego")
    assert np.array_equal(ego[0].points, raw)
    np.testing.assert_allclose(ego.poses[1] @ ego_lidar, ds.poses[1], atol=1e-9)
    # both frames describe the same world points
    np.testing.assert_allclose(move(ds[1].points, ds.poses[1]), move(ego[1].points, ego.poses[1]), atol=1e-3)


def test_argoverse2_relative_pose_agrees_with_small_gicp(tmp_path):
    small_gicp = pytest.importorskip("small_gicp")
    ds = Argoverse2(av2_log(tmp_path), "val")
    (pair,) = Consecutive().pairs(ds)
    T = pair.T_source_to_target  # inv(P_1) @ P_0
    src, tgt = ds[0].points[:, :3].astype(np.float64), ds[1].points[:, :3].astype(np.float64)
    result = small_gicp.align(tgt, src, np.eye(4), registration_type="GICP", downsampling_resolution=0.1,
                              max_correspondence_distance=0.5, num_threads=1, max_iterations=50)  # fmt: skip
    assert result.converged
    E = inv(T) @ result.T_target_source
    assert np.linalg.norm(E[:3, 3]) < 0.02  # 2 cm
    assert np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()) < 0.2
    assert np.linalg.norm(T[:3, 3]) > 0.05  # the pair is not trivially the identity


def write_feather(path: Path, columns: dict) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    path.parent.mkdir(parents=True, exist_ok=True)
    feather.write_feather(pa.table(columns), path)


def test_argoverse2_synthetic_logs_and_pose_tolerance(tmp_path):
    pytest.importorskip("pyarrow", reason="Argoverse 2 tables need pyarrow")
    rng = np.random.default_rng(5)
    E_L = random_pose(rng, 1.0)
    qw, qx, qy, qz = quat_wxyz(E_L[:3, :3])
    for log, sweeps, offset in (("log_b", [2000, 1000], 0), ("log_a", [5000], 300)):
        d = tmp_path / "train" / log
        for t in sweeps:
            write_feather(d / "sensors" / "lidar" / f"{t}.feather",
                          {"x": rng.normal(size=8).astype(np.float32), "y": np.zeros(8, np.float32),
                           "z": np.ones(8, np.float32), "intensity": np.arange(8, dtype=np.uint8)})  # fmt: skip
        ts = sorted(sweeps)
        write_feather(d / "city_SE3_egovehicle.feather",
                      {"timestamp_ns": np.array([t + offset for t in ts], np.int64), "qw": np.ones(len(ts)),
                       "qx": np.zeros(len(ts)), "qy": np.zeros(len(ts)), "qz": np.zeros(len(ts)),
                       "tx_m": np.array(ts, float), "ty_m": np.zeros(len(ts)), "tz_m": np.zeros(len(ts))})  # fmt: skip
        write_feather(d / "calibration" / "egovehicle_SE3_sensor.feather",
                      {"sensor_name": ["ring_front_center", "up_lidar"], "qw": [1.0, qw], "qx": [0.0, qx],
                       "qy": [0.0, qy], "qz": [0.0, qz], "tx_m": [0.0, E_L[0, 3]], "ty_m": [0.0, E_L[1, 3]],
                       "tz_m": [0.0, E_L[2, 3]]})  # fmt: skip
    ds = Argoverse2(tmp_path, "train")
    assert ds.log_ids == ("log_a", "log_b")
    assert ds.timestamps_ns.tolist() == [5000, 1000, 2000] and ds.segment_ids.tolist() == [0, 1, 1]
    expected = E_L.copy()
    expected[0, 3] += 1000.0  # city_SE3_ego(1000) is a pure shift by 1000 m in x
    np.testing.assert_allclose(ds.poses[1], expected, atol=1e-9)
    assert [(p.source_index, p.target_index) for p in Consecutive()(ds)] == [(1, 2)]
    assert Argoverse2(tmp_path, "train", log_ids=["log_b"]).timestamps_ns.tolist() == [1000, 2000]
    with pytest.raises(ValueError, match=r"sweep 5000 has no ego pose within 100 ns .*300 ns away"):
        Argoverse2(tmp_path, "train", pose_tolerance_ns=100)
    with pytest.raises(ValueError, match="not found"):
        Argoverse2(tmp_path, "train", log_ids=["nope"])
    with pytest.raises(ValueError, match="frame"):
        Argoverse2(tmp_path, "train", frame="camera")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------
# generic folders
# ----------------------------------------------------------------------------------------------


def make_folder(d: Path, n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        p = rng.normal(size=(10 + i, 4)).astype(np.float32)
        write_points(d / f"scan_{i:03d}.npy", p)
        out.append(p)
    (d / "readme.txt").write_text("not a point file")
    return out


def test_generic_folder_kitti_and_tum(tmp_path):
    pts = make_folder(tmp_path / "scans", 4)
    rng = np.random.default_rng(1)
    P = np.array([random_pose(rng) for _ in range(4)])
    ds = GenericFolder(tmp_path / "scans")
    assert len(ds) == 4 and ds.poses is None and [p.name for p in ds.paths][0] == "scan_000.npy"
    assert np.array_equal(ds[3].points, pts[3])
    write_kitti_poses(tmp_path / "poses.txt", P)
    ds = GenericFolder(tmp_path / "scans", tmp_path / "poses.txt")
    assert np.array_equal(ds.poses, P) and np.array_equal(ds[2].pose, P[2])
    # 13 columns: aligned by frame index (position in the sorted list)
    write_kitti_poses(tmp_path / "p13.txt", P[[1, 3]], frames=[1, 3])
    ds = GenericFolder(tmp_path / "scans", tmp_path / "p13.txt")
    assert ds[0].pose is None and ds[2].pose is None
    assert np.array_equal(ds[1].pose, P[1]) and np.array_equal(ds[3].pose, P[3])
    assert [(p.source_index, p.target_index) for p in FrameGap(2)(ds)] == [(1, 3)]
    write_kitti_poses(tmp_path / "p13bad.txt", P[[1, 3]], frames=[1, 4])
    with pytest.raises(ValueError, match="frame 4 but .* only 4 point files"):
        GenericFolder(tmp_path / "scans", tmp_path / "p13bad.txt")
    # TUM
    write_tum_poses(tmp_path / "t.txt", np.array([10.0, 10.1, 10.2, 10.3]), P)
    ds = GenericFolder(tmp_path / "scans", tmp_path / "t.txt", pose_format="tum")
    np.testing.assert_allclose(ds.poses, P, atol=1e-12)
    assert ds[1].timestamp == 10.1
    write_tum_poses(tmp_path / "t3.txt", np.array([1.0, 2.0, 3.0]), P[:3])
    with pytest.raises(ValueError, match=r"has 3 poses but .* has 4 point files"):
        GenericFolder(tmp_path / "scans", tmp_path / "t3.txt", pose_format="tum")
    # arrays
    assert np.array_equal(GenericFolder(tmp_path / "scans", P).poses, P)
    with pytest.raises(ValueError, match="3 poses given but .* 4 point files"):
        GenericFolder(tmp_path / "scans", P[:3])
    with pytest.raises(ValueError, match="pose_format"):
        GenericFolder(tmp_path / "scans", tmp_path / "t.txt", pose_format="euroc")  # type: ignore[arg-type]


def test_generic_folder_real_pose_files_mismatch(tmp_path):
    src = need("kitti_hdl64_6frames")
    gt = need("kitti_odometry_poses", "gt", "09.txt")
    b = need("kitti_odometry_poses", "estimates", "b", "09.txt")
    d = tmp_path / "kitti"
    d.mkdir()
    for f in sorted(src.glob("*.bin")):
        os.symlink(f, d / f.name)
    with pytest.raises(ValueError, match=r"has 1591 poses but .* has 6 point files"):
        GenericFolder(d, gt)
    with pytest.raises(ValueError, match=r"frame 1590 but .* only 6 point files"):
        GenericFolder(d, b)
    # the first 6 ground-truth rows fit
    write_kitti_poses(tmp_path / "six.txt", read_kitti_poses(gt)[:6])
    ds = GenericFolder(d, tmp_path / "six.txt")
    assert len(ds) == 6 and ds[5].points.shape[1] == 4
    np.testing.assert_array_equal(ds.poses, read_kitti_poses(gt)[:6])
