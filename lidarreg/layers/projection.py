"""Cylindrical projection of LiDAR scans into range images (RegFormer++ Sec. 3.2, Eq. 1-2).

Each point goes to the pixel of its azimuth (column) and of its elevation or
laser (row); each pixel keeps the *nearest* of the points that land in it, ties
going to the lower point index, and holds that point's raw x, y, z.

Mapping (documented so that other tools can reproduce it):

* column: ``u = floor(0.5 * (1 - atan2(y, x) / pi) * W) mod W``, so azimuth +pi
  (behind) is column 0, straight ahead (+x) is column W/2, and azimuth decreases
  (clockwise seen from above) as the column grows.
* row, ``rows="elevation"``: ``v = floor((fov_up - e) / (fov_up - fov_down) * H)``
  with the elevation ``e = atan2(z, sqrt(x^2 + y^2))``. This is the paper's
  ``arcsin(z / r)`` of Eq. 2 -- the "spherical" mapping of the reference code --
  written with ``atan2`` because it is exact near the poles; on a cylinder of
  elevation angles both are the same mapping. Points outside the field of view are
  dropped (not clamped into the border rows).
* row, ``rows="ring"``: one row per laser. The laser comes from a ring channel
  (nuScenes ``ring``, Argoverse ``laser_number``) or, for scans stored in scan order
  such as KITTI ``.bin`` files, is recovered from that order by
  :func:`recover_rings`. Lasers are sorted by their median elevation in the scan,
  the highest on row 0. Real beams are not evenly spaced in elevation, so even
  elevation bins put two beams into one row; one row per laser keeps far more
  points (82% instead of 71% on KITTI at 64 x 1792, see docs/projection.md).

Dropped points are counted, never lost silently: see :class:`ProjectionStats`.
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np
import torch
from torch import nn

from lidarreg_ops import group_median, range_columns, range_scatter, scan_rings, zero_rows

from ..sensors import ROW_MODES, Sensor, get_sensor
from .range_image import ProjectionStats, RangeImage

__all__ = ["RangeProjection", "RingRecoveryError", "recover_rings", "reproject"]

# reason codes of _locate
_OK, _NONFINITE, _ORIGIN, _RANGE, _FOV = 0, 1, 2, 3, 4

# scan-order test: in a scan stored laser by laser, consecutive points are a
# fraction of a degree apart in azimuth
_MAX_JUMP = math.radians(5.0)
_MAX_JUMP_FRACTION = 0.05


class RingRecoveryError(ValueError):
    """The laser of each point could not be recovered from the order of the points."""


def _scan_angles(xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Float64 geometry of (N, 3) points, computed once per cloud: ``x`` (3, N), the coordinates
    as contiguous rows (non-finite points zeroed; the element-wise kernels run vectorised on
    contiguous rows, not on the strided columns of an (N, 3) tensor), ``finite`` (N,) bool,
    azimuth ``atan2(y, x)`` and elevation ``atan2(z, hypot(x, y))`` in radians."""
    x = torch.empty(3, xyz.shape[0], dtype=torch.float64, device=xyz.device).copy_(xyz.t())
    finite = torch.isfinite(x[0]) & torch.isfinite(x[1]) & torch.isfinite(x[2])
    if not bool(finite.all()):
        x = torch.where(finite, x, 0.0)
    az = torch.atan2(x[1], x[0])
    elev = torch.atan2(x[2], torch.hypot(x[0], x[1]))
    return x, finite, az, elev


def _laser_major_rings(az: torch.Tensor, elev: torch.Tensor, max_rings: int | None) -> tuple[torch.Tensor | None, str]:
    """Rings of points stored laser by laser (KITTI), or None and why not.

    ``az``, ``elev``: (n,) azimuth and elevation (radians) of the usable points in scan order
    (:func:`lidarreg_ops.scan_rings` unwraps the azimuth into a phase and moves every boundary
    to the largest elevation jump within 4 points of it).
    """
    ring, stats = scan_rings(az, elev, max_jump=_MAX_JUMP, reach=4)
    jumps, count = (int(v) for v in stats.tolist())
    jumps = jumps / max(az.numel() - 1, 1)
    if jumps > _MAX_JUMP_FRACTION:
        return None, f"{100 * jumps:.1f}% of consecutive points are more than 5 degrees apart in azimuth"
    if max_rings is not None and not (max_rings / 2 <= count <= max_rings):
        return None, f"the azimuth makes {count} turns but the sensor has {max_rings} lasers"
    return ring, ""


