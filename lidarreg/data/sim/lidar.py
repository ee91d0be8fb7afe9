"""Spinning-LiDAR sensor models and a fast, vectorised ray caster.

A :class:`LidarModel` fixes the beams (elevation of every laser), the firings per
revolution, the range limits and the noise; :func:`cast_scan` casts its ``H x W`` rays into
a :class:`lidarreg.data.sim.world.World` from one pose and returns a :class:`SimulatedScan` whose
points are stored laser by laser in scan order, like a KITTI ``.bin`` file (so that
:func:`lidarreg.recover_rings` recovers the lasers).

How the casting stays fast (one 64 x 2083 HDL-64 scan in well under 0.5 s on two cores):

* every ray leaves one origin, so each primitive covers a rectangle of the ``H x W`` ray
  grid: a row range from its elevation bounds and a column range from the azimuths of its
  corners. Only the rays of that rectangle are tested against it ("angular culling");
  facade relief that faces away from the sensor is skipped;
* the (ray, primitive) pairs of all primitives of one kind are intersected in one
  vectorised numpy pass (slabs for boxes, quadratics for cylinders and ellipsoids); the
  nearest hit per ray is a ``minimum.at`` reduction;
* the ground height field is intersected per ray with a few Newton steps.

The sensor pose may be tilted (pitch / roll of the vehicle); culling is done in the sensor
frame with bounds that are widened by the tilt, intersections in the world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import world as W
from .world import DYNAMIC_LABELS, Primitives, World

__all__ = [
    "HDL64_ELEVATIONS",
    "KITTI_EGO_BOXES",
    "LIDAR_MODELS",
    "LidarModel",
    "SimulatedScan",
    "beam_elevations",
    "cast_scan",
    "get_lidar_model",
]

#: Apparent beam elevations (degrees) of KITTI's Velodyne HDL-64E: the median elevation,
#: seen from the sensor origin, of each of the 64 rings recovered from the six KITTI scans
#: in ../shared/data (ring 0 first; stable to 0.04 degrees between the scans; see
#: :func:`beam_elevations`). The data sheet's +2 .. -24.8 degrees are the angles of the
#: beams from each laser's own origin, which sits up to ~20 cm above or below the sensor
#: origin; this simulator casts every beam from one origin, so it uses the angles at which
#: KITTI's points actually appear.
HDL64_ELEVATIONS: tuple[float, ...] = (
    2.61, 2.23, 2.0, 1.54, 1.26, 0.83, 0.57, 0.18, -0.16, -0.57, -0.88, -1.22, -1.57, -1.87, -2.17, -2.52,
    -2.84, -3.24, -3.52, -3.91, -4.22, -4.58, -4.89, -5.18, -5.54, -5.85, -6.15, -6.41, -6.78, -7.14, -7.38,
    -7.77, -8.40, -8.91, -9.37, -9.76, -10.22, -10.82, -11.32, -11.75, -12.20, -12.62, -13.15, -13.67, -14.24,
    -14.68, -15.17, -15.54, -16.17, -16.69, -17.26, -17.72, -18.21, -18.63, -19.07, -19.63, -20.13, -20.79,
    -21.26, -21.68, -22.11, -22.75, -23.21, -23.74,
)

# Velodyne VLP-32C beam table (degrees, highest first); it matches the medians of
# laser_number 0..31 of the Argoverse 2 sweeps in ../shared/data to 0.03 degrees
_VLP32C = (
    15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0, -0.333, -0.667, -1.0, -1.333,
    -1.667, -2.0, -2.333, -2.667, -3.0, -3.333, -3.667, -4.0, -4.667, -5.333, -6.148, -7.254, -8.843, -11.31,
    -15.639, -25.0,
)

#: The ego car as boxes (x0, x1, y0, y1, z0, z1) in metres: x forward and y left of the
#: sensor, z above the ground under it. Fitted to the returns missing from KITTI's lowest
#: rings (front: elevations below -21 degrees within +-20 degrees of azimuth; back:
#: below -18 degrees within +-10 to +-40 degrees): bonnet and tailgate of the VW Passat.
#: The roof lies below the reach of the lowest beam.
KITTI_EGO_BOXES: tuple[tuple[float, ...], ...] = (
    (0.0, 2.33, -0.85, 0.85, 0.0, 0.84),
    (-1.82, 0.0, -0.85, 0.85, 0.0, 1.14),
)


@dataclass(frozen=True)
class LidarModel:
    """A spinning multi-beam LiDAR.

    Attributes:
        name: preset name; also the :class:`lidarreg.Sensor` preset for projections
            (``sensor``).
        elevations: elevation of every laser in degrees, highest first: the scan order of
            the lasers (points are stored laser by laser, each laser's sweep from azimuth 0
            counter-clockwise, like KITTI).
        columns: firings per revolution (W); the ray of column ``w`` of laser ``h`` has
            azimuth ``2 pi (w + 0.5 + azimuth_offsets[h]) / W``.
        max_range: returns beyond this are lost (metres); bright targets reach it, dark ones
            or grazing ones less (see ``detect_ref``).
        min_range: closer returns are dropped.
        range_noise: standard deviation of the range noise (metres).
        dropout: probability of a missing return anywhere.
        detect_ref: detection model -- a return of reflectivity ``rho`` at incidence
            ``theta`` is seen up to about ``max_range * sqrt(rho (0.2 + 0.8 cos theta) / detect_ref)``
            (a soft edge 6 % wide; never beyond ``max_range``): the HDL-64E's 120 m on bright
            targets, ~50 m on 10 % ones, less at grazing incidence.
        mount_height: sensor height above the ground (metres).
        azimuth_offsets: per-laser azimuth offset in columns (empty: none).
        ego_boxes: the ego vehicle (see :data:`KITTI_EGO_BOXES`); rays that hit it give no
            return.
        intensity_noise: standard deviation of the intensity noise; intensities are in
            [0, 1], quantised to 0.01 like KITTI's reflectance.
    """

    name: str
    elevations: tuple[float, ...]
    columns: int
    max_range: float
    min_range: float = 1.0
    range_noise: float = 0.02
    dropout: float = 0.015
    detect_ref: float = 0.5
    mount_height: float = 1.73
    azimuth_offsets: tuple[float, ...] = ()
    ego_boxes: tuple[tuple[float, ...], ...] = KITTI_EGO_BOXES
    intensity_noise: float = 0.02
    sensor: str = ""

    def __post_init__(self) -> None:
        el = np.asarray(self.elevations, dtype=np.float64)
        if el.ndim != 1 or len(el) < 1 or not np.all(np.isfinite(el)) or np.any(np.abs(el) >= 89.0):
            raise ValueError(f"LidarModel.elevations must be finite degrees within +-89, got {self.elevations!r}")
        if np.any(np.diff(el) > 0):
            raise ValueError("LidarModel.elevations must be sorted highest first (the scan order of the lasers)")
        if not isinstance(self.columns, int) or self.columns < 8:
            raise ValueError(f"LidarModel.columns must be an int >= 8, got {self.columns!r}")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(f"LidarModel needs 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")
        if self.azimuth_offsets and len(self.azimuth_offsets) != len(el):
            raise ValueError(f"LidarModel.azimuth_offsets needs one value per laser ({len(el)}), "
                             f"got {len(self.azimuth_offsets)}")
        if self.range_noise < 0 or not 0 <= self.dropout < 1:
            raise ValueError("LidarModel needs range_noise >= 0 and 0 <= dropout < 1")

    @property
    def lasers(self) -> int:
        return len(self.elevations)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) = (lasers, columns)."""
        return (self.lasers, self.columns)


