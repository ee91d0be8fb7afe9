"""A procedural, seeded city for LiDAR simulation: terrain, streets, buildings, trees, traffic.

The city is an irregular grid of streets (``WorldConfig.block_pitch`` apart on average,
each line jittered). Every *block* between four streets is generated on demand from
``(seed, i, j)`` alone, so the world is unbounded and any part of it is the same whichever
way it is reached. A block is one of

* ``urban``: continuous facades 10-28 m high with facade relief -- floor ledges, pilasters
  (which leave a grid of window recesses between them) and balconies, all boxes --
  and glass windows (dark, often no return) on every wall;
* ``residential``: detached houses with stepped roofs, front hedges and yard trees;
* ``park``: trees, hedges and lamps.

Around each block run sidewalks (curbs 12 cm high, following the terrain), street trees,
lamp posts, traffic signs and parked cars. The ground is a height field: a gentle slope
(up to ``max_grade``) plus long undulations and small bumps.

Moving cars drive along the lanes of every street and pedestrians walk along the
sidewalks; their positions are functions of time (the dynamic outliers of RegFormer++).
Traffic does not react to the ego vehicle: an agent that would overlap it is left out
while it would.

Geometry is a handful of primitives, kept as column tables (:class:`Primitives`):
world-axis-aligned boxes, boxes whose top and bottom follow a plane (sidewalks), vertical
cylinders (poles, trunks, pedestrians) and ellipsoids with a noisy radius (tree crowns).
Everything is in metres in a world frame with z up.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from ._random import TAG, hash_uniform, rng

__all__ = [
    "DYNAMIC_LABELS",
    "LABELS",
    "Primitives",
    "StreetLine",
    "Terrain",
    "World",
    "WorldConfig",
]

#: semantic label of every simulated point (``Scan.labels``)
LABELS: dict[int, str] = {
    0: "none",
    1: "ground",
    2: "sidewalk",
    3: "building",
    4: "vegetation",
    5: "trunk",
    6: "pole",
    7: "traffic-sign",
    8: "parked-car",
    9: "moving-car",
    10: "pedestrian",
}
GROUND, SIDEWALK, BUILDING, VEGETATION, TRUNK, POLE, SIGN, CAR, MOVING_CAR, PEDESTRIAN = range(1, 11)
#: labels of the objects that move between frames
DYNAMIC_LABELS: tuple[int, ...] = (MOVING_CAR, PEDESTRIAN)

CURB_HEIGHT = 0.12

# facade cull codes: a box with code c is only visible from the side its facade faces
# 0: +x (sensor x > cull_at), 1: -x, 2: +y, 3: -y, -1: always
_NO_CULL = -1


@dataclass(frozen=True)
class WorldConfig:
    """Knobs of the procedural city (defaults give KITTI-like suburban / urban streets).

    Attributes:
        block_pitch: mean distance between parallel streets (m).
        pitch_jitter: each street line moves by up to this fraction of the pitch.
        p_urban, p_residential: block kind probabilities (the rest are parks).
        max_grade: largest slope of the ground (rise over run).
        traffic_density: moving cars per 100 m of lane.
        pedestrian_density: pedestrians per 100 m of sidewalk and walking direction.
    """

    block_pitch: float = 75.0
    pitch_jitter: float = 0.15
    p_urban: float = 0.45
    p_residential: float = 0.42
    max_grade: float = 0.015
    traffic_density: float = 1.2
    pedestrian_density: float = 2.0


# --------------------------------------------------------------------------- tables
class Table:
    """Named numpy columns of equal length (one row per primitive)."""

    def __init__(self, **columns: np.ndarray) -> None:
        self.columns = {k: np.asarray(v) for k, v in columns.items()}

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def take(self, index: np.ndarray) -> "Table":
        return Table(**{k: v[index] for k, v in self.columns.items()})

    @staticmethod
    def concat(tables: list["Table"], template: "Table") -> "Table":
        tables = [t for t in tables if len(t)]
        if not tables:
            return template.take(np.zeros(0, dtype=np.int64))
        return Table(**{k: np.concatenate([t[k] for t in tables]) for k in template.columns})


def _boxes(lo, hi, refl, label, cull=None, cull_at=None, bay=None, floor=None, gx=None, gy=None, z0=None,
           frame=None, glass=None) -> Table:
    lo = np.asarray(lo, dtype=np.float64).reshape(-1, 3)
    hi = np.asarray(hi, dtype=np.float64).reshape(-1, 3)
    n = len(lo)

    def col(v, default, dtype):
        return np.broadcast_to(np.asarray(default if v is None else v, dtype=dtype), (n,)).copy()

    return Table(
        lo=lo, hi=hi, refl=col(refl, 0.3, np.float32), label=col(label, 0, np.uint8),
        cull=col(cull, _NO_CULL, np.int8), cull_at=col(cull_at, 0.0, np.float64),
        bay=col(bay, 0.0, np.float32), floor=col(floor, 1.0, np.float32), gx=col(gx, 0.0, np.float64),
        gy=col(gy, 0.0, np.float64), z0=col(z0, 0.0, np.float64), frame=col(frame, 0.0, np.float32),
        glass=col(glass, 0.0, np.float32),
    )


def _sboxes(lo, hi, a, b, c_top, c_bot, refl, label) -> Table:
    lo = np.asarray(lo, dtype=np.float64).reshape(-1, 2)
    n = len(lo)
    f = lambda v, d=np.float64: np.broadcast_to(np.asarray(v, dtype=d), (n,)).copy()  # noqa: E731
    return Table(lo=lo, hi=np.asarray(hi, dtype=np.float64).reshape(-1, 2), a=f(a), b=f(b), c_top=f(c_top),
                 c_bot=f(c_bot), refl=f(refl, np.float32), label=f(label, np.uint8))


def _cyls(x, y, r, z0, z1, refl, label) -> Table:
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    n = len(x)
    f = lambda v, d=np.float64: np.broadcast_to(np.asarray(v, dtype=d), (n,)).copy()  # noqa: E731
    return Table(x=x, y=f(y), r=f(r), z0=f(z0), z1=f(z1), refl=f(refl, np.float32), label=f(label, np.uint8))


def _ells(c, rh, rv, eps, phase, refl, label) -> Table:
    c = np.asarray(c, dtype=np.float64).reshape(-1, 3)
    n = len(c)
    f = lambda v, d=np.float64: np.broadcast_to(np.asarray(v, dtype=d), (n,)).copy()  # noqa: E731
    return Table(c=c, rh=f(rh), rv=f(rv), eps=f(eps), phase=np.asarray(phase, dtype=np.float64).reshape(n, 3),
                 refl=f(refl, np.float32), label=f(label, np.uint8))


_EMPTY = {
    "boxes": _boxes(np.zeros((0, 3)), np.zeros((0, 3)), 0, 0),
    "sboxes": _sboxes(np.zeros((0, 2)), np.zeros((0, 2)), 0, 0, 0, 0, 0, 0),
    "cyls": _cyls(np.zeros(0), 0, 0, 0, 0, 0, 0),
    "ells": _ells(np.zeros((0, 3)), 0, 0, 0, np.zeros((0, 3)), 0, 0),
}


@dataclass
class Primitives:
    """The geometry of (part of) the world, one column table per primitive kind.

    * ``boxes``: world-axis-aligned boxes ``lo``/``hi`` (n, 3), reflectivity, label, facade
      cull code, window grid (``bay``, ``floor``, ``gx``, ``gy``, ``z0``, ``frame``) and
      ``glass`` (extra dropout probability of the whole box, e.g. car windows).
    * ``sboxes``: boxes with an x-y extent ``lo``/``hi`` (n, 2) whose top and bottom are the
      planes ``z = c + a x + b y`` (``c_top``, ``c_bot``): sidewalks that follow the slope.
    * ``cyls``: vertical cylinders (``x``, ``y``, ``r``, ``z0``, ``z1``), no caps.
    * ``ells``: ellipsoids (centre ``c``, horizontal radius ``rh``, vertical ``rv``) whose
      radius is modulated by ``1 + eps * lumps(direction, phase)`` (tree crowns).
    """

    boxes: Table = field(default_factory=lambda: _EMPTY["boxes"])
    sboxes: Table = field(default_factory=lambda: _EMPTY["sboxes"])
    cyls: Table = field(default_factory=lambda: _EMPTY["cyls"])
    ells: Table = field(default_factory=lambda: _EMPTY["ells"])

    KINDS = ("boxes", "sboxes", "cyls", "ells")

    @staticmethod
    def concat(parts: list["Primitives"]) -> "Primitives":
        return Primitives(**{k: Table.concat([getattr(p, k) for p in parts], _EMPTY[k]) for k in Primitives.KINDS})

    def __len__(self) -> int:
        return sum(len(getattr(self, k)) for k in self.KINDS)


def _cat(tables: list[Table], kind: str) -> Table:
    return Table.concat(tables, _EMPTY[kind])


# --------------------------------------------------------------------------- terrain
class Terrain:
    """Ground height ``h(x, y) = gx x + gy y + sum_k a_k sin(kx_k x + ky_k y + phi_k)``.

    A slope of up to ``max_grade``, three long undulations (10-35 cm over 80-250 m) and
    three small bumps (1-2.5 cm over 7-20 m).
    """

    def __init__(self, seed: int, max_grade: float) -> None:
        g = rng(seed, TAG["terrain"])
        grade, heading = g.uniform(0.0, max_grade), g.uniform(0.0, 2 * math.pi)
        self.slope = np.array([grade * math.cos(heading), grade * math.sin(heading)])
        amp = np.concatenate([g.uniform(0.10, 0.35, 3), g.uniform(0.010, 0.025, 3)])
        lam = np.concatenate([g.uniform(80.0, 250.0, 3), g.uniform(7.0, 20.0, 3)])
        ang = g.uniform(0.0, 2 * math.pi, 6)
        self.amp = amp
        self.kx = 2 * math.pi / lam * np.cos(ang)
        self.ky = 2 * math.pi / lam * np.sin(ang)
        self.phase = g.uniform(0.0, 2 * math.pi, 6)

    def height(self, x, y) -> np.ndarray:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.phase
        return self.slope[0] * x + self.slope[1] * y + (self.amp * np.sin(arg)).sum(-1)

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        c = self.amp * np.cos(x[..., None] * self.kx + y[..., None] * self.ky + self.phase)
        return self.slope[0] + (c * self.kx).sum(-1), self.slope[1] + (c * self.ky).sum(-1)


# --------------------------------------------------------------------------- streets
@dataclass(frozen=True)
class StreetLine:
    """One street of the grid: the line ``x = pos`` (axis 0, the street runs along y) or
    ``y = pos`` (axis 1, along x), with its cross-section.

    Driving lanes have right-hand traffic: lane ``k`` (0 next to the centre line) of the
    direction of travel ``d`` lies ``(k + 0.5) * lane_width`` to the right of the centre
    line. Parking lanes (2.2 m) lie outside the driving lanes, then the sidewalk.
    """

    axis: int
    index: int
    pos: float
    lanes: int
    lane_width: float
    parking: bool
    sidewalk: float
    speeds: tuple[float, ...]  # traffic speed of lane (direction, k): index 2 * k + (d < 0)

    @property
    def half_road(self) -> float:
        return self.lanes * self.lane_width + (2.2 if self.parking else 0.0) + 0.3

    @property
    def edge(self) -> float:
        """Distance from the centre line to the edge of the blocks beside it."""
        return self.half_road + self.sidewalk

    def lane_offset(self, lane: int) -> float:
        return (lane + 0.5) * self.lane_width


# the four sides of a block (see _SideFrame)
_SIDES = ("south", "north", "west", "east")


class World:
    """The procedural city of one seed.

    Args:
        seed: the world seed (any int); the same seed always gives the same city.
        config: :class:`WorldConfig`.

    The city is generated lazily: :meth:`static_near` builds (and caches) the blocks within
    a radius, :meth:`dynamic_near` places the moving cars and pedestrians at a time.
    """

    def __init__(self, seed: int = 0, config: WorldConfig | None = None) -> None:
        self.seed = int(seed)
        self.config = config or WorldConfig()
        self.terrain = Terrain(self.seed, self.config.max_grade)
        self._lines: dict[tuple[int, int], StreetLine] = {}
        self._blocks: OrderedDict[tuple[int, int], Primitives] = OrderedDict()

    # ------------------------------------------------------------------ streets
    def line(self, axis: int, index: int) -> StreetLine:
        """Street line ``index`` of ``axis`` (0: ``x = pos``, 1: ``y = pos``)."""
        key = (axis, index)
        if key not in self._lines:
            g = rng(self.seed, TAG["line"], axis, index)
            cfg = self.config
            pos = index * cfg.block_pitch + g.uniform(-cfg.pitch_jitter, cfg.pitch_jitter) * cfg.block_pitch
            lanes = 2 if g.random() < 0.3 else 1
            self._lines[key] = StreetLine(
                axis=axis, index=index, pos=float(pos), lanes=lanes, lane_width=float(g.uniform(3.0, 3.5)),
                parking=bool(g.random() < 0.65), sidewalk=float(g.uniform(1.8, 4.0)),
                speeds=tuple(float(v) for v in g.uniform(5.0, 14.0, 2 * lanes)),
            )
        return self._lines[key]

    def line_index(self, axis: int, coord: float) -> int:
        """The ``i`` with ``line(axis, i).pos <= coord < line(axis, i + 1).pos``."""
        i = math.floor(coord / self.config.block_pitch)
        while self.line(axis, i).pos > coord:
            i -= 1
        while self.line(axis, i + 1).pos <= coord:
            i += 1
        return i

    def lines_near(self, axis: int, lo: float, hi: float) -> list[StreetLine]:
        """Street lines of ``axis`` with ``lo <= pos <= hi``."""
        i = self.line_index(axis, lo)
        out = []
        while True:
            ln = self.line(axis, i)
            if ln.pos > hi:
                return out
            if ln.pos >= lo:
                out.append(ln)
            i += 1

    # ------------------------------------------------------------------ static content
    def block(self, i: int, j: int) -> Primitives:
        """The static content of the block between x-lines i, i+1 and y-lines j, j+1 (cached)."""
        key = (i, j)
        if key in self._blocks:
            self._blocks.move_to_end(key)
            return self._blocks[key]
        prims = _make_block(self, i, j)
        self._blocks[key] = prims
        if len(self._blocks) > 96:
            self._blocks.popitem(last=False)
        return prims

    def static_near(self, xy, radius: float) -> Primitives:
        """Static primitives of every block whose area comes within ``radius`` of ``xy``."""
        x, y = float(xy[0]), float(xy[1])
        i0, i1 = self.line_index(0, x - radius), self.line_index(0, x + radius)
        j0, j1 = self.line_index(1, y - radius), self.line_index(1, y + radius)
        parts = []
        for i in range(i0, i1 + 1):
            x0, x1 = self.line(0, i).pos, self.line(0, i + 1).pos
            dx = max(x0 - x, 0.0, x - x1)
            for j in range(j0, j1 + 1):
                y0, y1 = self.line(1, j).pos, self.line(1, j + 1).pos
                dy = max(y0 - y, 0.0, y - y1)
                if dx * dx + dy * dy <= radius * radius:
                    parts.append(self.block(i, j))
        return Primitives.concat(parts)

    # ------------------------------------------------------------------ dynamic content
    def dynamic_near(self, t: float, xy, radius: float, ego_xy=None, ego_clearance: float = 1.0) -> Primitives:
        """Moving cars and pedestrians at time ``t`` (seconds) within ``radius`` of ``xy``.

        Cars drive along every lane of every street at the lane's speed; pedestrians walk
        along the sidewalks (some stand). An agent whose footprint, grown by
        ``ego_clearance``, contains ``ego_xy`` is left out.
        """
        x, y = float(xy[0]), float(xy[1])
        boxes, cyls, ells = [], [], []
        for axis in (0, 1):
            perp, along = (x, y) if axis == 0 else (y, x)
            for ln in self.lines_near(axis, perp - radius - 25.0, perp + radius + 25.0):
                b = self._cars_on_line(ln, t, along, radius)
                if b is not None:
                    boxes.append(b)
                p = self._pedestrians_on_line(ln, t, along, radius)
                if p is not None:
                    cyls.append(p[0])
                    ells.append(p[1])
        prims = Primitives(boxes=_cat(boxes, "boxes"), cyls=_cat(cyls, "cyls"), ells=_cat(ells, "ells"))
        if ego_xy is not None:
            prims = _exclude_ego(prims, np.asarray(ego_xy, dtype=np.float64), ego_clearance)
        return prims

    def _cars_on_line(self, ln: StreetLine, t: float, along: float, radius: float) -> Table | None:
        cell = 30.0
        cx, cy, al, length, width, height, refl = [], [], [], [], [], [], []
        for k in range(ln.lanes):
            for d in (1, -1):
                lane_id = 2 * k + (d < 0)
                v = ln.speeds[lane_id]
                shift = d * v * t
                c0 = math.floor((along - radius - 6.0 - shift) / cell)
                c1 = math.floor((along + radius + 6.0 - shift) / cell)
                cells = np.arange(c0, c1 + 1)
                u = hash_uniform(self.seed, [TAG["traffic"], ln.axis, ln.index, lane_id, cells], 7)
                present = u[:, 0] < self.config.traffic_density * cell / 100.0
                s = cells * cell + 3.0 + u[:, 1] * (cell - 6.0) + shift
                keep = present & (np.abs(s - along) < radius + 6.0)
                if not keep.any():
                    continue
                u, s = u[keep], s[keep]
                # right of the heading: axis 0 heading +y -> +x; axis 1 heading +x -> -y
                lat = ln.pos + (d if ln.axis == 0 else -d) * ln.lane_offset(k)
                n = len(s)
                cx.append(np.full(n, lat) if ln.axis == 0 else s)
                cy.append(s if ln.axis == 0 else np.full(n, lat))
                al.append(np.full(n, 1 - ln.axis))  # the car's long axis: 1 (y) on axis-0 lines
                length.append(3.9 + 1.0 * u[:, 2])
                width.append(1.7 + 0.2 * u[:, 3])
                height.append(np.where(u[:, 4] < 0.12, 1.9 + 0.3 * u[:, 5], 1.4 + 0.25 * u[:, 5]))
                refl.append(0.08 + 0.6 * u[:, 6])
        if not cx:
            return None
        cx, cy = np.concatenate(cx), np.concatenate(cy)
        gz = self.terrain.height(cx, cy)
        return _car_boxes(cx, cy, np.concatenate(al), np.concatenate(length), np.concatenate(width),
                          np.concatenate(height), gz, np.concatenate(refl), MOVING_CAR)

    def _pedestrians_on_line(self, ln: StreetLine, t: float, along: float, radius: float):
        cell = 20.0
        xs, ys, hs, rs, refl = [], [], [], [], []
        for side in (1, -1):
            for lane_id, (walk, off) in enumerate(((1.0, -0.45), (-1.0, 0.45), (0.0, 0.0))):
                lid = (side > 0) * 3 + lane_id
                speed = 0.0 if walk == 0 else 0.8 + 0.8 * float(
                    hash_uniform(self.seed, [TAG["pedestrians"], ln.axis, ln.index, lid, -1], 1)[0])
                shift = walk * speed * t
                c0 = math.floor((along - radius - 2.0 - shift) / cell)
                c1 = math.floor((along + radius + 2.0 - shift) / cell)
                cells = np.arange(c0, c1 + 1)
                u = hash_uniform(self.seed, [TAG["pedestrians"], ln.axis, ln.index, lid, cells], 5)
                dens = self.config.pedestrian_density * (0.35 if walk == 0 else 1.0)
                present = u[:, 0] < dens * cell / 100.0
                s = cells * cell + 1.0 + u[:, 1] * (cell - 2.0) + shift
                keep = present & (np.abs(s - along) < radius + 2.0)
                if not keep.any():
                    continue
                u, s = u[keep], s[keep]
                lat = ln.pos + side * (ln.half_road + ln.sidewalk * (0.5 + off * 0.5) + 0.3 * (u[:, 2] - 0.5))
                xs.append(lat if ln.axis == 0 else s)
                ys.append(s if ln.axis == 0 else lat)
                hs.append(1.45 + 0.4 * u[:, 3])
                rs.append(0.18 + 0.08 * u[:, 4])
                refl.append(0.15 + 0.3 * u[:, 2])
        if not xs:
            return None
        x, y, h, r = (np.concatenate(v) for v in (xs, ys, hs, rs))
        gz = self.terrain.height(x, y) + CURB_HEIGHT
        ref = np.concatenate(refl)
        body = _cyls(x, y, r, gz - 0.2, gz + h - 0.25, ref, PEDESTRIAN)
        head = _ells(np.stack([x, y, gz + h - 0.12], -1), 0.11, 0.13, 0.0, np.zeros((len(x), 3)), ref, PEDESTRIAN)
        return body, head


def _exclude_ego(prims: Primitives, ego: np.ndarray, clearance: float) -> Primitives:
    b = prims.boxes
    if len(b):
        hit = ((b["lo"][:, 0] - clearance <= ego[0]) & (ego[0] <= b["hi"][:, 0] + clearance)
               & (b["lo"][:, 1] - clearance <= ego[1]) & (ego[1] <= b["hi"][:, 1] + clearance))
        # drop every box of a car whose any box is too close (a car is _CAR_BOXES consecutive boxes)
        car = np.arange(len(b)) // _CAR_BOXES
        bad = np.isin(car, car[hit])
        prims.boxes = b.take(np.flatnonzero(~bad))
    c = prims.cyls
    if len(c):
        far = np.hypot(c["x"] - ego[0], c["y"] - ego[1]) > c["r"] + clearance
        prims.cyls = c.take(np.flatnonzero(far))
        prims.ells = prims.ells.take(np.flatnonzero(far))
    return prims


# --------------------------------------------------------------------------- objects
_CAR_BOXES = 6


def _car_boxes(cx, cy, long_axis, length, width, height, gz, refl, label) -> Table:
    """Six boxes per car: body, cabin (glass), four wheels. Cars are world-axis aligned."""
    cx, cy, gz = (np.asarray(v, dtype=np.float64) for v in (cx, cy, gz))
    n = len(cx)
    L, W, H = (np.asarray(v, dtype=np.float64) for v in (length, width, height))
    belt = np.minimum(0.95, 0.55 * H)
    # (along lo, along hi, across lo, across hi, z lo, z hi) relative to the centre / ground
    parts = [
        (-L / 2, L / 2, -W / 2, W / 2, 0.28 + 0 * L, belt),  # body
        (-0.33 * L, 0.2 * L, -W / 2 + 0.08, W / 2 - 0.08, belt, H),  # cabin
    ]
    for sa in (-1, 1):
        for sb in (-1, 1):
            ca, cb = sa * (L / 2 - 0.8), sb * (W / 2 - 0.13)
            parts.append((ca - 0.32, ca + 0.32, cb - 0.11, cb + 0.11, -0.05 + 0 * L, 0.62 + 0 * L))
    lo = np.zeros((n, _CAR_BOXES, 3))
    hi = np.zeros((n, _CAR_BOXES, 3))
    along_y = np.asarray(long_axis) == 1
    for k, (a0, a1, b0, b1, z0, z1) in enumerate(parts):
        # along the long axis: a; across: b
        lo[:, k, 0] = cx + np.where(along_y, b0, a0)
        hi[:, k, 0] = cx + np.where(along_y, b1, a1)
        lo[:, k, 1] = cy + np.where(along_y, a0, b0)
        hi[:, k, 1] = cy + np.where(along_y, a1, b1)
        lo[:, k, 2] = gz + z0
        hi[:, k, 2] = gz + z1
    r = np.repeat(np.asarray(refl, dtype=np.float64)[:, None], _CAR_BOXES, 1)
    r[:, 1] = 0.06  # windows
    r[:, 2:] = 0.07  # tyres
    glass = np.zeros((n, _CAR_BOXES))
    glass[:, 1] = 0.35
    return _boxes(lo.reshape(-1, 3), hi.reshape(-1, 3), r.reshape(-1), label, glass=glass.reshape(-1))


class _SideFrame:
    """Maps (u along the side, v into the block) rectangles of one block side to world boxes."""

    def __init__(self, side: str, x0: float, x1: float, y0: float, y1: float) -> None:
        self.side = side
        self.x0, self.x1, self.y0, self.y1 = x0, x1, y0, y1
        self.length = (x1 - x0) if side in ("south", "north") else (y1 - y0)
        self.depth = (y1 - y0) if side in ("south", "north") else (x1 - x0)
        self.cull = {"south": 3, "north": 2, "west": 1, "east": 0}[side]

    def rect(self, u0, u1, v0, v1):
        """World (xlo, xhi, ylo, yhi) of the side-frame rectangle(s)."""
        u0, u1, v0, v1 = (np.asarray(a, dtype=np.float64) for a in (u0, u1, v0, v1))
        s = self.side
        if s == "south":
            return self.x0 + u0, self.x0 + u1, self.y0 + v0, self.y0 + v1
        if s == "north":
            return self.x0 + u0, self.x0 + u1, self.y1 - v1, self.y1 - v0
        if s == "west":
            return self.x0 + v0, self.x0 + v1, self.y0 + u0, self.y0 + u1
        return self.x1 - v1, self.x1 - v0, self.y0 + u0, self.y0 + u1

    def point(self, u, v):
        x0, _, y0, _ = self.rect(u, u, v, v)
        return x0, y0

    def plane(self, v: float) -> float:
        """World coordinate of the facade plane at depth v (along the side's normal axis)."""
        return {"south": self.y0 + v, "north": self.y1 - v, "west": self.x0 + v, "east": self.x1 - v}[self.side]

    def along_axis(self) -> int:
        return 0 if self.side in ("south", "north") else 1

    def grid_origin(self, u: float) -> float:
        return (self.x0 if self.side in ("south", "north") else self.y0) + u


class _BlockBuilder:
    def __init__(self, world: World, i: int, j: int) -> None:
        self.world = world
        self.terrain = world.terrain
        self.g = rng(world.seed, TAG["block"], i, j)
        self.boxes: list[Table] = []
        self.sboxes: list[Table] = []
        self.cyls: list[Table] = []
        self.ells: list[Table] = []

    def box(self, xlo, xhi, ylo, yhi, zlo, zhi, refl, label, **kw) -> None:
        lo = np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (xlo, ylo, zlo))), -1)
        hi = np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (xhi, yhi, zhi))), -1)
        self.boxes.append(_boxes(lo, hi, refl, label, **kw))

    def ground_range(self, xlo, xhi, ylo, yhi) -> tuple[float, float]:
        xs = np.array([xlo, xhi, xlo, xhi, (xlo + xhi) / 2])
        ys = np.array([ylo, ylo, yhi, yhi, (ylo + yhi) / 2])
        h = self.terrain.height(xs, ys)
        return float(h.min()), float(h.max())

    def tree(self, x: float, y: float, scale: float = 1.0) -> None:
        g = self.g
        gz = float(self.terrain.height(x, y))
        trunk_h = g.uniform(1.8, 3.2) * scale
        rh, rv = g.uniform(1.5, 3.3) * scale, g.uniform(1.6, 3.6) * scale
        self.cyls.append(_cyls([x], y, g.uniform(0.12, 0.28) * scale, gz - 0.3, gz + trunk_h + 0.6, 0.3, TRUNK))
        self.ells.append(_ells([[x, y, gz + trunk_h + 0.85 * rv]], rh, rv, g.uniform(0.10, 0.22),
                               g.uniform(0, 2 * math.pi, (1, 3)), g.uniform(0.3, 0.55), VEGETATION))

    def result(self) -> Primitives:
        return Primitives(boxes=_cat(self.boxes, "boxes"), sboxes=_cat(self.sboxes, "sboxes"),
                          cyls=_cat(self.cyls, "cyls"), ells=_cat(self.ells, "ells"))