def _firing_major_rings(az: torch.Tensor, usable: torch.Tensor, lasers: int) -> tuple[torch.Tensor | None, str]:
    """Rings of an organised cloud stored firing by firing (point i from laser i mod L)."""
    n = az.shape[0]
    if n % lasers:
        return None, f"{n} points are not a whole number of {lasers}-laser firings"
    az = az.reshape(-1, lasers)
    ok = usable.reshape(-1, lasers)
    ref = az[:, :1]
    spread = (torch.remainder(az - ref + math.pi, 2 * math.pi) - math.pi).abs()
    within = spread[ok & ok[:, :1]]
    if within.numel() == 0 or float(within.median()) > math.radians(1.0):
        return None, "the points of a firing do not share an azimuth"
    return torch.arange(n, device=az.device) % lasers, ""


def recover_rings(xyz: torch.Tensor, max_rings: int | None = None) -> torch.Tensor:
    """Recover the laser (ring) of every point of a scan stored in scan order.

    Two storage orders are recognised:

    * laser by laser (KITTI ``.bin``): the scan sweeps 360 degrees of azimuth once
      per laser. The azimuth steps between consecutive points are unwrapped into a
      phase that grows by 2 pi per laser, measured from the first point, and the
      laser is ``floor(phase / 2 pi)``. Unlike splitting at every jump of the
      azimuth, this is not fooled by points that jitter back and forth across the
      +-pi seam (a naive split finds 73 lasers instead of 64 in KITTI frame
      000000), by a scan whose lasers start at another azimuth (rotated scans), or
      by dropped points.
    * firing by firing (organised clouds that keep empty returns, such as many
      PCD exports of Velodyne drivers): point ``i`` comes from laser ``i mod L``
      where ``L = max_rings``; recognised when the L points of every firing share
      an azimuth.

    Args:
        xyz: (N, 3) points in their stored order.
        max_rings: the number of lasers of the sensor (the image height in ring
            mode). Needed for firing-by-firing clouds; a laser-by-laser recovery with
            more rings, or fewer than half as many, is rejected.

    Returns:
        (N,) int64 ring per point, counting from 0 in scan order; -1 for points
        that are non-finite or at the origin (they have no azimuth).

    Raises:
        RingRecoveryError: the points are in neither order (shuffled, sorted,
            subsampled organised clouds, ...): pass the ring index explicitly or use
            ``rows="elevation"``.
    """
    if xyz.dim() != 2 or xyz.shape[-1] < 3:
        raise ValueError(f"xyz must have shape (N, 3), got {tuple(xyz.shape)}")
    return _rings_from_order(_scan_angles(xyz[:, :3]), max_rings)


def _rings_from_order(geometry: tuple, max_rings: int | None) -> torch.Tensor:
    """:func:`recover_rings` on the :func:`_scan_angles` of a cloud."""
    x, finite, az, elev = geometry
    usable = finite & ((x[0] != 0) | (x[1] != 0))
    if bool(usable.all()):  # every point usable (a real scan, as a rule): nothing to select
        sel, az_u, elev_u = None, az, elev
    else:
        sel = usable.nonzero().squeeze(1)  # (one search for the selections below)
        az_u, elev_u = az.index_select(0, sel), elev.index_select(0, sel)
    if az_u.numel() < 2:
        return torch.where(usable, 0, -1)
    r, why_laser = _laser_major_rings(az_u, elev_u, max_rings)
    if r is not None:
        if sel is None:
            return r
        ring = torch.full((x.shape[1],), -1, dtype=torch.long, device=x.device)
        ring[sel] = r
        return ring
    why_firing = "the number of lasers (max_rings) is not known"
    if max_rings is not None:
        r, why_firing = _firing_major_rings(az, usable, max_rings)
        if r is not None:
            return torch.where(usable, r, -1)
    raise RingRecoveryError(
        f"the laser of each point cannot be recovered from the point order: not laser by laser "
        f"({why_laser}), not firing by firing ({why_firing}). Pass the ring index explicitly "
        "(ring=..., ring_channel=...) or use rows='elevation'"
    )


