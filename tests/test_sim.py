"""lidarreg.data.sim: sensor models, the ray caster against a naive one, realism against real KITTI
scans, GICP on consecutive frames, trajectories, determinism, the KITTI writer, pairs, CLI."""

from __future__ import annotations

import dataclasses
import math
import statistics
import warnings

import numpy as np
import pytest
import torch

import lidarreg
from lidarreg.data.sim import (
    HDL64_ELEVATIONS,
    KITTI_TR,
    LABELS,
    LIDAR_MODELS,
    LidarModel,
    Primitives,
    SimulatedPairs,
    Simulator,
    World,
    beam_elevations,
    camera_to_lidar_poses,
    cast_scan,
    collate_pairs,
    get_lidar_model,
    lidar_to_camera_poses,
    pose_matrix,
    write_kitti_sequence,
)
from lidarreg.data.sim import world as W

from .conftest import DATA, kitti_scan, need_data


def _kitti_files():
    return sorted((DATA / "kitti_hdl64_6frames").glob("*.bin"))


@pytest.fixture(scope="module")
def drive0():
    """Six consecutive hdl64 scans of seed 0 (a slow stretch) and three of seed 4 (~12 m/s)."""
    a = list(Simulator("hdl64", seed=0).scans(6, start=40))
    b = list(Simulator("hdl64", seed=4).scans(3, start=60))
    return a, b


def _rel(src, tgt) -> np.ndarray:
    return np.linalg.inv(tgt.pose) @ src.pose


def _errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(T_true) @ T_est
    rot = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(E[:3, :3]) - 1) / 2))))
    return float(np.linalg.norm(E[:3, 3])), rot


# ------------------------------------------------------------------ sensor models
def test_models_cover_every_sensor_preset():
    assert set(LIDAR_MODELS) == set(lidarreg.list_sensors())
    for name, m in LIDAR_MODELS.items():
        sensor = lidarreg.get_sensor(m.sensor)
        assert sensor.name == name and m.lasers == sensor.height, name
        assert m.max_range == sensor.max_range
        assert list(m.elevations) == sorted(m.elevations, reverse=True)  # scan order: highest first
    hdl32 = np.array(LIDAR_MODELS["hdl32"].elevations)
    assert hdl32[0] == pytest.approx(10.67) and hdl32[-1] == pytest.approx(-30.67)
    assert np.allclose(np.diff(hdl32), -4 / 3, atol=1e-3)
    vlp16 = np.array(LIDAR_MODELS["vlp16"].elevations)
    assert np.allclose(vlp16, np.arange(15, -16, -2))
    for name in ("os1-64", "os1-128"):
        e = np.array(LIDAR_MODELS[name].elevations)
        assert e[0] == 22.5 and e[-1] == -22.5 and np.allclose(np.diff(e), np.diff(e)[0], atol=1e-5)
    # HDL-64E: 64 real, unevenly spaced beams (two blocks: ~1/3 deg above, ~1/2 deg below -8 deg)
    hdl64 = LIDAR_MODELS["hdl64"]
    e = np.array(hdl64.elevations)
    assert len(e) == 64 and 2.0 <= e[0] <= 2.7 and -24.8 <= e[-1] <= -23.5
    gaps = -np.diff(e)
    assert 0.25 < np.median(gaps[:31]) < 0.4 and 0.4 < np.median(gaps[32:]) < 0.6
    assert gaps.std() > 0.05
    assert hdl64.columns == 2083 and hdl64.range_noise == 0.02 and hdl64.mount_height == 1.73
    # av2: two VLP-32C, the lower one upside down: every elevation appears mirrored
    av2 = np.array(LIDAR_MODELS["av2"].elevations)
    assert len(av2) == 64 and np.allclose(np.sort(av2), np.sort(-av2)) and av2.max() == 25.0


def test_model_validation_and_lookup():
    assert get_lidar_model("HDL64") is LIDAR_MODELS["hdl64"]
    m = LIDAR_MODELS["vlp16"]
    assert get_lidar_model(m) is m
    with pytest.raises(ValueError, match="unknown sensor 'hdl128'; presets: av2, hdl32, hdl64"):
        get_lidar_model("hdl128")
    with pytest.raises(TypeError, match="preset name or a LidarModel"):
        get_lidar_model(64)
    with pytest.raises(ValueError, match="sorted highest first"):
        dataclasses.replace(m, elevations=(1.0, 2.0))
    with pytest.raises(ValueError, match="one value per laser"):
        dataclasses.replace(m, azimuth_offsets=(0.5,))
    with pytest.raises(ValueError, match="min_range < max_range"):
        dataclasses.replace(m, min_range=200.0)
    with pytest.raises(ValueError, match="pose must be a finite"):
        cast_scan("vlp16", World(0), np.eye(3))