def _make_block(world: World, i: int, j: int) -> Primitives:
    lx0, lx1, ly0, ly1 = world.line(0, i), world.line(0, i + 1), world.line(1, j), world.line(1, j + 1)
    x0, x1 = lx0.pos + lx0.edge, lx1.pos - lx1.edge
    y0, y1 = ly0.pos + ly0.edge, ly1.pos - ly1.edge
    b = _BlockBuilder(world, i, j)
    g = b.g
    cfg = world.config
    r = g.random()
    kind = "urban" if r < cfg.p_urban else ("residential" if r < cfg.p_urban + cfg.p_residential else "park")
    street = {"south": ly0, "north": ly1, "west": lx0, "east": lx1}
    for side in _SIDES:
        f = _SideFrame(side, x0, x1, y0, y1)
        _street_side(b, f, street[side], kind)
        if kind == "urban":
            _urban_side(b, f)
        elif kind == "residential":
            _residential_side(b, f)
    if kind == "park":
        _park(b, x0, x1, y0, y1)
    return b.result()


def _street_side(b: _BlockBuilder, f: _SideFrame, ln: StreetLine, kind: str) -> None:
    """Sidewalk (sheared boxes), street trees, lamps, signs and parked cars of one side."""
    g, terrain = b.g, b.terrain
    sw, L = ln.sidewalk, f.length
    # sidewalk segments of <= 8 m, extended over the corner squares
    n_seg = max(1, math.ceil((L + 2 * sw) / 8.0))
    edges = np.linspace(-sw, L + sw, n_seg + 1)
    xlo, xhi, ylo, yhi = f.rect(edges[:-1], edges[1:], np.full(n_seg, -sw), np.zeros(n_seg))
    zc = [terrain.height(xx, yy) for xx, yy in ((xlo, ylo), (xhi, ylo), (xlo, yhi), (xhi, yhi))]
    a = ((zc[1] - zc[0]) + (zc[3] - zc[2])) / (2 * (xhi - xlo))
    bb = ((zc[2] - zc[0]) + (zc[3] - zc[1])) / (2 * (yhi - ylo))
    c = (zc[0] + zc[1] + zc[2] + zc[3]) / 4 - a * (xlo + xhi) / 2 - bb * (ylo + yhi) / 2
    b.sboxes.append(_sboxes(np.stack([xlo, ylo], -1), np.stack([xhi, yhi], -1), a, bb, c + CURB_HEIGHT, c - 0.5,
                            g.uniform(0.3, 0.45), SIDEWALK))
    # street trees
    p_trees = {"urban": 0.45, "residential": 0.8, "park": 0.9}[kind]
    if sw >= 2.4 and g.random() < p_trees:
        u = g.uniform(1.0, 6.0)
        step = g.uniform(7.0, 13.0)
        while u < L - 1.0:
            if g.random() < 0.85:
                x, y = f.point(u, -sw / 2)
                b.tree(float(x), float(y), scale=g.uniform(0.8, 1.15))
            u += step * g.uniform(0.85, 1.15)
    # lamp posts near the curb, the arm reaching over the road
    u = g.uniform(3.0, 15.0)
    step = g.uniform(22.0, 34.0)
    while u < L - 2.0:
        h = g.uniform(6.0, 8.5)
        vp = -sw + 0.45
        x, y = f.point(u, vp)
        gz = float(terrain.height(x, y))
        b.cyls.append(_cyls([x], y, g.uniform(0.07, 0.11), gz - 0.3, gz + h, 0.45, POLE))
        ax0, ax1, ay0, ay1 = f.rect(u - 0.06, u + 0.06, vp - 1.7, vp)
        b.box(ax0, ax1, ay0, ay1, gz + h - 0.12, gz + h, 0.45, POLE)
        hx0, hx1, hy0, hy1 = f.rect(u - 0.18, u + 0.18, vp - 2.2, vp - 1.5)
        b.box(hx0, hx1, hy0, hy1, gz + h - 0.25, gz + h - 0.05, 0.6, POLE)
        u += step * g.uniform(0.9, 1.1)
    # traffic signs near the corners, facing the traffic
    for u in (1.2, L - 1.2):
        if g.random() < 0.45:
            vp = -sw + 0.35
            x, y = f.point(u, vp)
            gz = float(terrain.height(x, y))
            h = g.uniform(2.3, 2.9)
            b.cyls.append(_cyls([x], y, 0.035, gz - 0.3, gz + h, 0.45, POLE))
            px0, px1, py0, py1 = f.rect(u - 0.02, u + 0.02, vp - 0.33, vp + 0.33)
            b.box(px0, px1, py0, py1, gz + h - 0.7, gz + h, 0.95, SIGN)
    # parked cars
    if ln.parking:
        p_car = {"urban": 0.7, "residential": 0.5, "park": 0.3}[kind]
        u = g.uniform(0.5, 3.0)
        cars = []
        while u < L - 5.5:
            length = g.uniform(3.9, 4.9)
            if g.random() < p_car:
                cars.append((u + length / 2, length))
            u += length + g.uniform(0.8, 2.5)
        if cars:
            us = np.array([c[0] for c in cars])
            vc = -sw - 0.2 - 1.1 + g.uniform(-0.15, 0.15, len(cars))
            cx, cy = f.point(us, vc)
            n = len(cars)
            height = np.where(g.random(n) < 0.12, g.uniform(1.9, 2.2, n), g.uniform(1.4, 1.65, n))
            b.boxes.append(_car_boxes(cx, cy, np.full(n, f.along_axis()), np.array([c[1] for c in cars]),
                                      g.uniform(1.7, 1.9, n), height, terrain.height(cx, cy),
                                      g.uniform(0.08, 0.68, n), CAR))


