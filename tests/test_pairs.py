"""Tests for lidarreg.data.pairs: protocols and the published KITTI pair lists."""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidarreg.data.datasets import read_kitti_poses
from lidarreg.data.pairs import (
    Consecutive,
    FrameGap,
    MinDistance,
    Pair,
    load_numpy_pickle,
    read_geotransformer_pkl,
    read_hregnet_list,
    relative_transform,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def need(*parts: str) -> Path:
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not found: {path} (../shared/data must sit beside the repository)")
    return path


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(n, 3))).as_matrix()
    P[:, :3, 3] = rng.normal(size=(n, 3)) * 10
    return P


def line_poses(x: list[float]) -> np.ndarray:
    """Poses moving along x (yawing a little, so that the rotation matters)."""
    P = np.tile(np.eye(4), (len(x), 1, 1))
    P[:, 0, 3] = x
    P[:, :3, :3] = Rotation.from_euler("z", np.arange(len(x))[:, None] * 2.0, degrees=True).as_matrix()
    return P


def angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(R).magnitude()))


def index_pairs(pairs) -> list[tuple[int, int]]:
    return [(p.source_index, p.target_index) for p in pairs]


# ----------------------------------------------------------------------------------------------
# protocols
# ----------------------------------------------------------------------------------------------


def test_relative_transform_maps_source_into_target_frame():
    P = random_poses(2, seed=1)
    T = relative_transform(P[0], P[1])
    pts = np.random.default_rng(2).normal(size=(50, 3))
    world_from_source = pts @ P[0, :3, :3].T + P[0, :3, 3]
    in_target = pts @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(in_target @ P[1, :3, :3].T + P[1, :3, 3], world_from_source, atol=1e-12)
    np.testing.assert_allclose(T, np.linalg.inv(P[1]) @ P[0], atol=1e-12)


def test_frame_gap_and_consecutive():
    P = random_poses(25)
    pairs = FrameGap(10).pairs(P)
    assert index_pairs(pairs) == [(i, i + 10) for i in range(15)]
    for p in pairs:
        np.testing.assert_allclose(p.T_source_to_target, np.linalg.inv(P[p.target_index]) @ P[p.source_index], atol=1e-12)
        assert p.metadata["protocol"] == "frame_gap" and p.metadata["k"] == 10
        assert p.metadata["distance"] == pytest.approx(np.linalg.norm(P[p.target_index, :3, 3] - P[p.source_index, :3, 3]))
    assert len(FrameGap(10).pairs(np.tile(np.eye(4), (4071, 1, 1)))) == 4061  # KITTI 08
    assert index_pairs(Consecutive()(P[:4])) == [(0, 1), (1, 2), (2, 3)]
    assert isinstance(pairs[0], Pair) and pairs[0].T_source_to_target.shape == (4, 4)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="k"):
            FrameGap(bad)


def test_protocols_skip_missing_poses_and_segments():
    P = list(random_poses(6))
    P[2] = None
    assert index_pairs(Consecutive()(P)) == [(0, 1), (3, 4), (4, 5)]
    arr = random_poses(6)
    arr[4, 0, 0] = np.nan
    assert index_pairs(FrameGap(2)(arr)) == [(0, 2), (1, 3), (3, 5)]

    class Fake:  # what the datasets expose
        poses = random_poses(6)
        segment_ids = np.array([0, 0, 0, 1, 1, 1])
        segment_names = ("seq-a", "seq-b")

        def __len__(self):
            return 6

    pairs = Consecutive().pairs(Fake())
    assert index_pairs(pairs) == [(0, 1), (1, 2), (3, 4), (4, 5)]
    assert [p.metadata["segment"] for p in pairs] == ["seq-a", "seq-a", "seq-b", "seq-b"]

    class NoPoses(Fake):
        poses = None

    with pytest.raises(ValueError, match="no poses"):
        FrameGap(1).pairs(NoPoses())
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        FrameGap(1).pairs(np.zeros((3, 3, 4)))


def brute_force_at_least(pos: np.ndarray, d: float, start: str, max_gap: int) -> list[tuple[int, int]]:
    out, i, n = [], 0, len(pos)
    while i < n:
        j = next((j for j in range(i + 1, min(n, i + max_gap + 1)) if np.linalg.norm(pos[j] - pos[i]) >= d), None)
        if j is not None:
            out.append((i, j))
        i = j + 1 if (start == "chain" and j is not None) else i + 1
    return out