def test_hdl64_beams_are_those_of_the_real_kitti_scans():
    need_data("kitti_hdl64_6frames")
    for f in _kitti_files()[:2]:
        measured = beam_elevations(np.fromfile(f, dtype=np.float32).reshape(-1, 4), 64)
        assert np.abs(measured - np.array(HDL64_ELEVATIONS)).max() < 0.1


# ------------------------------------------------------------------ ray caster vs naive
def _naive_first_hit(d: np.ndarray, p: np.ndarray, scene: dict) -> np.ndarray:
    """Distance along unit rays d (n, 3) from p to the first surface (inf if none), object by object."""
    best = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for lo, hi in scene["boxes"]:  # slab test, one box at a time
            t1, t2 = (np.asarray(lo) - p) / d, (np.asarray(hi) - p) / d
            tn, tf = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
            best = np.where((tn <= tf) & (tn > 0), np.minimum(best, tn), best)
        for cx, cy, r, z0, z1 in scene["cyls"]:
            ox, oy = p[0] - cx, p[1] - cy
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = ox * d[:, 0] + oy * d[:, 1]
            disc = b * b - a * (ox * ox + oy * oy - r * r)
            t = (-b - np.sqrt(disc)) / a
            z = p[2] + t * d[:, 2]
            best = np.where((disc >= 0) & (t > 0) & (z >= z0) & (z <= z1), np.minimum(best, t), best)
        for c, r in scene["spheres"]:
            oc = p - np.asarray(c)
            b = d @ oc
            disc = b * b - (oc @ oc - r * r)
            t = -b - np.sqrt(disc)
            best = np.where((disc >= 0) & (t > 0), np.minimum(best, t), best)
        t = -p[2] / d[:, 2]  # the flat ground z = 0
        best = np.where((d[:, 2] < 0) & (t > 0), np.minimum(best, t), best)
    return best


class _Flat(W.Terrain):
    def __init__(self):
        super().__init__(0, 0.0)
        self.slope = np.zeros(2)
        self.amp = np.zeros(6)


@pytest.mark.parametrize("tilt", [0.0, 3.0])
def test_ray_caster_matches_a_naive_caster(tilt):
    g = np.random.default_rng(7)
    boxes, cyls, spheres = [], [], []
    for _ in range(40):
        c = g.uniform(-40, 40, 2)
        h = g.uniform(0.3, 4.0, 3)
        lo = np.array([c[0] - h[0], c[1] - h[1], g.uniform(-0.5, 2.0)])
        boxes.append((lo, lo + np.array([2 * h[0], 2 * h[1], g.uniform(0.5, 12.0)])))
    for _ in range(15):
        c = g.uniform(-30, 30, 2)
        cyls.append((c[0], c[1], g.uniform(0.05, 0.6), -0.2, g.uniform(1.0, 8.0)))
    for _ in range(10):
        spheres.append((np.r_[g.uniform(-30, 30, 2), g.uniform(2, 8)], g.uniform(0.5, 3.0)))
    # keep the sensor (at the origin, 1.73 m up) outside every object
    p = np.array([0.3, -0.2, 1.73])
    boxes = [b for b in boxes if not (np.all(b[0][:2] - 1 < p[:2]) and np.all(p[:2] < b[1][:2] + 1))]
    cyls = [c for c in cyls if math.hypot(c[0] - p[0], c[1] - p[1]) > c[2] + 1]
    spheres = [s for s in spheres if np.linalg.norm(s[0] - p) > s[1] + 1]
    prims = Primitives(
        boxes=W._boxes(np.array([b[0] for b in boxes]), np.array([b[1] for b in boxes]), 0.5, W.BUILDING),
        cyls=W._cyls([c[0] for c in cyls], [c[1] for c in cyls], [c[2] for c in cyls], [c[3] for c in cyls],
                     [c[4] for c in cyls], 0.5, W.POLE),
        ells=W._ells(np.array([s[0] for s in spheres]), [s[1] for s in spheres], [s[1] for s in spheres], 0.0,
                     np.zeros((len(spheres), 3)), 0.5, W.PEDESTRIAN),
    )
    world = World(0)
    world.terrain = _Flat()
    world.static_near = lambda xy, radius: prims  # type: ignore[method-assign]
    model = LidarModel("test", tuple(np.linspace(12.0, -25.0, 24)), 720, 100.0, min_range=0.5, range_noise=0.0,
                       dropout=0.0, detect_ref=1e-12, ego_boxes=(), intensity_noise=0.0)
    pose = pose_matrix(p[0], p[1], p[2], 0.7, math.radians(tilt), math.radians(-tilt / 2))
    scan = cast_scan(model, world, pose, dynamic=False)
    # every ray of the model, in the world frame, cast naively
    el = np.radians(np.array(model.elevations))[:, None]
    az = 2 * np.pi * (np.arange(model.columns) + 0.5) / model.columns
    d_sensor = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) + 0 * az], -1).reshape(-1, 3)
    t = _naive_first_hit(d_sensor @ pose[:3, :3].T, p, {"boxes": boxes, "cyls": cyls, "spheres": spheres})
    expect = np.isfinite(t) & (t > model.min_range) & (t <= model.max_range)
    assert abs(len(scan) - int(expect.sum())) <= 2  # detection model: at most a stray ray at ~max range
    # every point lies at the first hit of its own ray, in scan order
    rng = np.linalg.norm(scan.points[:, :3].astype(np.float64), axis=1)
    t_own = _naive_first_hit(scan.points[:, :3] / rng[:, None] @ pose[:3, :3].T, p,
                             {"boxes": boxes, "cyls": cyls, "spheres": spheres})
    assert np.abs(rng - t_own).max() < 2e-3
    assert np.all(np.diff(scan.ring) >= 0)
    assert {int(v) for v in np.unique(scan.labels)} <= {W.GROUND, W.BUILDING, W.POLE, W.PEDESTRIAN}