def _facade(b: _BlockBuilder, f: _SideFrame, u0: float, u1: float, v_front: float, v_back: float, height: float,
            refl: float, relief: bool, floor_h: float, bay: float) -> None:
    """One building: the main box with windows, optionally facade relief on the street side."""
    g = b.g
    xlo, xhi, ylo, yhi = (float(a) for a in f.rect(u0, u1, v_front, v_back))
    zmin, _ = b.ground_range(xlo, xhi, ylo, yhi)
    base = zmin - 0.4
    top = zmin + height
    frame = g.uniform(0.35, 0.7)
    nb = max(1, int(round((u1 - u0) / bay)))
    nf = max(1, int(height // floor_h))
    bay = (u1 - u0) / nb  # pilasters (and window columns) divide the facade evenly
    # window grid: lines at gx + k * bay (walls normal to y) and gy + k * bay (normal to x)
    win = dict(bay=bay, floor=floor_h, gx=xlo, gy=ylo, z0=zmin, frame=frame)
    win["gx" if f.along_axis() == 0 else "gy"] = f.grid_origin(u0)
    b.box(xlo, xhi, ylo, yhi, base, top, refl, BUILDING, **win)
    if not relief:
        return
    cull = dict(cull=f.cull, cull_at=f.plane(v_front))
    if g.random() < 0.7:  # floor ledges and a cornice
        prot = g.uniform(0.15, 0.35)
        zs = zmin + floor_h * np.arange(1, nf + 1)
        zs[-1] = top - 0.15
        rx0, rx1, ry0, ry1 = f.rect(np.full(nf, u0), np.full(nf, u1), np.full(nf, v_front - prot), np.full(nf, v_front))
        b.box(rx0, rx1, ry0, ry1, zs - 0.15, zs + 0.15, refl, BUILDING, **cull)
    if g.random() < 0.6:  # pilasters: window recesses between them
        prot = g.uniform(0.12, 0.3)
        us = u0 + (u1 - u0) * np.arange(nb + 1) / nb
        rx0, rx1, ry0, ry1 = f.rect(us - frame / 2, us + frame / 2, np.full(nb + 1, v_front - prot),
                                    np.full(nb + 1, v_front))
        b.box(rx0, rx1, ry0, ry1, base, top - 0.3, refl, BUILDING, **cull)
    if nf > 1 and g.random() < 0.35:  # balconies on every other bay
        k, m = np.meshgrid(np.arange(1, nf), np.arange(0, nb, 2), indexing="ij")
        k, m = k.ravel(), m.ravel()
        uc = u0 + (u1 - u0) * (m + 0.5) / nb
        w = 0.4 * (u1 - u0) / nb
        depth = g.uniform(0.9, 1.4)
        zs = zmin + floor_h * k
        rx0, rx1, ry0, ry1 = f.rect(uc - w, uc + w, np.full(len(k), v_front - depth), np.full(len(k), v_front))
        b.box(rx0, rx1, ry0, ry1, zs, zs + 1.05, g.uniform(0.2, 0.5), BUILDING, **cull)


def _urban_side(b: _BlockBuilder, f: _SideFrame) -> None:
    g = b.g
    L = f.length
    max_depth = min(20.0, f.depth / 2)
    u = g.uniform(0.0, 1.5)
    while u < L - 4.0:
        w = min(g.uniform(10.0, 30.0), L - u)
        d = g.uniform(10.0, max(10.5, max_depth))
        sb = g.uniform(0.0, 1.0) if g.random() < 0.7 else g.uniform(1.0, 4.0)
        height = g.uniform(9.0, 26.0)
        floor_h = g.uniform(2.9, 3.6)
        bay = g.uniform(2.6, 4.5)
        _facade(b, f, u, u + w, sb, sb + d, height, float(g.uniform(0.25, 0.6)), True, floor_h, bay)
        u += w + (0.0 if g.random() < 0.7 else g.uniform(2.0, 7.0))


def _residential_side(b: _BlockBuilder, f: _SideFrame) -> None:
    g = b.g
    L = f.length
    max_depth = min(12.0, f.depth / 2 - 4.0)
    u = g.uniform(1.0, 6.0)
    while u < L - 8.0:
        w = min(g.uniform(8.0, 15.0), L - 2.0 - u)
        sb = g.uniform(3.0, 8.0)
        d = g.uniform(7.0, max(7.5, max_depth))
        height = g.uniform(5.0, 8.5)
        refl = float(g.uniform(0.3, 0.6))
        _facade(b, f, u, u + w, sb, sb + d, height, refl, g.random() < 0.3, 2.8, g.uniform(2.8, 4.0))
        # stepped roof: a narrower box on top
        xlo, xhi, ylo, yhi = (float(a) for a in f.rect(u + 0.3, u + w - 0.3, sb + d * 0.25, sb + d * 0.75))
        zmin, _ = b.ground_range(xlo, xhi, ylo, yhi)
        b.box(xlo, xhi, ylo, yhi, zmin + height - 0.5, zmin + height + g.uniform(1.0, 2.2), g.uniform(0.15, 0.4),
              BUILDING)
        # front hedge or fence with a gap for the entrance
        if g.random() < 0.6:
            hh = g.uniform(0.7, 1.6)
            gap = g.uniform(0.3, 0.7)
            for a0, a1 in ((u - 1.0, u + gap * w), (u + gap * w + 3.0, u + w + 1.0)):
                if a1 - a0 > 0.5:
                    hx0, hx1, hy0, hy1 = (float(a) for a in f.rect(a0, a1, 0.2, 0.9))
                    zmin, _ = b.ground_range(hx0, hx1, hy0, hy1)
                    b.box(hx0, hx1, hy0, hy1, zmin - 0.3, zmin + hh, g.uniform(0.3, 0.5), VEGETATION)
        if g.random() < 0.5:  # front-yard tree
            tu = u + g.uniform(0.0, w)
            x, y = f.point(tu, g.uniform(1.5, max(1.6, sb - 1.5)))
            b.tree(float(x), float(y), scale=g.uniform(0.8, 1.3))
        for _ in range(int(g.integers(0, 3))):  # tall back-yard trees
            vb = sb + d + g.uniform(2.0, 6.0)
            if vb < f.depth / 2 - 1.0:
                x, y = f.point(u + g.uniform(0.0, w), vb)
                b.tree(float(x), float(y), scale=g.uniform(1.0, 1.6))
        u += w + g.uniform(3.0, 10.0)


def _park(b: _BlockBuilder, x0: float, x1: float, y0: float, y1: float) -> None:
    g = b.g
    area = max(0.0, (x1 - x0) * (y1 - y0))
    n = g.poisson(area / 120.0)
    for _ in range(n):
        b.tree(float(g.uniform(x0 + 2, x1 - 2)), float(g.uniform(y0 + 2, y1 - 2)), scale=g.uniform(0.8, 1.6))
    for _ in range(g.poisson(3)):
        cx, cy = g.uniform(x0 + 3, x1 - 3), g.uniform(y0 + 3, y1 - 3)
        hx, hy = (g.uniform(2, 8), 0.5) if g.random() < 0.5 else (0.5, g.uniform(2, 8))
        zmin, _ = b.ground_range(cx - hx, cx + hx, cy - hy, cy + hy)
        b.box(cx - hx, cx + hx, cy - hy, cy + hy, zmin - 0.3, zmin + g.uniform(0.6, 1.4), g.uniform(0.3, 0.5),
              VEGETATION)
