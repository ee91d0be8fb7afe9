"""Sensors and RangeProjection: hand cases, drops, nearest-wins, rings, and every real scan."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch

import lidarreg
from lidarreg import RangeProjection, RingRecoveryError, Sensor, get_sensor, recover_rings

from .conftest import kitti_scan, need_data
from .realdata import real_scans


# ------------------------------------------------------------------------- sensors
def test_presets_and_custom_sensors():
    hdl64 = get_sensor("hdl64")
    assert (hdl64.height, hdl64.width, hdl64.fov_up, hdl64.fov_down) == (64, 1792, 2.0, -24.8)
    hdl32 = get_sensor("HDL32")
    assert (hdl32.height, hdl32.width, hdl32.fov_up, hdl32.fov_down) == (32, 1792, 10.0, -30.0)
    assert set(lidarreg.list_sensors()) == {"hdl64", "hdl32", "av2", "vlp16", "os1-64", "os1-128"}
    big = dataclasses.replace(hdl64, height=128, width=3584)
    assert big.shape == (128, 3584) and big.fov_up == 2.0
    assert get_sensor(big) is big
    vlp16 = get_sensor("vlp16")  # even beams sit in the middle of their rows
    spacing = vlp16.fov / vlp16.height
    assert math.isclose(spacing, 2.0) and math.isclose(vlp16.fov_up, 16.0)
    with pytest.raises(ValueError, match="unknown sensor 'hdl128'; presets: av2, hdl32, hdl64"):
        get_sensor("hdl128")
    with pytest.raises(ValueError, match="fov_down < fov_up"):
        Sensor(64, 1792, -5.0, 2.0, 100.0)
    with pytest.raises(ValueError, match="height must be a positive int"):
        dataclasses.replace(hdl64, height=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        hdl64.height = 32  # type: ignore[misc]


# ---------------------------------------------------------------------- hand cases
def test_hand_computed_pixels():
    proj = RangeProjection("hdl64", rows="elevation")
    pts = torch.tensor([
        [10.0, 0.0, 0.0],     # ahead: column W/2; elevation 0 -> row floor(2 / 26.8 * 64) = 4
        [0.0, 10.0, 0.0],     # left (azimuth +90 deg): column W/4
        [-10.0, 0.0, 0.0],    # behind (azimuth +180 deg): column 0
        [0.0, -10.0, 0.0],    # right: column 3W/4
        [10.0, 0.0, 10.0 * math.tan(math.radians(-20.0))],  # elevation -20 deg: row floor(22 / 26.8 * 64)
        [10.0, 0.0, 10.0 * math.tan(math.radians(5.0))],    # above the field of view
    ], dtype=torch.float64)
    pix = proj.pixel_coords(pts)
    assert pix.tolist() == [[4, 896], [4, 448], [4, 0], [4, 1344], [52, 896], [-1, -1]]


def test_drops_are_counted_and_never_written():
    proj = RangeProjection("hdl64", rows="elevation")
    pts = torch.tensor([
        [10.0, 0.0, 0.0],
        [float("nan"), 1.0, 0.0],
        [float("inf"), 1.0, 0.0],
        [0.0, 0.0, 0.0],
        [200.0, 0.0, 0.0],        # beyond max_range 120 m
        [10.0, 0.0, 5.0],         # above the field of view
        [10.0, 0.0, -10.0],       # below
        [20.0, 0.0, 0.0],         # same pixel as the first, farther: occluded
    ])
    img = proj(pts)
    s = img.stats[0]
    assert (s.num_points, s.valid_pixels, s.occluded, s.nonfinite, s.origin, s.out_of_range, s.out_of_fov) == (8, 1, 1, 2, 1, 1, 2)
    assert s.valid_pixels + s.occluded + s.dropped == s.num_points
    assert int(img.mask.sum()) == 1 and torch.isfinite(img.xyz).all()
    assert img.index[0, 4, 896] == 0 and img.xyz[0, 4, 896].tolist() == [10.0, 0.0, 0.0]
    assert proj.pixel_coords(pts)[:, 0].tolist() == [4, -1, -1, -1, -1, -1, -1, 4]


def test_nearest_wins_whatever_the_order_and_ties_go_to_the_lower_index():
    proj = RangeProjection("hdl64", rows="elevation")
    near, far = [5.0, 0.0, 0.0], [10.0, 0.0, 0.0]
    for order in ([near, far], [far, near]):
        img = proj(torch.tensor(order))
        assert img.xyz[0, 4, 896].tolist() == near
        assert img.index[0, 4, 896] == order.index(near)
    img = proj(torch.tensor([[7.0, 0.0, 0.0, 1.0], [7.0, 0.0, 0.0, 2.0]]))  # same point twice
    assert img.index[0, 4, 896] == 0 and img.features[0, 4, 896].tolist() == [1.0]


def test_batch_of_ragged_clouds_equals_one_by_one():
    g = torch.Generator().manual_seed(0)
    clouds = [torch.randn(n, 4, generator=g) * torch.tensor([20.0, 20.0, 1.0, 1.0]) for n in (3000, 500, 0)]
    proj = RangeProjection("hdl64", rows="elevation")
    batch = proj(clouds, feature_names=["intensity"])
    assert batch.xyz.shape == (3, 64, 1792, 3) and batch.feature_names == ("intensity",)
    for b, c in enumerate(clouds):
        single = proj(c)
        assert torch.equal(batch.xyz[b], single.xyz[0])
        assert torch.equal(batch.index[b], single.index[0])
        assert torch.equal(batch.features[b], single.features[0])
        assert batch.stats[b] == single.stats[0]
    assert batch.stats[2].num_points == 0 and not bool(batch.mask[2].any())


def test_dtypes_numpy_and_bad_input():
    proj = RangeProjection("vlp16")
    pts = np.array([[10.0, 1.0, 0.5]], dtype=np.float64)
    img = proj(pts)
    assert img.xyz.dtype == torch.float64 and img.mask.sum() == 1
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\+\)"):
        proj(torch.zeros(5, 2))
    with pytest.raises(TypeError, match="points must be float32 or float64, got int64"):
        proj(torch.zeros(5, 3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"points\[1\] has 4 columns but points\[0\] has 3"):
        proj([torch.zeros(2, 3), torch.zeros(2, 4)])
    with pytest.raises(TypeError, match="torch.Tensor or numpy array"):
        proj("scan.bin")
    with pytest.raises(ValueError, match="rows must be None or one of"):
        RangeProjection("hdl64", rows="beam")
    with pytest.raises(ValueError, match="feature_names has 2 names"):
        proj(torch.zeros(2, 4), feature_names=["a", "b"])


# --------------------------------------------------------------------------- rings
def _naive_split_count(pts: np.ndarray) -> int:
    az = np.arctan2(pts[:, 1], pts[:, 0])
    return int((np.abs(np.diff(az)) > np.pi).sum()) + 1


@pytest.mark.real_data
def test_ring_recovery_on_kitti_is_robust():
    pts = kitti_scan(0)
    assert _naive_split_count(pts) == 73  # the naive split at every azimuth jump
    xyz = torch.from_numpy(pts[:, :3])
    ring = recover_rings(xyz, max_rings=64)
    assert int(ring.min()) == 0 and int(ring.max()) == 63
    assert bool((torch.diff(ring) >= 0).all()), "rings follow the scan order"
    # each ring's median elevation is below the previous one's (KITTI stores top to bottom)
    elev = torch.rad2deg(torch.atan2(xyz[:, 2], torch.hypot(xyz[:, 0], xyz[:, 1])))
    med = torch.stack([elev[ring == r].median() for r in range(64)])
    assert bool((torch.diff(med) < 0).all())
    # the boundaries sit on an elevation jump of at least 0.2 deg (the beam spacing)
    starts = torch.nonzero(torch.diff(ring)).flatten()
    assert float((elev[starts + 1] - elev[starts]).abs().min()) > 0.2
    # a yawed scan (any start azimuth) gives the same rings; a 1 deg roll moves a few
    # ambiguous points next to a boundary only
    def rotate(points, yaw_deg, roll):
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        rx = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(roll), -math.sin(roll)], [0.0, math.sin(roll), math.cos(roll)]])
        return points @ (rz @ rx).T

    for yaw in (37.0, -120.0, 180.0):
        assert torch.equal(recover_rings(rotate(xyz, yaw, 0.0), max_rings=64), ring)
        rolled = recover_rings(rotate(xyz, yaw, 0.0175), max_rings=64)
        assert float((rolled != ring).double().mean()) < 1e-3
    keep = torch.rand(xyz.shape[0], generator=torch.Generator().manual_seed(1)) > 0.4
    assert float((recover_rings(xyz[keep], max_rings=64) != ring[keep]).double().mean()) < 1e-3
    # shuffled points are rejected, not silently mis-assigned
    perm = torch.randperm(xyz.shape[0], generator=torch.Generator().manual_seed(2))
    with pytest.raises(RingRecoveryError, match="not laser by laser"):
        recover_rings(xyz[perm], max_rings=64)


def test_unusable_points_of_a_real_scan_change_only_their_own_pixels():
    # a scan whose every point is usable takes no selection; one with non-finite points and
    # points at the origin must give the image of the scan without them
    pts = torch.from_numpy(kitti_scan(0)[:, :3].copy())
    proj = lidarreg.RangeProjection("hdl64")
    gen = torch.Generator().manual_seed(3)
    bad = torch.randperm(pts.shape[0], generator=gen)[:300]
    broken = pts.clone()
    broken[bad[:100]] = float("nan")
    broken[bad[100:200]] = 0.0
    broken[bad[200:], 2] = float("inf")
    keep = torch.ones(pts.shape[0], dtype=torch.bool)
    keep[bad] = False
    a, b = proj(broken), proj(pts[keep])
    assert a.row_mode == b.row_mode == "ring"
    assert torch.equal(a.mask, b.mask) and torch.equal(a.xyz, b.xyz)
    assert torch.equal(a.row_elevation, b.row_elevation)
    # the pixels' point indices refer to each cloud's own points
    kept = keep.nonzero().squeeze(1)
    assert torch.equal(a.index[a.mask], kept[b.index[b.mask]])
    s = a.stats[0]
    assert (s.nonfinite, s.origin) == (200, 100)
    # and the scan itself: every point usable, the same pixels as when one point is not
    full, one = proj(pts), proj(torch.cat([pts, torch.full((1, 3), float("nan"))]))
    assert torch.equal(full.xyz, one.xyz) and torch.equal(full.row_elevation, one.row_elevation)


@pytest.mark.real_data
@pytest.mark.parametrize("frame", range(6))
def test_ring_rows_keep_more_kitti_points_than_elevation_rows(frame):
    pts = kitti_scan(frame)
    ring = RangeProjection("hdl64", rows="ring")(pts)
    elev = RangeProjection("hdl64", rows="elevation")(pts)
    assert ring.row_mode == "ring" and elev.row_mode == "elevation"
    r, e = ring.stats[0].retained_fraction, elev.stats[0].retained_fraction
    assert r > 0.81 and e < 0.72, (r, e)
    if frame == 3:
        # the number quoted in the issue: even elevation bins keep 88,089 of 124,167 (71%)
        assert abs(elev.stats[0].valid_pixels - 88_089) <= 2
    # ring rows go from the top beam down
    re_ = ring.row_elevation[0]
    assert bool((torch.diff(re_) < 0).all())
    assert RangeProjection("hdl64")(pts).row_mode == "ring"  # the preset's default


def test_auto_ring_mode_falls_back_with_a_warning_but_explicit_ring_raises():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(4000, 3, generator=g) * torch.tensor([20.0, 20.0, 1.0])
    with pytest.warns(UserWarning, match="fall back to even elevation bins"):
        img = RangeProjection("hdl64")(pts)
    assert img.row_mode == "elevation"
    with pytest.raises(RingRecoveryError):
        RangeProjection("hdl64", rows="ring")(pts)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        RangeProjection("hdl64", rows="elevation")(pts)


def test_ring_channel_and_explicit_ring():
    # 3 lasers at elevations +1, -5, -10 degrees; ring ids deliberately not in elevation order
    az = torch.linspace(-math.pi, math.pi, 200)[:-1]
    rows = []
    for ring_id, el in [(2, 1.0), (0, -5.0), (1, -10.0)]:
        d = 15.0
        rows.append(torch.stack([d * torch.cos(az), d * torch.sin(az), torch.full_like(az, d * math.tan(math.radians(el))),
                                 torch.full_like(az, float(ring_id))], 1))
    pts = torch.cat(rows)
    sensor = Sensor(3, 64, 5.0, -15.0, 100.0, rows="ring")
    img = RangeProjection(sensor, ring_channel=3)(pts)
    assert img.row_mode == "ring"
    assert torch.equal(img.row_elevation[0].round(), torch.tensor([1.0, -5.0, -10.0], dtype=img.row_elevation.dtype))
    # every laser fills its own row completely
    assert img.mask.sum(2).tolist() == [[64, 64, 64]]
    same = RangeProjection(sensor)(pts[:, :3], ring=pts[:, 3].long())
    assert torch.equal(same.index, img.index)
    with pytest.raises(ValueError, match="distinct rings but the image has only 3 rows"):
        RangeProjection(sensor)(pts[:, :3], ring=torch.arange(pts.shape[0]) % 4)


# ---------------------------------------------------------------- every real scan
@pytest.mark.real_data
@pytest.mark.parametrize("rows", ["elevation", "ring"])
def test_projection_invariants_on_every_real_scan(rows, record_property):
    need_data()
    pytest.importorskip("pyarrow", reason="pyarrow is needed to read the Argoverse 2 feather files")
    report = {}
    for name, pts, sensor, ring in real_scans():
        proj = RangeProjection(sensor, rows=rows)
        t = torch.from_numpy(pts)
        img = proj(t, ring=None if ring is None else torch.from_numpy(ring))
        s = img.stats[0]
        m = img.mask[0]
        # each valid pixel holds exactly its point, with the point's channels
        assert torch.equal(img.xyz[0][m], t[img.index[0][m], :3]), name
        assert torch.equal(img.features[0][m], t[img.index[0][m], 3:]), name
        assert not bool(img.xyz[0][~m].any()) and bool((img.index[0][~m] == -1).all())
        # each pixel holds the nearest of the points that map to it (ties: lower index)
        pix = proj.pixel_coords(t, ring=None if ring is None else torch.from_numpy(ring))
        kept = pix[:, 0] >= 0
        assert int(kept.sum()) == s.valid_pixels + s.occluded
        key = (t[:, :3].double() ** 2).sum(1).float()
        winner = img.index[0][pix[kept, 0], pix[kept, 1]]
        idx = torch.nonzero(kept).flatten()
        assert bool((winner >= 0).all())
        better = (key[winner] < key[idx]) | ((key[winner] == key[idx]) & (winner <= idx))
        assert bool(better.all()), name
        assert s.valid_pixels + s.occluded + s.dropped == s.num_points == len(pts)
        assert s.valid_pixels == int(m.sum())
        report[name] = (s.valid_pixels, round(s.retained_fraction, 4))
    record_property("valid_pixels", report)
    print(f"\nvalid pixels ({rows} rows):", report)


# ------------------------------------------------------------------------ reproject
def test_reproject_matches_elevation_bins_and_follows_ring_rows():
    g = torch.Generator().manual_seed(5)
    pts = torch.randn(2000, 3, generator=g, dtype=torch.float64) * torch.tensor([20.0, 20.0, 1.5], dtype=torch.float64)
    proj = RangeProjection("hdl64", rows="elevation")
    img = proj(pts)
    pix = proj.pixel_coords(pts)
    inside = pix[:, 0] >= 0
    rep = lidarreg.reproject(pts[None], img.row_elevation, 1792)[0]
    # inside the field of view: the same pixel as the projection (bin edges aside)
    agree = (rep[inside] == pix[inside]).all(-1).double().mean()
    assert float(agree) > 0.999
    # outside: the border rows
    above = (~inside) & (torch.rad2deg(torch.atan2(pts[:, 2], torch.hypot(pts[:, 0], pts[:, 1]))) > 2.0)
    assert bool((rep[above, 0] == 0).all())


@pytest.mark.real_data
def test_reproject_recovers_ring_pixels_of_real_points():
    pts = torch.from_numpy(kitti_scan(0)[:, :3])
    proj = RangeProjection("hdl64", rows="ring")
    img = proj(pts)
    m = img.mask[0]
    kept = pts[img.index[0][m]]
    rows = torch.nonzero(m)[:, 0]
    rep = lidarreg.reproject(kept[None], img.row_elevation, 1792)[0]
    # an HDL-64E laser's elevation varies with range (offset laser origins), so the nearest
    # median elevation is the point's own row for ~46%, within one row for ~90%, within
    # three rows for 99.9% (the refiner's windows are 5 to 11 rows tall)
    gap = (rep[:, 0] - rows).abs()
    assert float((gap == 0).double().mean()) > 0.4
    assert float((gap <= 1).double().mean()) > 0.85
    assert float((gap <= 3).double().mean()) > 0.995
    assert torch.equal(rep[:, 1], torch.nonzero(m)[:, 1])
    bad = lidarreg.reproject(torch.tensor([[[float("nan"), 0.0, 0.0], [0.0, 0.0, 3.0]]]), img.row_elevation, 1792)
    assert bad.tolist() == [[[-1, -1], [-1, -1]]]


def test_row_medians_of_rings_in_order_equal_those_of_shuffled_rings():
    """The row of each laser and its median elevation do not depend on the point order:
    rings stored one after another take a selection per ring, any other order a sort, and
    both give the lower median, exactly (also for even counts, ties and empty ring ids)."""
    from lidarreg.layers.projection import _rank_rings

    gen = torch.Generator().manual_seed(3)
    counts = torch.tensor([5, 1, 8, 2, 7, 4])
    ring = torch.repeat_interleave(torch.tensor([0, 1, 3, 4, 6, 9]), counts)  # ids 2, 5, 7, 8 unused
    elev = torch.randn(ring.numel(), generator=gen, dtype=torch.float64).mul(3).round(decimals=1)  # ties
    elev += ring.double() * -2.5  # lasers at distinct heights, not in id order after the ties
    rows, row_elev = _rank_rings(ring, elev, 8)
    perm = torch.randperm(ring.numel(), generator=gen)
    rows_p, row_elev_p = _rank_rings(ring[perm], elev[perm], 8)
    assert torch.equal(rows_p, rows[perm])
    assert torch.equal(row_elev_p.nan_to_num(-99.0), row_elev.nan_to_num(-99.0))
    for r in ring.unique():
        e = elev[ring == r].sort().values
        assert row_elev[rows[ring == r][0]] == e[(e.numel() - 1) // 2]  # the lower median
    assert torch.isnan(row_elev[6:]).all() and not torch.isnan(row_elev[:6]).any()