def reproject(points: torch.Tensor, row_elevation: torch.Tensor, width: int) -> torch.Tensor:
    """Pixels of arbitrary points in an image whose rows have known elevations.

    This is the sensor model of the pose refiner: warped source points are looked up in
    the target image of a pyramid level (RegFormer++ Sec. 3.7). The column follows the
    azimuth formula of :class:`RangeProjection` with ``width`` columns; the row is the one
    whose elevation is nearest the point's, which equals the elevation bin for
    ``rows="elevation"`` and follows the real, uneven beams for ``rows="ring"``. Points
    beyond the field of view get the border row (the window lookups then find the
    nearest pixels the image has). For a level made by sampling every ``s``-th row of a
    range image, pass ``RangeImage.row_elevation[:, ::s]``.

    Args:
        points: (B, N, 3) points.
        row_elevation: (B, h) elevation of each row in degrees; NaN for rows without a
            laser (they are never chosen; if all are NaN every point gets -1).
        width: number of columns of the image.

    Returns:
        (B, N, 2) int64 (row, col); (-1, -1) for non-finite points and points on the z axis.
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, N, 3), got {tuple(points.shape)}")
    if row_elevation.dim() != 2 or row_elevation.shape[0] != points.shape[0]:
        raise ValueError(
            f"row_elevation must have shape (B, h) with B={points.shape[0]}, got {tuple(row_elevation.shape)}"
        )
    x = points.detach().double()
    ok = torch.isfinite(x).all(-1) & (x[..., :2] != 0).any(-1)
    x = torch.where(ok[..., None], x, 0.0)
    elev = torch.rad2deg(torch.atan2(x[..., 2], torch.hypot(x[..., 0], x[..., 1])))
    re = row_elevation.double()
    gap = (elev[..., None] - re[:, None, :]).abs()
    gap = torch.where(torch.isnan(gap), torch.inf, gap)
    row = gap.argmin(-1)
    ok = ok & torch.isfinite(re).any(-1, keepdim=True)
    az = torch.atan2(x[..., 1], x[..., 0])
    col = torch.remainder(torch.floor(0.5 * (1.0 - az / math.pi) * width).long(), width)
    out = torch.stack([row, col], -1)
    return torch.where(ok[..., None], out, -1)


def _as_tensor(name: str, pts) -> torch.Tensor:
    if isinstance(pts, np.ndarray):
        pts = torch.from_numpy(np.ascontiguousarray(pts))
    if not isinstance(pts, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array of shape (N, 3+), got {type(pts).__name__}")
    if pts.dim() != 2 or pts.shape[1] < 3:
        raise ValueError(f"{name} must have shape (N, 3+) (x, y, z first), got {tuple(pts.shape)}")
    if pts.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name} must be float32 or float64, got {str(pts.dtype).replace('torch.', '')}")
    return pts


def _rank_rings(ring: torch.Tensor, elev: torch.Tensor, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows for ring ids: lasers sorted by median elevation, highest first.

    Args:
        ring: (n,) int64 ring ids >= 0 of the valid points.
        elev: (n,) float64 elevations (degrees).

    Returns:
        rows (n,) int64 and the (height,) median elevation of each row (NaN if unused).
    """
    row_elev = torch.full((height,), math.nan, dtype=torch.float64, device=ring.device)
    if ring.numel() == 0:
        return ring.clone(), row_elev
    median, count = group_median(elev, ring)  # (the lower median of each ring id, by selection)
    ids = torch.nonzero(count).flatten()
    if ids.numel() > height:
        raise RingRecoveryError(f"the scan has {ids.numel()} distinct rings but the image has only {height} rows")
    med = median.index_select(0, ids)
    rank = torch.empty_like(ids)
    rank[torch.argsort(-med, stable=True)] = torch.arange(ids.numel(), device=ring.device)
    row_elev[rank] = med
    row_of_id = torch.empty_like(count)
    row_of_id[ids] = rank
    return row_of_id.index_select(0, ring), row_elev