def test_min_distance_rule_by_hand():
    x = [0, 3, 6, 9, 10, 10.5, 14, 19, 20, 20, 20, 21, 35]
    P = line_poses(x)
    # at least 10 m: 0 -> 10 (frame 4, exactly 10 m counts); next start 5 (10.5) -> 21 (frame 11); 12 has no target
    assert index_pairs(MinDistance(10)(P)) == [(0, 4), (5, 11)]
    every = index_pairs(MinDistance(10, start="every")(P))
    assert every == brute_force_at_least(P[:, :3, 3], 10, "every", 100)
    assert every[:4] == [(0, 4), (1, 6), (2, 7), (3, 7)]
    # FCGF: first frame MORE than 10 m away, minus one: 0 -> frame 5 (10.5 m) - 1 = 4 (10 m, not > 10);
    # 5 -> frame 11 (10.5 m) - 1 = 10 (9.5 m); 11 -> frame 12 - 1 = 11 itself: no pair
    assert index_pairs(MinDistance(10, rule="fcgf")(P)) == [(0, 4), (5, 10)]
    # a just-under pair, as in the published lists: 0 -> 9.99 m
    Q = line_poses([0, 5, 9.99, 10.01, 15])
    assert index_pairs(MinDistance(10, rule="fcgf")(Q)) == [(0, 2)]
    assert index_pairs(MinDistance(10)(Q)) == [(0, 3)]
    for p in MinDistance(10, start="every")(P):
        assert p.metadata["distance"] >= 10
        np.testing.assert_allclose(p.T_source_to_target, np.linalg.inv(P[p.target_index]) @ P[p.source_index], atol=1e-12)
    # max_gap: the target must be within max_gap frames
    assert index_pairs(MinDistance(10, max_gap=4)(P)) == [(0, 4), (8, 12)]
    assert index_pairs(MinDistance(10, max_gap=3)(P)) == [(9, 12)] == brute_force_at_least(P[:, :3, 3], 10, "chain", 3)
    # a standing vehicle gives nothing
    assert MinDistance(10).pairs(line_poses([0.0] * 20)) == []
    for kw in ({"d": 0}, {"start": "all"}, {"rule": "dgr"}, {"max_gap": 0}):
        with pytest.raises(ValueError):
            MinDistance(**kw)


def test_min_distance_random_trajectories_match_brute_force():
    rng = np.random.default_rng(4)
    for trial in range(5):
        steps = rng.uniform(0, 2.0, size=(120, 3)) * [1, 0.3, 0.05]
        P = line_poses(list(np.zeros(120)))
        P[:, :3, 3] = np.cumsum(steps, axis=0)
        for start in ("chain", "every"):
            got = index_pairs(MinDistance(10, start=start, max_gap=30)(P))
            assert got == brute_force_at_least(P[:, :3, 3], 10, start, 30)


# ----------------------------------------------------------------------------------------------
# published lists
# ----------------------------------------------------------------------------------------------


def test_hregnet_list_real_08_first_line_exact():
    path = need("pair_lists", "hregnet_kitti_08.txt")
    pairs = read_hregnet_list(path)
    assert len(pairs) == 4061
    first = path.read_text().splitlines()[0].split()
    assert (pairs[0].source_index, pairs[0].target_index) == (int(first[0]), int(first[1])) == (0, 10)
    expected = np.array([float(t) for t in first[2:]]).reshape(3, 4)
    assert np.array_equal(pairs[0].T_source_to_target[:3], expected)  # parsed exactly
    assert np.array_equal(pairs[0].T_source_to_target[3], [0, 0, 0, 1])
    assert pairs[0].T_source_to_target[0, 3] == -7.0387619758479945
    assert pairs[0].metadata == {"list": "hregnet", "sequence": 8, "line": 1}
    assert all(p.target_index == p.source_index + 10 for p in pairs)
    assert [p.source_index for p in pairs] == list(range(4061))
    R = np.array([p.T_source_to_target[:3, :3] for p in pairs])
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)


def test_hregnet_list_10_matches_frame_gap_on_ground_truth():
    pairs = read_hregnet_list(need("pair_lists", "hregnet_kitti_10.txt"))
    cam = read_kitti_poses(need("kitti_odometry_poses", "gt", "10.txt"))
    mine = FrameGap(10).pairs(cam)
    assert len(pairs) == len(mine) == 1191
    assert index_pairs(pairs) == index_pairs(mine)
    # the rotation angle does not depend on the frame (camera vs LiDAR): the lists are ICP-refined ground truth
    d = [abs(angle_deg(a.T_source_to_target[:3, :3]) - angle_deg(b.T_source_to_target[:3, :3])) for a, b in zip(pairs, mine)]
    assert np.median(d) < 0.1 and max(d) < 1.0