def _even(top: float, bottom: float, n: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.round(np.linspace(top, bottom, n), 6))


def _av2() -> LidarModel:
    # two VLP-32C: the upper one upright, the lower one upside down (elevations negated);
    # both are cast from one origin and the lower one fires half a column later
    lasers = sorted([(e, 0.0) for e in _VLP32C] + [(-e, 0.5) for e in _VLP32C], key=lambda p: -p[0])
    return LidarModel("av2", tuple(e for e, _ in lasers), 1800, 200.0, mount_height=2.05,
                      azimuth_offsets=tuple(o for _, o in lasers), sensor="av2")


LIDAR_MODELS: dict[str, LidarModel] = {
    # KITTI: HDL-64E at 10 Hz, ~1.33 M points/s -> 2083 firings per revolution
    "hdl64": LidarModel("hdl64", HDL64_ELEVATIONS, 2083, 120.0, sensor="hdl64"),
    # nuScenes: HDL-32E at 20 Hz, 1084 firings (46.08 us each), +10.67 .. -30.67 in 1.33 deg steps
    "hdl32": LidarModel("hdl32", _even(10.67, -30.67, 32), 1084, 100.0, mount_height=1.8, sensor="hdl32"),
    # Argoverse 2: two stacked VLP-32C (0.2 deg at 10 Hz)
    "av2": _av2(),
    # VLP-16 at 10 Hz: 0.2 deg
    "vlp16": LidarModel("vlp16", _even(15.0, -15.0, 16), 1800, 100.0, sensor="vlp16"),
    # Ouster OS1 (Gen 2) in 2048 x 10 mode, beams evenly over +-22.5 deg
    "os1-64": LidarModel("os1-64", _even(22.5, -22.5, 64), 2048, 120.0, min_range=0.5, range_noise=0.015,
                         sensor="os1-64"),
    "os1-128": LidarModel("os1-128", _even(22.5, -22.5, 128), 2048, 120.0, min_range=0.5, range_noise=0.015,
                          sensor="os1-128"),
}


def get_lidar_model(name: str | LidarModel) -> LidarModel:
    """A sensor model by preset name (those of :func:`lidarreg.list_sensors`), or as is."""
    if isinstance(name, LidarModel):
        return name
    if not isinstance(name, str):
        raise TypeError(f"sensor must be a preset name or a LidarModel, got {type(name).__name__}")
    key = name.strip().lower()
    if key not in LIDAR_MODELS:
        raise ValueError(f"unknown sensor {name!r}; presets: {', '.join(sorted(LIDAR_MODELS))}")
    return LIDAR_MODELS[key]