class RangeProjection(nn.Module):
    """Project point clouds into range images (RegFormer++ Sec. 3.2, Eq. 1-2).

    Args:
        sensor: a preset name (``"hdl64"``, ``"hdl32"``, ``"av2"``, ``"vlp16"``,
            ``"os1-64"``, ``"os1-128"``) or a :class:`lidarreg.Sensor`.
        rows: ``"elevation"``, ``"ring"``, or None for the sensor's preference
            (``Sensor.rows``). Explicit ``"ring"`` raises :class:`RingRecoveryError`
            when no ring is given and the scan order cannot be used; with None the
            projection then falls back to elevation rows with a warning, and says so
            in ``RangeImage.row_mode``.
        ring_channel: column of the input points that holds the laser index
            (e.g. 4 for nuScenes ``(x, y, z, intensity, ring)``), or None.
        backend: backend of the scatter op (see :func:`lidarreg_ops.range_scatter`).

    Input points are (N, 3+) float32/float64 tensors or numpy arrays, x, y, z first;
    the extra columns become ``RangeImage.features``. Non-finite points, points at
    the origin (or within ``min_range``), beyond ``max_range`` or outside the
    vertical field of view are dropped and counted in ``RangeImage.stats``.
    """

    def __init__(
        self,
        sensor: str | Sensor = "hdl64",
        rows: str | None = None,
        ring_channel: int | None = None,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        self.sensor = get_sensor(sensor)
        if rows is not None and rows not in ROW_MODES:
            raise ValueError(f"rows must be None or one of {ROW_MODES}, got {rows!r}")
        if ring_channel is not None and (not isinstance(ring_channel, int) or ring_channel < 3):
            raise ValueError(f"ring_channel must be a column index >= 3 (after x, y, z), got {ring_channel!r}")
        self.rows = rows
        self.ring_channel = ring_channel
        self.backend = backend

    def extra_repr(self) -> str:
        s = self.sensor
        return f"sensor={s.name!r} ({s.height}x{s.width}, {s.fov_up:+.2f}/{s.fov_down:+.2f} deg), rows={self.rows or s.rows!r}"

    # ------------------------------------------------------------------ geometry
    def _angles(self, geometry: tuple):
        """Squared range (float32, the scatter key), azimuth column, elevation (degrees) and
        reason codes of the :func:`_scan_angles` of one cloud (:func:`lidarreg_ops.range_columns`,
        whose codes are those of ``_OK`` .. ``_RANGE``)."""
        s = self.sensor
        x, finite, az, elev = geometry
        key, col, code, elev_deg = range_columns(x, finite, az, elev, width=s.width, min_range=float(s.min_range),
                                                 max_range=float(s.max_range))
        return key, col, elev_deg, code

    def _ring_ids(self, pts: torch.Tensor, geometry: tuple, ring, strict: bool) -> torch.Tensor | None:
        """Ring ids (N,) for one cloud, or None when they cannot be had (non-strict)."""
        if ring is None and self.ring_channel is not None:
            if pts.shape[1] <= self.ring_channel:
                raise ValueError(
                    f"ring_channel={self.ring_channel} but the points have only {pts.shape[1]} columns"
                )
            ring = pts[:, self.ring_channel]
        if ring is not None:
            ring = torch.as_tensor(ring, device=pts.device)
            if ring.shape != (pts.shape[0],):
                raise ValueError(f"ring must have shape ({pts.shape[0]},) to match the points, got {tuple(ring.shape)}")
            if ring.is_floating_point():
                ok = torch.isfinite(ring)
                if bool((ok & (ring != torch.round(ring))).any()):
                    raise ValueError("ring values must be integers")
                ring = torch.where(ok, ring, -1).long()
            ring = ring.long()
            if bool((ring < -1).any()):
                raise ValueError("ring values must be >= 0 (or -1 for unknown)")
            return ring
        try:
            return _rings_from_order(geometry, max_rings=self.sensor.height)
        except RingRecoveryError:
            if strict:
                raise
            return None

    def _locate(self, pts: torch.Tensor, geometry: tuple, mode: str, ring: torch.Tensor | None):
        """Pixel (row, col), scatter key and reason code of every point of one cloud."""
        s = self.sensor
        key, col, elev, code = self._angles(geometry)
        if mode == "elevation":
            row = torch.floor((s.fov_up - elev) / s.fov * s.height).long()
            code[(code == _OK) & ((row < 0) | (row >= s.height))] = _FOV
            centres = s.fov_up - (torch.arange(s.height, dtype=torch.float64, device=pts.device) + 0.5) * s.fov / s.height
            row_elev = centres
        else:
            code = torch.where((code == _OK) & (ring < 0), _FOV, code).to(torch.int8)
            has_pixel = code == _OK
            if bool(has_pixel.all()):  # every point has a pixel: nothing to select
                row, row_elev = _rank_rings(ring, elev, s.height)
            else:
                ok = has_pixel.nonzero().squeeze(1)
                row = torch.full_like(col, -1)
                row[ok], row_elev = _rank_rings(ring.index_select(0, ok), elev.index_select(0, ok), s.height)
        return row, col, key, code, row_elev

    def _mode_and_rings(self, clouds: list[torch.Tensor], geometries: list, rings: list) -> tuple[str, list]:
        mode = self.rows or self.sensor.rows
        if mode == "elevation":
            return mode, [None] * len(clouds)
        strict = self.rows == "ring"
        ids = [self._ring_ids(p, g, r, strict) for p, g, r in zip(clouds, geometries, rings)]
        if any(i is None for i in ids):
            warnings.warn(
                f"RangeProjection({self.sensor.name}): the points carry no ring index and are not in scan "
                "order, so rows fall back to even elevation bins (RangeImage.row_mode == 'elevation'). "
                "Pass ring=..., ring_channel=..., or rows='elevation' to silence this.",
                stacklevel=3,
            )
            return "elevation", [None] * len(clouds)
        return "ring", ids

    # ---------------------------------------------------------------------- API
    def pixel_coords(self, points, ring=None) -> torch.Tensor:
        """(row, col) of every point of one cloud.

        Args:
            points: (N, 3+) points.
            ring: optional (N,) laser index per point (ring mode).

        Returns:
            (N, 2) int64 pixel of every point (also of points that lose their pixel to
            a nearer one), ``(-1, -1)`` for dropped points.
        """
        pts = _as_tensor("points", points)
        geometry = _scan_angles(pts[:, :3])
        mode, ids = self._mode_and_rings([pts], [geometry], [ring])
        row, col, _, code, _ = self._locate(pts, geometry, mode, ids[0])
        out = torch.stack([row, col], 1)
        out[code != _OK] = -1
        return out

    def forward(self, points, ring=None, feature_names: Sequence[str] | None = None) -> RangeImage:
        """Project one cloud or a batch of ragged clouds.

        Args:
            points: (N, 3+) tensor/array (a batch of one), (B, N, 3+) tensor, or a list of
                B (N_i, 3+) tensors/arrays with the same number of columns.
            ring: optional laser index per point: an (N,) tensor for one cloud or a list of
                B of them (entries may be None). Overrides ``ring_channel``.
            feature_names: names of the extra columns, for ``RangeImage.feature_names``.

        Returns:
            A :class:`RangeImage` of batch size B.

        Raises:
            TypeError / ValueError: wrong types, shapes, dtypes, mixed devices or column
                counts (the message names the offending cloud).
        """
        if isinstance(points, (torch.Tensor, np.ndarray)) and points.ndim == 3:
            clouds = [_as_tensor(f"points[{i}]", p) for i, p in enumerate(points)]
        elif isinstance(points, (list, tuple)):
            if not points:
                raise ValueError("points must hold at least one cloud")
            clouds = [_as_tensor(f"points[{i}]", p) for i, p in enumerate(points)]
        else:
            clouds = [_as_tensor("points", points)]
        B = len(clouds)
        if ring is None or isinstance(ring, (torch.Tensor, np.ndarray)):
            rings = [ring] * B if ring is None else ([ring] if B == 1 else list(ring))
        else:
            rings = list(ring)
        if len(rings) != B:
            raise ValueError(f"ring must give one entry per cloud ({B}), got {len(rings)}")
        device, ncol = clouds[0].device, clouds[0].shape[1]
        for i, p in enumerate(clouds):
            if p.device != device:
                raise ValueError(f"points[{i}] is on {p.device} but points[0] is on {device}")
            if p.shape[1] != ncol:
                raise ValueError(f"points[{i}] has {p.shape[1]} columns but points[0] has {ncol}")
        dtype = torch.float64 if any(p.dtype == torch.float64 for p in clouds) else torch.float32
        names = tuple(feature_names) if feature_names is not None else ()
        if names and len(names) != ncol - 3:
            raise ValueError(f"feature_names has {len(names)} names but the points have {ncol - 3} extra columns")

        s = self.sensor
        H, W = s.height, s.width
        geometries = [_scan_angles(p[:, :3]) for p in clouds]
        mode, ids = self._mode_and_rings(clouds, geometries, rings)
        cells, keys, codes, row_elevs = [], [], [], []
        for b, p in enumerate(clouds):
            row, col, key, code, row_elev = self._locate(p, geometries[b], mode, ids[b])
            cell = row * W + col  # (any value where the point has no pixel: the where drops it)
            cells.append(torch.where(code == _OK, cell + b * H * W if b else cell, -1))
            keys.append(key)
            codes.append(code)
            row_elevs.append(row_elev)
        cell, key = (cells[0], keys[0]) if B == 1 else (torch.cat(cells), torch.cat(keys))
        winner = range_scatter(cell, key, B * H * W, backend=self.backend)  # (-1: no point)
        filled = winner >= 0
        if B == 1 and clouds[0].shape[0]:  # the winners read from the points themselves, empty pixels zeroed
            gathered = zero_rows(clouds[0].to(dtype).index_select(0, winner.clamp(min=0)), filled)
            index = winner.view(1, H * W)
        else:  # the points and one zero row that the empty pixels read
            table = torch.cat([p.to(dtype) for p in clouds] + [torch.zeros(1, ncol, dtype=dtype, device=device)])
            gathered = table.index_select(0, torch.where(filled, winner, table.shape[0] - 1))
            offsets = torch.tensor([0] + [p.shape[0] for p in clouds], device=device).cumsum(0)
            index = torch.where(filled.view(B, H * W), winner.view(B, H * W) - offsets[:B, None], -1)

        stats = []
        for b, code in enumerate(codes):
            counts = torch.bincount(code.long(), minlength=5).tolist()
            valid = int(filled[b * H * W:(b + 1) * H * W].sum())
            stats.append(ProjectionStats(
                num_points=int(code.numel()), valid_pixels=valid, occluded=counts[_OK] - valid,
                nonfinite=counts[_NONFINITE], origin=counts[_ORIGIN], out_of_range=counts[_RANGE],
                out_of_fov=counts[_FOV],
            ))
        xyz = gathered[:, :3].reshape(B, H, W, 3)
        features = gathered[:, 3:].reshape(B, H, W, ncol - 3) if ncol > 3 else None
        return RangeImage(
            xyz=xyz, mask=filled.reshape(B, H, W), index=index.reshape(B, H, W), features=features,
            sensor=s, row_mode=mode, stats=stats, feature_names=names,
            row_elevation=torch.stack(row_elevs).to(dtype),
        )