def test_hregnet_list_malformed(tmp_path):
    (tmp_path / "l.txt").write_text("0 10 " + " ".join(["1"] * 12) + "\n1 11 " + " ".join(["1"] * 11) + "\n")
    with pytest.raises(ValueError, match="line 2: expected 14 fields"):
        read_hregnet_list(tmp_path / "l.txt")
    (tmp_path / "m.txt").write_text("a 10 " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(ValueError, match="line 1"):
        read_hregnet_list(tmp_path / "m.txt")


def test_geotransformer_pkl_real():
    path = need("pair_lists", "geotransformer_kitti_test.pkl")
    pairs = read_geotransformer_pkl(path)
    assert len(pairs) == 555
    counts = {s: sum(p.metadata["sequence"] == s for p in pairs) for s in (8, 9, 10)}
    assert counts == {8: 306, 9: 162, 10: 87}
    p = pairs[0]
    assert (p.source_index, p.target_index) == (0, 14)  # frame1 -> frame0
    assert p.metadata["source_file"] == "downsampled/08/000000.npy" and p.metadata["target_file"] == "downsampled/08/000014.npy"
    np.testing.assert_allclose(p.T_source_to_target[:3, 3], [-9.18163957, -0.190400289, -0.235871543], atol=1e-8)
    assert all(q.source_index < q.target_index for q in pairs)
    R = np.array([q.T_source_to_target[:3, :3] for q in pairs])
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    # 0 -> 14 goes further back than the HRegNet 0 -> 10 (-7.04 m): the same direction convention
    assert p.T_source_to_target[0, 3] < -7.04


@pytest.mark.parametrize("seq", [9, 10])
def test_min_distance_fcgf_rule_reproduces_the_published_list(seq):
    pairs = read_geotransformer_pkl(need("pair_lists", "geotransformer_kitti_test.pkl"))
    cam = read_kitti_poses(need("kitti_odometry_poses", "gt", f"{seq:02d}.txt"))
    published = [q for q in pairs if q.metadata["sequence"] == seq]
    fcgf = MinDistance(10, rule="fcgf").pairs(cam)  # FCGF measured on the camera-0 poses
    assert index_pairs(fcgf) == index_pairs(published)
    dist = np.array([p.metadata["distance"] for p in fcgf])
    assert dist.max() < 10.0 and dist.min() > 8.0  # "at least 10 m" pairs that are all under 10 m
    ours = MinDistance(10).pairs(cam)
    assert all(p.metadata["distance"] >= 10.0 for p in ours)
    assert len(ours) == {9: 146, 10: 80}[seq]
    for p in ours[:20]:  # the target is the first frame at least 10 m away
        i, j = p.source_index, p.target_index
        between = np.linalg.norm(cam[i + 1 : j, :3, 3] - cam[i, :3, 3], axis=1)
        assert np.all(between < 10.0)
    # the published transforms are LiDAR-frame, ICP-refined: same rotation angles as the camera-frame poses
    d = [abs(angle_deg(a.T_source_to_target[:3, :3]) - angle_deg(b.T_source_to_target[:3, :3])) for a, b in zip(published, fcgf)]
    assert np.median(d) < 0.2


class _SystemCall:
    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"echo hacked > {self.path}",))


class _Eval:
    def __reduce__(self):
        return (eval, ("1 + 1",))


def test_restricted_unpickler_refuses_everything_but_numpy(tmp_path):
    marker = tmp_path / "hacked"
    for payload in (_SystemCall(marker), _Eval(), [{"transform": _SystemCall(marker)}]):
        for protocol in (2, 4, 5):
            f = tmp_path / "evil.pkl"
            f.write_bytes(pickle.dumps(payload, protocol=protocol))
            with pytest.raises(pickle.UnpicklingError, match="refusing"):
                read_geotransformer_pkl(f)
    assert not marker.exists()
    with pytest.raises(pickle.UnpicklingError, match="object dtype"):
        load_numpy_pickle(io.BytesIO(pickle.dumps(np.array([1, "a"], dtype=object))))
    with pytest.raises(pickle.UnpicklingError):
        load_numpy_pickle(io.BytesIO(pickle.dumps(Path("/tmp"))))


def test_restricted_unpickler_admits_numpy_arrays_and_scalars(tmp_path):
    data = [{"seq_id": 9, "frame0": np.int64(30), "frame1": 12, "transform": np.eye(4) * 2,
             "pcd0": "a.npy", "pcd1": "b.npy", "extra": (np.float32(1.5), np.arange(3, dtype=np.int16), b"raw")}]  # fmt: skip
    for protocol in (2, 3, 4, 5):
        out = load_numpy_pickle(io.BytesIO(pickle.dumps(data, protocol=protocol)))
        assert out[0]["frame0"] == 30 and np.array_equal(out[0]["transform"], np.eye(4) * 2)
        assert out[0]["extra"][1].dtype == np.int16 and out[0]["extra"][2] == b"raw"
        f = tmp_path / f"p{protocol}.pkl"
        f.write_bytes(pickle.dumps(data, protocol=protocol))
        (p,) = read_geotransformer_pkl(f)
        assert (p.source_index, p.target_index, p.metadata["sequence"]) == (12, 30, 9)
    f.write_bytes(pickle.dumps({"not": "a list"}))
    with pytest.raises(ValueError, match="expected a list"):
        read_geotransformer_pkl(f)
    f.write_bytes(pickle.dumps([{"seq_id": 1, "frame0": 1, "frame1": 0, "transform": np.eye(3)}]))
    with pytest.raises(ValueError, match="4x4"):
        read_geotransformer_pkl(f)