def beam_elevations(xyz: np.ndarray, lasers: int = 64) -> np.ndarray:
    """Median elevation (degrees) of every ring of a scan stored in scan order.

    This is how :data:`HDL64_ELEVATIONS` was measured (on the KITTI scans).
    """
    import torch

    from ...layers.projection import recover_rings

    x = np.asarray(xyz, dtype=np.float64)[:, :3]
    ring = recover_rings(torch.from_numpy(x), max_rings=lasers).numpy()
    el = np.degrees(np.arctan2(x[:, 2], np.hypot(x[:, 0], x[:, 1])))
    return np.array([np.median(el[ring == k]) for k in range(int(ring.max()) + 1)])


# --------------------------------------------------------------------------- scans
@dataclass
class SimulatedScan:
    """One simulated sweep.

    Attributes:
        points: (N, 4) float32 x, y, z (sensor frame: x forward, y left, z up) and
            intensity in [0, 1], laser by laser in scan order.
        ring: (N,) int16 laser of every point (0 = the highest beam).
        labels: (N,) uint8 semantic label (:data:`lidarreg.data.sim.LABELS`).
        pose: (4, 4) float64 world-from-sensor pose at the time of the scan.
        time: seconds.
    """

    points: np.ndarray
    ring: np.ndarray
    labels: np.ndarray
    pose: np.ndarray
    time: float = 0.0

    @property
    def dynamic(self) -> np.ndarray:
        """(N,) bool: the point lies on a moving car or pedestrian."""
        return np.isin(self.labels, DYNAMIC_LABELS)

    def __len__(self) -> int:
        return len(self.points)


# --------------------------------------------------------------------------- rays
@dataclass
class _Rays:
    d: np.ndarray  # (n, 3) float32 directions, sensor frame, scan order
    el: np.ndarray  # (H,) float64 radians, descending
    off_min: float
    off_max: float
    ego: np.ndarray  # (n,) bool rays that hit the ego vehicle
    ring: np.ndarray  # (n,) int16


@lru_cache(maxsize=16)
def _rays(model: LidarModel) -> _Rays:
    H, Wc = model.shape
    el = np.radians(np.asarray(model.elevations, dtype=np.float64))
    off = np.asarray(model.azimuth_offsets or [0.0] * H, dtype=np.float64)
    az = 2 * math.pi * (np.arange(Wc)[None, :] + 0.5 + off[:, None]) / Wc
    ce = np.cos(el)[:, None]
    d = np.stack([ce * np.cos(az), ce * np.sin(az), np.broadcast_to(np.sin(el)[:, None], az.shape)], -1)
    d = d.reshape(-1, 3)
    ego = np.zeros(len(d), dtype=bool)
    for x0, x1, y0, y1, z0, z1 in model.ego_boxes:
        lo = np.array([x0, y0, z0 - model.mount_height])
        hi = np.array([x1, y1, z1 - model.mount_height])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
            t1, t2 = lo * inv, hi * inv
            tn = np.minimum(t1, t2).max(1)
            tf = np.maximum(t1, t2).min(1)
        ego |= (tn <= tf) & (tf > 0)
    ring = np.repeat(np.arange(H, dtype=np.int16), Wc)
    return _Rays(d.astype(np.float32), el, float(off.min()), float(off.max()), ego, ring)