def test_ground_points_lie_on_the_terrain():
    sim = Simulator("hdl64", seed=2)
    sim.model = dataclasses.replace(sim.model, range_noise=0.0)
    scan = sim.scan(15)
    g = scan.labels == W.GROUND
    assert g.sum() > 20000
    world_pts = scan.points[g, :3].astype(np.float64) @ scan.pose[:3, :3].T + scan.pose[:3, 3]
    dz = world_pts[:, 2] - sim.world.terrain.height(world_pts[:, 0], world_pts[:, 1])
    assert np.abs(dz).max() < 0.01
    assert np.ptp(sim.world.terrain.height(world_pts[:, 0], world_pts[:, 1])) > 0.05  # not flat


def test_range_noise_dropout_and_intensity():
    sim = Simulator("hdl64", seed=1)
    traj = sim.trajectory(31)
    kw = dict(pose=traj.poses[30], time=float(traj.times[30]))
    noisy = cast_scan(sim.model, sim.world, rng=np.random.default_rng(5), **kw)
    clean = cast_scan(dataclasses.replace(sim.model, range_noise=0.0), sim.world, rng=np.random.default_rng(5), **kw)
    # same noise stream -> the same rays return; the ranges differ by the noise
    assert len(noisy) == len(clean)
    hard = ~np.isin(clean.labels, [W.VEGETATION])
    dr = np.linalg.norm(noisy.points[hard, :3], axis=1) - np.linalg.norm(clean.points[hard, :3], axis=1)
    assert 0.018 < dr.std() < 0.022 and abs(dr.mean()) < 0.001
    # dropout: more misses far away
    nodrop = cast_scan(dataclasses.replace(sim.model, dropout=0.0, detect_ref=1e-12), sim.world,
                       rng=np.random.default_rng(5), **kw)
    assert len(nodrop) > len(noisy)
    r_all, r_kept = np.linalg.norm(nodrop.points[:, :3], axis=1), np.linalg.norm(noisy.points[:, :3], axis=1)
    kept_near = (r_kept < 20).sum() / (r_all < 20).sum()
    kept_far = (r_kept > 50).sum() / max(1, (r_all > 50).sum())
    assert kept_far < kept_near - 0.1
    # intensity: in [0, 1], quantised like KITTI's, brighter at normal incidence (walls vs road far away)
    i = noisy.points[:, 3]
    assert i.min() >= 0 and i.max() <= 1 and np.allclose(i * 100, np.round(i * 100), atol=1e-3)
    assert 0.2 < np.median(i) < 0.4