# --------------------------------------------------------------------------- culling
def _corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(n, 8, 3) corners of boxes lo/hi (n, 3)."""
    sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
    return np.where(sel[None], hi[:, None, :], lo[:, None, :])


def _cull(lo: np.ndarray, hi: np.ndarray, R: np.ndarray, tilt: float, rays: _Rays, Wc: int, max_range: float):
    """Ray-grid rectangle (r0, nr, c0, nc) of every primitive with bounds lo/hi (relative to the sensor).

    Rows: elevation bounds of the world-axis box, widened by the sensor tilt. Columns:
    azimuths of the corners in the sensor frame (exact for a box that does not straddle
    the sensor's vertical axis; such boxes get every column).
    """
    n = len(lo)
    dx = np.maximum(np.maximum(lo[:, 0], -hi[:, 0]), 0.0)
    dy = np.maximum(np.maximum(lo[:, 1], -hi[:, 1]), 0.0)
    rho_min = np.hypot(dx, dy)
    rho_max = np.hypot(np.maximum(np.abs(lo[:, 0]), np.abs(hi[:, 0])), np.maximum(np.abs(lo[:, 1]), np.abs(hi[:, 1])))
    dz = np.maximum(np.maximum(lo[:, 2], -hi[:, 2]), 0.0)
    near = np.hypot(rho_min, dz)
    el_hi = np.arctan2(hi[:, 2], np.where(hi[:, 2] > 0, rho_min, rho_max)) + tilt + 1e-4
    el_lo = np.arctan2(lo[:, 2], np.where(lo[:, 2] < 0, rho_min, rho_max)) - tilt - 1e-4
    neg = -rays.el
    r0 = np.searchsorted(neg, -el_hi, "left")
    r1 = np.searchsorted(neg, -el_lo, "right")
    nr = r1 - r0
    # azimuth from the corners, in the sensor frame
    cs = _corners(lo, hi) @ R  # (n, 8, 3): R^T c for every corner
    az = np.arctan2(cs[..., 1], cs[..., 0])
    mid = cs.mean(1)
    azc = np.arctan2(mid[:, 1], mid[:, 0])
    delta = np.remainder(az - azc[:, None] + math.pi, 2 * math.pi) - math.pi
    a_lo = azc + delta.min(1)
    a_hi = azc + delta.max(1)
    k = Wc / (2 * math.pi)
    c0 = np.ceil(a_lo * k - 0.5 - rays.off_max - 1e-3).astype(np.int64)
    c1 = np.floor(a_hi * k - 0.5 - rays.off_min + 1e-3).astype(np.int64)
    nc = np.clip(c1 - c0 + 1, 0, Wc)
    margin = np.maximum(np.abs(lo[:, 2]), np.abs(hi[:, 2])) * math.sin(tilt) * 1.5 + 0.2
    full = rho_min <= margin
    c0 = np.where(full, 0, np.remainder(c0, Wc))
    nc = np.where(full, Wc, nc)
    nr = np.where(near > max_range, 0, nr)
    return r0.astype(np.int64), np.maximum(nr, 0).astype(np.int64), c0, nc.astype(np.int64)


def _pairs(r0, nr, c0, nc, Wc):
    """(ray, primitive) pairs of the rectangles; pairs are grouped by primitive."""
    cnt = nr * nc
    obj = np.flatnonzero(cnt > 0)
    if len(obj) == 0:
        z = np.zeros(0, dtype=np.int64)
        return z, z, obj, cnt[obj]
    r0, nr, c0, nc = r0[obj], nr[obj], c0[obj], nc[obj]
    nseg = int(nr.sum())
    seg_first = np.cumsum(nr) - nr
    seg_row = np.repeat(r0 - seg_first, nr) + np.arange(nseg)
    seg_len = np.repeat(nc, nr)
    seg_c0 = np.repeat(c0, nr)
    total = int(seg_len.sum())
    start = np.cumsum(seg_len) - seg_len
    col = np.arange(total, dtype=np.int64) - np.repeat(start - seg_c0, seg_len)
    col -= Wc * (col >= Wc)
    ray = np.repeat(seg_row * Wc, seg_len) + col
    return ray, np.repeat(np.arange(len(obj)), cnt[obj]), obj, cnt[obj]


# --------------------------------------------------------------------------- intersections
class _Hits:
    """Hits of one primitive kind: ray index, distance, primitive index."""

    def __init__(self, ray, t, idx) -> None:
        self.ray, self.t, self.idx = ray, t, idx


def _slab(ix, iy, iz, lo, hi, cnt):
    """Entry/exit distances of rays (inverse directions per pair) through boxes (per primitive)."""
    rep = lambda a: np.repeat(a.astype(np.float32), cnt)  # noqa: E731
    t1 = rep(lo[:, 0]) * ix
    t2 = rep(hi[:, 0]) * ix
    tn = np.minimum(t1, t2)
    tf = np.maximum(t1, t2)
    for a, inv in ((1, iy), (2, iz)):
        t1 = rep(lo[:, a]) * inv
        t2 = rep(hi[:, a]) * inv
        np.maximum(tn, np.minimum(t1, t2), out=tn)
        np.minimum(tf, np.maximum(t1, t2), out=tf)
    return tn, tf


def _lumps(u: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Smooth noise in [-1, 1] over the unit sphere (u: (n, 3)), phase (n, 3)."""
    out = np.zeros(len(u), dtype=u.dtype)
    for k, (e, f) in enumerate(_LUMP_AXES):
        out += np.sin(f * (u @ e) + phase[:, k])
    return out / 3.0


_LUMP_AXES = [
    (np.array([0.8, 0.6, 0.0], dtype=np.float32), np.float32(4.0)),
    (np.array([-0.36, 0.48, 0.8], dtype=np.float32), np.float32(5.0)),
    (np.array([0.0, -0.6, 0.8], dtype=np.float32), np.float32(3.0)),
]


class _Caster:
    """Casts the rays of one scan (sensor pose fixed) against primitives."""

    def __init__(self, model: LidarModel, pose: np.ndarray) -> None:
        self.model = model
        self.rays = _rays(model)
        self.Wc = model.columns
        self.p = pose[:3, 3].astype(np.float64)
        self.R = pose[:3, :3].astype(np.float64)
        self.tilt = float(math.acos(max(-1.0, min(1.0, self.R[2, 2]))))
        d = self.rays.d @ self.R.T.astype(np.float32)  # world-frame directions
        d[np.abs(d) < 1e-7] = 1e-7
        self.d = d
        self.dx, self.dy, self.dz = (np.ascontiguousarray(d[:, k]) for k in range(3))
        self.inv = [np.ascontiguousarray(1.0 / d[:, k]) for k in range(3)]
        self.dxy2 = self.dx * self.dx + self.dy * self.dy
        self.tmax = np.float32(model.max_range)

    def cull(self, lo, hi):
        return _cull(lo, hi, self.R, self.tilt, self.rays, self.Wc, self.model.max_range + 1.0)

    # every kind returns _Hits with the pair filter applied
    def boxes(self, b) -> _Hits:
        lo = b["lo"] - self.p
        hi = b["hi"] - self.p
        ray, pobj, obj, cnt = _pairs(*self.cull(lo, hi), self.Wc)
        if len(ray) == 0:
            return _Hits(ray, np.zeros(0, np.float32), ray)
        tn, tf = _slab(self.inv[0][ray], self.inv[1][ray], self.inv[2][ray], lo[obj], hi[obj], cnt)
        hit = (tn <= tf) & (tn > 0) & (tn < self.tmax)
        k = np.flatnonzero(hit)
        return _Hits(ray[k], tn[k], obj[pobj[k]])

    def sboxes(self, s) -> _Hits:
        p = self.p
        lo_xy = s["lo"] - p[:2]
        hi_xy = s["hi"] - p[:2]
        a, b = s["a"], s["b"]
        ct = s["c_top"] + a * p[0] + b * p[1] - p[2]
        cb = s["c_bot"] + a * p[0] + b * p[1] - p[2]
        # z extent of the sheared box over its footprint, for culling
        zs = np.stack([ct + a * lo_xy[:, 0] + b * lo_xy[:, 1], ct + a * hi_xy[:, 0] + b * hi_xy[:, 1],
                       ct + a * lo_xy[:, 0] + b * hi_xy[:, 1], ct + a * hi_xy[:, 0] + b * lo_xy[:, 1]], 1)
        zb = zs - (ct - cb)[:, None]
        lo = np.concatenate([lo_xy, zb.min(1, keepdims=True)], 1)
        hi = np.concatenate([hi_xy, zs.max(1, keepdims=True)], 1)
        ray, pobj, obj, cnt = _pairs(*self.cull(lo, hi), self.Wc)
        if len(ray) == 0:
            return _Hits(ray, np.zeros(0, np.float32), ray)
        rep = lambda v: np.repeat(v[obj].astype(np.float32), cnt)  # noqa: E731
        dzs = self.dz[ray] - rep(a) * self.dx[ray] - rep(b) * self.dy[ray]
        dzs[np.abs(dzs) < 1e-7] = 1e-7
        izs = 1.0 / dzs
        lo3 = np.concatenate([lo_xy, cb[:, None]], 1)
        hi3 = np.concatenate([hi_xy, ct[:, None]], 1)
        tn, tf = _slab(self.inv[0][ray], self.inv[1][ray], izs, lo3[obj], hi3[obj], cnt)
        hit = (tn <= tf) & (tn > 0) & (tn < self.tmax)
        k = np.flatnonzero(hit)
        return _Hits(ray[k], tn[k], obj[pobj[k]])

    def cyls(self, c) -> _Hits:
        p = self.p
        cx, cy, r = c["x"] - p[0], c["y"] - p[1], c["r"]
        z0, z1 = c["z0"] - p[2], c["z1"] - p[2]
        lo = np.stack([cx - r, cy - r, z0], 1)
        hi = np.stack([cx + r, cy + r, z1], 1)
        ray, pobj, obj, cnt = _pairs(*self.cull(lo, hi), self.Wc)
        if len(ray) == 0:
            return _Hits(ray, np.zeros(0, np.float32), ray)
        rep = lambda v: np.repeat(v[obj].astype(np.float32), cnt)  # noqa: E731
        dx, dy, a = self.dx[ray], self.dy[ray], self.dxy2[ray]
        ccx, ccy = rep(cx), rep(cy)
        bq = ccx * dx + ccy * dy
        disc = bq * bq - a * rep(cx * cx + cy * cy - r * r)
        ok = disc >= 0
        t = (bq - np.sqrt(np.maximum(disc, 0))) / a
        z = t * self.dz[ray]
        hit = ok & (t > 0) & (t < self.tmax) & (z >= rep(z0)) & (z <= rep(z1))
        k = np.flatnonzero(hit)
        return _Hits(ray[k], t[k].astype(np.float32), obj[pobj[k]])

    def ells(self, e) -> _Hits:
        c = e["c"] - self.p
        rh, rv, eps = e["rh"], e["rv"], e["eps"]
        rmax = 1.0 + eps
        lo = c - np.stack([rh * rmax, rh * rmax, rv * rmax], 1)
        hi = c + np.stack([rh * rmax, rh * rmax, rv * rmax], 1)
        ray, pobj, obj, cnt = _pairs(*self.cull(lo, hi), self.Wc)
        if len(ray) == 0:
            return _Hits(ray, np.zeros(0, np.float32), ray)
        rep = lambda v: np.repeat(v[obj].astype(np.float32), cnt)  # noqa: E731
        kz = rep(rh / rv)
        # in the scaled space the crown is a sphere of radius rh * (1 + eps * lumps(u))
        d = np.stack([self.dx[ray], self.dy[ray], self.dz[ray] * kz], 1)
        cc = np.stack([rep(c[:, 0]), rep(c[:, 1]), rep(c[:, 2]) * kz], 1)
        dd = (d * d).sum(1)
        dc = (d * cc).sum(1)
        c2 = (cc * cc).sum(1)
        R0, E = rep(rh), rep(eps)
        ph = np.repeat(e["phase"][obj].astype(np.float32), cnt, axis=0)

        def root(radius):
            disc = dc * dc - dd * (c2 - radius * radius)
            return (dc - np.sqrt(np.maximum(disc, 0))) / dd, disc >= 0

        t, ok = root(R0 * (1 + E))
        for _ in range(2):
            q = t[:, None] * d - cc
            u = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-9)
            t, ok2 = root(R0 * (1 + E * _lumps(u, ph)))
            ok &= ok2
        hit = ok & (t > 0) & (t < self.model.max_range)
        k = np.flatnonzero(hit)
        return _Hits(ray[k], t[k].astype(np.float32), obj[pobj[k]])

    def ground(self, terrain: W.Terrain, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Newton steps on the height field for the candidate rays; (rays, t).

        Starts on the tangent plane of the ground under the sensor; three steps with the
        slope and the long undulations, two more with the small bumps too; rays whose
        residual stays above 1 cm (grazing rays over a crest) give no ground hit.
        """
        p = self.p
        gx0, gy0 = terrain.gradient(p[0], p[1])
        f0 = np.float32(p[2] - float(terrain.height(p[0], p[1])))
        d = self.d
        slope_dir = d[:, 2] - np.float32(gx0) * d[:, 0] - np.float32(gy0) * d[:, 1]
        cand = np.flatnonzero(candidates & (slope_dir < -1e-3))
        dx, dy, dz = self.dx[cand], self.dy[cand], self.dz[cand]
        t = f0 / -slope_dir[cand]
        f32 = np.float32
        A = np.remainder(terrain.kx * p[0] + terrain.ky * p[1] + terrain.phase, 2 * math.pi).astype(f32)
        kx, ky, amp = terrain.kx.astype(f32), terrain.ky.astype(f32), terrain.amp.astype(f32)
        B = dx[:, None] * kx + dy[:, None] * ky
        sx, sy = terrain.slope
        base = f32(p[2] - sx * p[0] - sy * p[1])
        lin = dz - f32(sx) * dx - f32(sy) * dy
        long = np.flatnonzero(terrain.amp >= 0.05)

        def step(t, terms):
            arg = A[terms] + t[:, None] * B[:, terms]
            f = base + t * lin - np.sin(arg) @ amp[terms]
            fp = lin - (np.cos(arg) * B[:, terms]) @ amp[terms]
            return f, fp

        every = np.arange(len(amp))
        for terms in (long, long, long, every, every):
            f, fp = step(t, terms)
            t = t - f / np.where(fp > -1e-4, f32(-1e-4), fp)
        f, _ = step(t, every)
        ok = (np.abs(f) < 0.01) & (t > 0) & (t < self.tmax)
        return cand[ok], t[ok]


def _cull_facades(b, p) -> np.ndarray:
    """Boxes whose facade faces the sensor (or that have no facade)."""
    code, at = b["cull"], b["cull_at"]
    vis = code < 0
    vis |= (code == 0) & (p[0] > at)
    vis |= (code == 1) & (p[0] < at)
    vis |= (code == 2) & (p[1] > at)
    vis |= (code == 3) & (p[1] < at)
    return np.flatnonzero(vis)


def cast_scan(model: str | LidarModel, world: World, pose: np.ndarray, time: float = 0.0,
              rng: np.random.Generator | None = None, dynamic: bool = True) -> SimulatedScan:
    """Simulate one sweep of ``model`` at ``pose`` (world-from-sensor, 4x4) and ``time``.

    Args:
        model: a preset name or :class:`LidarModel`.
        world: the :class:`World`.
        pose: (4, 4) world-from-sensor transform.
        time: seconds; positions of the moving cars and pedestrians.
        rng: noise generator (range noise, dropout, intensity noise); default: a fixed seed.
        dynamic: include the moving cars and pedestrians.

    Returns:
        A :class:`SimulatedScan`; the sweep is instantaneous (no motion distortion).
    """
    model = get_lidar_model(model)
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"pose must be a finite (4, 4) matrix, got shape {pose.shape}")
    rng = rng if rng is not None else np.random.default_rng(0)
    cast = _Caster(model, pose)
    rays = cast.rays
    n = len(rays.d)
    p = cast.p
    reach = model.max_range + 2.0
    static = world.static_near(p[:2], reach)
    parts = [static]
    if dynamic:
        parts.append(world.dynamic_near(time, p[:2], reach, ego_xy=p[:2]))
    prims = Primitives.concat(parts)
    boxes = prims.boxes.take(_cull_facades(prims.boxes, p))

    # nearest hit per ray; kind 0 = ground, 1..4 = boxes, sboxes, cyls, ells
    tbest = np.full(n, np.inf, dtype=np.float32)
    gray, gt = cast.ground(world.terrain, ~rays.ego)
    tbest[gray] = gt
    tables = [boxes, prims.sboxes, prims.cyls, prims.ells]
    hits = [cast.boxes(boxes), cast.sboxes(prims.sboxes), cast.cyls(prims.cyls), cast.ells(prims.ells)]
    for h in hits:
        np.minimum.at(tbest, h.ray, h.t)
    kind = np.full(n, -1, dtype=np.int8)
    owner = np.full(n, -1, dtype=np.int64)
    kind[gray[tbest[gray] == gt]] = 0
    for k, h in enumerate(hits, start=1):
        win = h.t == tbest[h.ray]
        kind[h.ray[win]] = k
        owner[h.ray[win]] = h.idx[win]
    valid = (kind >= 0) & ~rays.ego & (tbest > model.min_range) & (tbest <= model.max_range)

    idx = np.flatnonzero(valid)
    t = tbest[idx].astype(np.float64)
    refl, label, cos, extra_drop, extra_noise = _shade(world, tables, kind[idx], owner[idx], p,
                                                       cast.d[idx].astype(np.float64), t)

    # noise: always draw for every ray so that the stream does not depend on the scene
    u_drop = rng.random(n)[idx]
    z_range = rng.standard_normal(n)[idx]
    z_int = rng.standard_normal(n)[idx]
    signal = refl * (0.2 + 0.8 * cos)
    r_eff = model.max_range * np.sqrt(signal / model.detect_ref)  # may exceed max_range: bright targets
    with np.errstate(over="ignore"):
        p_far = 1.0 / (1.0 + np.exp(-(t - r_eff) / np.maximum(0.06 * r_eff, 0.1)))
    p_drop = 1.0 - (1.0 - model.dropout) * (1.0 - p_far) * (1.0 - np.clip(extra_drop, 0, 1))
    keep = u_drop >= p_drop
    rng_noise = z_range * np.sqrt(model.range_noise ** 2 + extra_noise ** 2)
    t_meas = t + rng_noise
    intensity = refl * (0.6 + 0.4 * cos) + model.intensity_noise * z_int
    intensity = np.round(np.clip(intensity, 0.0, 1.0) * 100.0) / 100.0
    keep &= (t_meas > model.min_range) & (t_meas <= model.max_range)
    sel = idx[keep]
    xyz = rays.d[sel].astype(np.float64) * t_meas[keep, None]
    points = np.concatenate([xyz, intensity[keep, None]], 1).astype(np.float32)
    return SimulatedScan(points=points, ring=rays.ring[sel].copy(), labels=label[keep], pose=pose.copy(),
                         time=float(time))


def _shade(world: World, tables: list, kk: np.ndarray, ob: np.ndarray, p: np.ndarray, dw: np.ndarray,
           t: np.ndarray):
    """Reflectivity, label, cos(incidence), extra dropout and extra range noise of the hit rays.

    Args:
        kk, ob: kind (0 ground, 1 boxes, 2 sheared boxes, 3 cylinders, 4 ellipsoids) and
            primitive index of every hit; dw: (n, 3) world directions; t: (n,) distances.
    """
    hit = p + t[:, None] * dw
    normal = np.zeros_like(hit)
    refl = np.zeros(len(t))
    label = np.zeros(len(t), dtype=np.uint8)
    extra_drop = np.zeros(len(t))
    extra_noise = np.zeros(len(t))
    m = kk == 0
    if m.any():
        gxx, gyy = world.terrain.gradient(hit[m, 0], hit[m, 1])
        normal[m] = np.stack([-gxx, -gyy, np.ones_like(gxx)], 1)
        refl[m] = _ground_reflectivity(world, hit[m], p)
        label[m] = W.GROUND
    for k, table in ((1, tables[0]), (2, tables[1])):
        m = kk == k
        if not m.any():
            continue
        o = ob[m]
        dd = dw[m]
        if k == 1:
            lo, hi = table["lo"][o] - p, table["hi"][o] - p
            dzs = dd[:, 2]
        else:
            ta, tb = table["a"][o], table["b"][o]
            off = ta * p[0] + tb * p[1] - p[2]
            lo = np.concatenate([table["lo"][o] - p[:2], (table["c_bot"][o] + off)[:, None]], 1)
            hi = np.concatenate([table["hi"][o] - p[:2], (table["c_top"][o] + off)[:, None]], 1)
            dzs = dd[:, 2] - ta * dd[:, 0] - tb * dd[:, 1]
        ds = np.stack([dd[:, 0], dd[:, 1], np.where(np.abs(dzs) < 1e-9, 1e-9, dzs)], 1)
        # entry face: the axis whose slab entry is last
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = np.minimum(lo / ds, hi / ds)
        axis = np.argmax(tn, 1)
        rows = np.arange(len(o))
        nrm = np.zeros_like(dd)
        nrm[rows, axis] = -np.sign(ds[rows, axis])
        if k == 2:
            zf = axis == 2
            nrm[zf] = np.stack([-ta[zf], -tb[zf], np.ones(int(zf.sum()))], 1) * -np.sign(ds[zf, 2:3])
        normal[m] = nrm
        r = table["refl"][o].astype(np.float64)
        lab = table["label"][o]
        if k == 1:
            extra_drop[m] = table["glass"][o]
            glass, open_ = _windows(table, o, hit[m], axis)
            r = np.where(glass, 0.06, r)
            extra_drop[m] = np.where(open_, 1.0, extra_drop[m] + 0.1 * glass)
        refl[m] = r
        label[m] = lab
    m = kk == 3
    if m.any():
        c = tables[2]
        o = ob[m]
        normal[m] = np.stack([hit[m, 0] - c["x"][o], hit[m, 1] - c["y"][o], np.zeros(int(m.sum()))], 1)
        refl[m] = c["refl"][o]
        label[m] = c["label"][o]
    m = kk == 4
    if m.any():
        e = tables[3]
        o = ob[m]
        q = hit[m] - e["c"][o]
        normal[m] = q / np.stack([e["rh"][o] ** 2, e["rh"][o] ** 2, e["rv"][o] ** 2], 1)
        refl[m] = e["refl"][o]
        label[m] = e["label"][o]
        crown = label[m] == W.VEGETATION
        extra_drop[m] = np.where(crown, 0.15, 0.0)  # foliage: porous and noisy
        extra_noise[m] = np.where(crown, 0.05, 0.0)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    cos = np.clip(np.abs((normal * dw).sum(1)), 0.0, 1.0)

    return refl, label, cos, extra_drop, extra_noise


def _windows(boxes, o, hit, axis) -> tuple[np.ndarray, np.ndarray]:
    """Hits on the window panes of a building's window grid (vertical walls only).

    Returns (glass, open): a pane is dark glass, or (one in three, chosen per window) gives
    no return at all (open, or a clean pane seen at a glancing angle), so that windows
    show as dark rectangles and rectangular holes.
    """
    bay = boxes["bay"][o].astype(np.float64)
    ok = (bay > 0) & (axis != 2)
    if not ok.any():
        return ok, ok
    safe = np.where(bay > 0, bay, 1.0)
    u = np.where(axis == 0, hit[:, 1] - boxes["gy"][o], hit[:, 0] - boxes["gx"][o]) / safe
    fu = np.remainder(u, 1.0)
    half = boxes["frame"][o] / (2 * safe) + 0.06
    floor = boxes["floor"][o].astype(np.float64)
    zrel = (hit[:, 2] - boxes["z0"][o]) / floor
    fz = np.remainder(zrel, 1.0)
    glass = ok & (fu > half) & (fu < 1 - half) & (fz > 0.3) & (fz < 0.85) & (zrel > 0.1)
    # one random state per window: cell (column, floor) of the wall of the building
    cell = np.floor(u) * 12.9898 + np.floor(zrel) * 78.233 + (boxes["gx"][o] + boxes["gy"][o]) * 0.173 + axis * 3.7
    state = np.remainder(np.sin(cell) * 43758.5453, 1.0)
    return glass, glass & (state < 0.33)


def _ground_reflectivity(world: World, hit: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Asphalt with lane markings on the roads, brighter soil / grass elsewhere."""
    x, y = hit[:, 0], hit[:, 1]
    # texture: a little smooth variation so that the ground is not uniform
    tex = 0.03 * np.sin(0.9 * x + 0.4) * np.sin(0.7 * y + 1.3) + 0.02 * np.sin(2.3 * x - 1.7 * y)
    refl = np.full(len(x), 0.5) + tex
    road = np.zeros(len(x), dtype=bool)
    marks = np.zeros(len(x), dtype=bool)
    info = []
    for axis in (0, 1):
        c = p[axis]
        lines = world.lines_near(axis, c - world.config.block_pitch * 2.5, c + world.config.block_pitch * 2.5)
        coord = x if axis == 0 else y
        along = y if axis == 0 else x
        best = np.full(len(x), np.inf)
        sel = np.zeros(len(x), dtype=np.int64)
        for li, ln in enumerate(lines):
            dist = np.abs(coord - ln.pos)
            closer = dist < best
            best = np.where(closer, dist, best)
            sel = np.where(closer, li, sel)
        info.append((lines, best, sel, along))
    for axis in (0, 1):
        lines, dist, sel, along = info[axis]
        if not lines:
            continue
        half = np.array([ln.half_road for ln in lines])[sel]
        lw = np.array([ln.lane_width for ln in lines])[sel]
        lanes = np.array([ln.lanes for ln in lines])[sel]
        on = dist < half
        road |= on
        olines, odist, osel, _ = info[1 - axis]
        crossing = odist < np.array([ln.edge for ln in olines])[osel] if olines else np.zeros(len(x), bool)
        dashed = np.remainder(along, 9.0) < 3.0
        centre = (dist < 0.07) & dashed
        divider = (lanes == 2) & (np.abs(dist - lw) < 0.07) & dashed
        edge = np.abs(dist - lanes * lw) < 0.08
        marks |= on & ~crossing & (centre | divider | edge)
    refl = np.where(road, 0.42 + tex, refl)
    return np.where(marks, 0.85, refl)