# ------------------------------------------------------------------ realism vs KITTI
def test_scan_order_rings_and_point_count(drive0):
    scans = drive0[0] + drive0[1]
    counts = [len(s) for s in scans]
    assert all(80_000 <= c <= 130_000 for c in counts), counts
    for s in scans[:3] + scans[-1:]:
        ring = lidarreg.recover_rings(torch.from_numpy(s.points[:, :3]), max_rings=64)
        assert int(ring.max()) + 1 == 64
        # the lasers come back from the order (but for a few points at the ring seams: recover_rings
        # splits at the azimuth of the first point, and a laser may start before it)
        assert (ring.numpy() == s.ring).mean() > 0.97
        az = np.arctan2(s.points[:, 1], s.points[:, 0])
        step = np.remainder(np.diff(az) + np.pi, 2 * np.pi) - np.pi
        assert np.median(step) > 0 and (np.abs(step) < math.radians(5)).mean() > 0.98  # laser by laser, CCW
        assert {int(v) for v in np.unique(s.labels)} >= {1, 2, 3, 4, 5, 6, 8}
    assert any(s.dynamic.any() for s in scans)
    if _kitti_files():
        real = [len(np.fromfile(f, dtype=np.float32)) // 4 for f in _kitti_files()]
        assert 0.7 < statistics.median(counts) / statistics.median(real) < 1.1


def test_range_projection_keeps_a_kitti_like_fraction(drive0):
    need_data("kitti_hdl64_6frames")
    proj = lidarreg.RangeProjection("hdl64")

    def kept(points):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return proj(torch.from_numpy(np.ascontiguousarray(points))).stats[0].retained_fraction

    real = statistics.median(kept(kitti_scan(f)) for f in range(3))
    sim = statistics.median(kept(s.points) for s in drive0[0][:3])
    assert abs(sim - real) < 0.08, (sim, real)
    img = proj(torch.from_numpy(drive0[0][0].points))
    assert img.row_mode == "ring"


def test_gicp_recovers_consecutive_frames(drive0):
    small_gicp = pytest.importorskip("small_gicp")
    slow, fast = drive0
    worst = (0.0, 0.0)
    moved = []
    for seq in (slow, fast):
        for src, tgt in zip(seq[:-1], seq[1:]):
            T = _rel(src, tgt)
            moved.append(float(np.linalg.norm(T[:3, 3])))
            # align(target, source, init): returns T_target_source, mapping source points into the target
            res = small_gicp.align(tgt.points[:, :3].astype(np.float64), src.points[:, :3].astype(np.float64),
                                   np.eye(4), downsampling_resolution=0.25, max_correspondence_distance=1.0,
                                   num_threads=2, max_iterations=50)
            assert res.converged
            te, re = _errors(res.T_target_source, T)
            worst = (max(worst[0], te), max(worst[1], re))
    assert worst[0] < 0.05 and worst[1] < 0.2, worst
    assert max(moved) > 1.0  # the fast drive moves > 1 m per frame


# ------------------------------------------------------------------ trajectories
def test_trajectories_are_kitti_like():
    any_turn = False
    for seed in range(4):
        sim = Simulator("hdl64", seed=seed)
        traj = sim.trajectory(400)
        assert traj.speeds.min() >= 0 and traj.speeds.max() <= 15.0
        d10 = np.linalg.norm(traj.poses[10:, :3, 3] - traj.poses[:-10, :3, 3], axis=1)
        assert d10.max() <= 15.0 and d10.max() > 8.0
        # sensor 1.73 m above the ground, nearly level, rigid rotations
        p = traj.poses[:, :3, 3]
        h = p[:, 2] - sim.world.terrain.height(p[:, 0], p[:, 1])
        assert np.allclose(h, 1.73, atol=0.02)
        R = traj.poses[:, :3, :3]
        assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
        assert np.degrees(np.arccos(R[:, 2, 2])).max() < 4.0
        yaw = np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
        any_turn |= np.ptp(yaw) > math.radians(60)
        # prefixes agree whatever the number of frames asked for
        short = Simulator("hdl64", seed=seed).trajectory(25)
        assert np.array_equal(short.poses, traj.poses[:25])
    assert any_turn


def test_moving_objects_move_and_static_ones_do_not():
    world = World(3)
    xy = np.array([10.0, 5.0])
    a = world.dynamic_near(100.0, xy, 80.0)
    b = world.dynamic_near(100.1, xy, 80.0)
    assert len(a.boxes) > 30 and len(a.cyls) > 5
    assert not np.array_equal(a.boxes["lo"][:12], b.boxes["lo"][:12])
    step = np.abs(a.boxes["lo"][:6] - b.boxes["lo"][:6]).max()
    assert 0.4 < step < 1.5  # 4-14 m/s over 0.1 s
    s1, s2 = world.static_near(xy, 80.0), World(3).static_near(xy, 80.0)
    assert np.array_equal(s1.boxes["lo"], s2.boxes["lo"]) and np.array_equal(s1.ells["c"], s2.ells["c"])
    # nothing moving overlaps the ego vehicle
    c = world.dynamic_near(100.0, xy, 80.0, ego_xy=xy)
    inside = ((c.boxes["lo"][:, 0] - 1 <= xy[0]) & (xy[0] <= c.boxes["hi"][:, 0] + 1)
              & (c.boxes["lo"][:, 1] - 1 <= xy[1]) & (xy[1] <= c.boxes["hi"][:, 1] + 1))
    assert not inside.any()
    assert set(LABELS) == set(range(11))


# ------------------------------------------------------------------ determinism and the KITTI writer
def _write(tmp_path, name, seed, frames=3, sensor="vlp16"):
    sim = Simulator(sensor, seed=seed)
    out = tmp_path / name
    scans = list(sim.scans(frames))
    write_kitti_sequence(out, [(s.points, s.pose) for s in scans], times=sim.trajectory(frames).times)
    return out, scans


def _all_bytes(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_different_seed_different_scene(tmp_path):
    a, _ = _write(tmp_path, "a", seed=11)
    b, _ = _write(tmp_path, "b", seed=11)
    c, _ = _write(tmp_path, "c", seed=12)
    fa, fb, fc = _all_bytes(a), _all_bytes(b), _all_bytes(c)
    assert set(fa) == {"calib.txt", "poses.txt", "times.txt", "velodyne/000000.bin", "velodyne/000001.bin",
                       "velodyne/000002.bin"}
    assert fa == fb
    assert fa["velodyne/000000.bin"] != fc["velodyne/000000.bin"] and fa["poses.txt"] != fc["poses.txt"]
    wa, wc = World(11), World(12)
    assert wa.line(0, 0).pos != wc.line(0, 0).pos
    assert not np.array_equal(wa.block(0, 0).boxes["lo"][:5], wc.block(0, 0).boxes["lo"][:5])


def test_kitti_sequence_reads_back(tmp_path):
    out, scans = _write(tmp_path, "seq", seed=5, frames=4, sensor="hdl32")
    from lidarreg.data.datasets import KITTIOdometry, read_kitti_calib
    from lidarreg.data.io import read_points

    calib = read_kitti_calib(out / "calib.txt")
    assert np.allclose(calib["Tr"], KITTI_TR) and calib["P2"].shape == (3, 4)
    ds = KITTIOdometry(out)
    assert len(ds) == 4
    rel = np.linalg.inv(scans[0].pose) @ np.array([s.pose for s in scans])
    assert np.allclose(ds.poses, rel, atol=1e-9)
    # KITTI's Tr is orthonormal to ~1e-7 only, and the reader inverts it as a rigid transform
    assert np.allclose(ds.poses[0], np.eye(4), atol=1e-6)
    assert np.array_equal(np.loadtxt(out / "poses.txt")[0], np.eye(4)[:3].reshape(-1))
    cam = np.loadtxt(out / "poses.txt").reshape(-1, 3, 4)
    assert np.allclose(cam, lidar_to_camera_poses(rel)[:, :3], atol=1e-10)
    assert np.allclose(camera_to_lidar_poses(lidar_to_camera_poses(rel)), rel)
    assert np.allclose(cam[1, :3, 3], KITTI_TR[:3, :3] @ rel[1, :3, 3] - (KITTI_TR[:3, :3] @ rel[1, :3, :3]
                       @ KITTI_TR[:3, :3].T - np.eye(3)) @ KITTI_TR[:3, 3], atol=1e-9)
    for k in (0, 3):
        assert np.array_equal(read_points(out / "velodyne" / f"{k:06d}.bin"), scans[k].points)
        assert np.array_equal(ds[k].points[:, :4], scans[k].points)
    times = np.loadtxt(out / "times.txt")
    assert np.allclose(times, np.arange(4) * 0.1, atol=1e-6)


# ------------------------------------------------------------------ pairs and sequence API
def test_sequence_api_and_simulated_pairs():
    sim = Simulator("vlp16", seed=3)
    seq = sim.sequence(3, start=5)
    assert np.array_equal(seq[0][1], np.eye(4)) or np.allclose(seq[0][1], np.eye(4), atol=1e-12)
    scans = list(sim.scans(3, start=5))
    assert np.allclose(seq[2][1], np.linalg.inv(scans[0].pose) @ scans[2].pose)
    assert np.array_equal(seq[1][0], scans[1].points) and seq[1][0].dtype == np.float32

    pairs = SimulatedPairs("vlp16", frame_gap=10, seed=1, length=6, pairs_per_world=3, stride=15)
    src, tgt, T = pairs[4]
    assert src.dtype == torch.float32 and src.shape[1] == 4 and T.shape == (4, 4)
    w, a, b = pairs.frames(4)
    assert b - a == 10
    sim = pairs._simulator(w)
    s, t = sim.scan(a), sim.scan(b)
    assert torch.equal(src, torch.from_numpy(s.points)) and torch.equal(tgt, torch.from_numpy(t.points))
    assert np.allclose(T.numpy(), np.linalg.inv(t.pose) @ s.pose, atol=1e-5)
    assert 0.0 <= float(T[:3, 3].norm()) <= 15.0
    again = SimulatedPairs("vlp16", frame_gap=10, seed=1, length=6, pairs_per_world=3, stride=15)[4]
    assert all(torch.equal(x, y) for x, y in zip(pairs[4], again))
    assert not torch.equal(pairs[0][2], pairs[4][2])
    loader = torch.utils.data.DataLoader(pairs, batch_size=2, collate_fn=collate_pairs)
    srcs, tgts, Ts = next(iter(loader))
    assert len(srcs) == 2 and Ts.shape == (2, 4, 4)
    with pytest.raises(ValueError, match="frame_gap"):
        SimulatedPairs(frame_gap=0)
    with pytest.raises(IndexError):
        pairs.frames(6)


def test_every_sensor_simulates_with_recoverable_rings():
    for name, model in LIDAR_MODELS.items():
        s = Simulator(name, seed=0).scan(20)
        ring = lidarreg.recover_rings(torch.from_numpy(s.points[:, :3]), max_rings=model.lasers)
        assert int(ring.max()) + 1 == model.lasers, name
        assert 0.4 * model.lasers * model.columns < len(s) <= model.lasers * model.columns, name


def test_cli_simulate(tmp_path):
    from typer.testing import CliRunner

    from lidarreg.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["simulate", "--help"])
    assert res.exit_code == 0 and "Example: lidarreg simulate" in res.output
    out = tmp_path / "cli"
    res = runner.invoke(app, ["simulate", "--sensor", "vlp16", "--frames", "2", "--seed", "11", "--out", str(out),
                              "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "wrote 2 frames" in res.output
    ref, _ = _write(tmp_path, "ref", seed=11, frames=2)
    assert _all_bytes(out) == _all_bytes(ref)
    res = runner.invoke(app, ["simulate", "--sensor", "hdl128", "--frames", "1", "--out", str(out)])
    assert res.exit_code != 0 and "unknown sensor" in res.output


@pytest.mark.slow
def test_hdl64_scan_time_budget():
    import time

    sim = Simulator("hdl64", seed=0)
    traj = sim.trajectory(60)
    sim.scan(40, traj)
    times = []
    for k in range(41, 48):
        t0 = time.perf_counter()
        sim.scan(k, traj)
        times.append(time.perf_counter() - t0)
    assert statistics.median(times) <= 0.5, times


def test_docs_example_runs():
    import re
    from pathlib import Path

    doc = Path(__file__).resolve().parents[1] / "docs" / "simulator.md"
    code = re.findall(r"```python\n(.*?)```", doc.read_text(), flags=re.S)[0]
    ns: dict = {}
    exec(compile(code, "docs/simulator.md", "exec"), ns)
    assert ns["T_0_to_10"].shape == (4, 4) and ns["source"].shape[1] == 4
    assert np.allclose(ns["T_source_to_target"].numpy()[3], [0, 0, 0, 1])
