"""Seeded vehicle trajectories through the simulated city.

The ego vehicle drives in the rightmost lane of the street grid of a
:class:`~lidarreg.data.sim.world.World`, choosing at every intersection to go straight, left
or right (never back); corners are circular arcs (right turns tighter than left ones).
Its speed follows random "desired speed" episodes between 0 (a stop) and ``max_speed``
with comfortable acceleration, braking and a lateral-acceleration limit in the turns,
so that at 10 Hz frames 10 apart are 0-15 m apart, as in KITTI.

The sensor sits ``mount_height`` above the ground; the vehicle follows the terrain
(pitch and roll from the ground slope under it), pitches a little when it accelerates or
brakes and rolls in the turns.

The route and the speed episodes come from two independent random streams and are drawn
in order, so the trajectory of ``N`` frames is a prefix of that of ``M > N`` frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._random import TAG, rng
from .world import World

__all__ = ["Trajectory", "drive", "pose_matrix"]

_DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))  # E, N, W, S (index = heading / 90 deg)


@dataclass
class Trajectory:
    """Sampled poses of the sensor.

    Attributes:
        times: (F,) seconds (frame k at ``t0 + k / rate_hz``).
        poses: (F, 4, 4) float64 world-from-sensor poses.
        speeds: (F,) m/s.
    """

    times: np.ndarray
    poses: np.ndarray
    speeds: np.ndarray

    def __len__(self) -> int:
        return len(self.times)

    def relative(self, i: int, j: int) -> np.ndarray:
        """(4, 4) transform mapping points of frame ``i`` into frame ``j``: ``inv(P_j) @ P_i``."""
        return np.linalg.inv(self.poses[j]) @ self.poses[i]


def pose_matrix(x, y, z, yaw, pitch, roll) -> np.ndarray:
    """(..., 4, 4) poses from position and ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    x, y, z, yaw, pitch, roll = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in
                                                      (x, y, z, yaw, pitch, roll)))
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    T = np.zeros(x.shape + (4, 4))
    T[..., 0, 0] = cy * cp
    T[..., 0, 1] = cy * sp * sr - sy * cr
    T[..., 0, 2] = cy * sp * cr + sy * sr
    T[..., 1, 0] = sy * cp
    T[..., 1, 1] = sy * sp * sr + cy * cr
    T[..., 1, 2] = sy * sp * cr - cy * sr
    T[..., 2, 0] = -sp
    T[..., 2, 1] = cp * sr
    T[..., 2, 2] = cp * cr
    T[..., 0, 3], T[..., 1, 3], T[..., 2, 3] = x, y, z
    T[..., 3, 3] = 1.0
    return T


# --------------------------------------------------------------------------- route
def _lane_line(world: World, node: tuple[int, int], heading: int) -> tuple[int, float]:
    """(axis of the fixed coordinate, its value) of the ego lane leaving ``node`` along ``heading``."""
    i, j = node
    if heading in (0, 2):  # along x on y-line j; right of +x is -y
        ln = world.line(1, j)
        off = ln.lane_offset(ln.lanes - 1)
        return 1, ln.pos - off if heading == 0 else ln.pos + off
    ln = world.line(0, i)
    off = ln.lane_offset(ln.lanes - 1)
    return 0, ln.pos + off if heading == 1 else ln.pos - off


def _node_xy(world: World, node: tuple[int, int]) -> np.ndarray:
    return np.array([world.line(0, node[0]).pos, world.line(1, node[1]).pos])


def _corner(world: World, node, h_in: int, h_out: int) -> np.ndarray:
    a_in, v_in = _lane_line(world, node, h_in)
    a_out, v_out = _lane_line(world, node, h_out)
    xy = _node_xy(world, node)
    xy[a_in] = v_in
    xy[a_out] = v_out
    return xy


def _route(world: World, seed: int, length: float) -> np.ndarray:
    """Lane-centre polyline (vertices (n, 2)) of a drive of at least ``length`` metres."""
    g = rng(seed, TAG["trajectory"], 1)
    node = (int(g.integers(-3, 4)), int(g.integers(-3, 4)))
    heading = int(g.integers(0, 4))
    # start in the middle of the block before ``node``
    back = _DIRS[(heading + 2) % 4]
    prev = (node[0] + back[0], node[1] + back[1])
    a, v = _lane_line(world, prev, heading)
    p0 = 0.5 * (_node_xy(world, prev) + _node_xy(world, node))
    p0[a] = v
    pts = [p0]
    total = 0.0
    while total < length:
        r = g.random()
        turn = 0 if r < 0.5 else (1 if r < 0.75 else -1)  # straight, left, right
        h_out = (heading + turn) % 4
        if turn:
            pts.append(_corner(world, node, heading, h_out))
            total += float(np.linalg.norm(pts[-1] - pts[-2]))
        heading = h_out
        step = _DIRS[heading]
        node = (node[0] + step[0], node[1] + step[1])
    # the end: the next intersection along the last heading
    back = _DIRS[(heading + 2) % 4]
    a, v = _lane_line(world, (node[0] + back[0], node[1] + back[1]), heading)
    end = _node_xy(world, node)
    end[a] = v
    pts.append(end)
    return np.array(pts)


def _sample_path(vertices: np.ndarray, g: np.random.Generator, ds: float = 0.1):
    """Fillet the corners of the polyline and sample it every ``ds`` metres.

    Returns (s, x, y, heading, curvature), each (n,).
    """
    pieces = []  # (kind, data)
    start = vertices[0]
    for k in range(1, len(vertices) - 1):
        a, b, c = vertices[k - 1], vertices[k], vertices[k + 1]
        u1 = (b - a) / np.linalg.norm(b - a)
        u2 = (c - b) / np.linalg.norm(c - b)
        left = u1[0] * u2[1] - u1[1] * u2[0] > 0
        radius = g.uniform(8.0, 12.0) if left else g.uniform(4.5, 7.0)
        radius = min(radius, 0.45 * np.linalg.norm(b - a), 0.45 * np.linalg.norm(c - b))
        p_in, p_out = b - radius * u1, b + radius * u2  # a 90 degree turn: tangent length = radius
        pieces.append(("line", start, p_in))
        normal = np.array([-u1[1], u1[0]]) * (1 if left else -1)
        pieces.append(("arc", p_in + radius * normal, radius, math.atan2(u1[1], u1[0]), 1 if left else -1))
        start = p_out
    pieces.append(("line", start, vertices[-1]))
    xs, ys, hs, ks = [], [], [], []
    carry = 0.0  # arc length into the next piece where the next sample falls
    for piece in pieces:
        if piece[0] == "line":
            p, q = piece[1], piece[2]
            L = float(np.linalg.norm(q - p))
            s = np.arange(carry, L, ds)
            u = (q - p) / max(L, 1e-9)
            xs.append(p[0] + s * u[0])
            ys.append(p[1] + s * u[1])
            hs.append(np.full(len(s), math.atan2(u[1], u[0])))
            ks.append(np.zeros(len(s)))
        else:
            centre, radius, h0, sign = piece[1], piece[2], piece[3], piece[4]
            L = radius * math.pi / 2
            s = np.arange(carry, L, ds)
            h = h0 + sign * s / radius
            # position on the circle: centre + radius * (normal rotated)
            ang = h - sign * math.pi / 2
            xs.append(centre[0] + radius * np.cos(ang))
            ys.append(centre[1] + radius * np.sin(ang))
            hs.append(h)
            ks.append(np.full(len(s), sign / radius))
        carry = (s[-1] + ds - L) if len(s) else carry - L
    x, y, h, kappa = (np.concatenate(v) for v in (xs, ys, hs, ks))
    h = np.unwrap(h)
    s = np.arange(len(x)) * ds
    return s, x, y, h, kappa


def _speed_profile(s_path, kappa, frames: int, rate_hz: float, max_speed: float, g: np.random.Generator):
    """Arc length, speed and acceleration at every frame (sub-stepped integration)."""
    ds = s_path[1] - s_path[0]
    a_lat, brake, accel = 2.0, 2.0, 1.6
    vmax = np.minimum(max_speed, np.sqrt(a_lat / np.maximum(np.abs(kappa), 1e-6)))
    allow = vmax.copy()
    for i in range(len(allow) - 2, -1, -1):  # braking ahead of the turns
        allow[i] = min(allow[i], math.sqrt(allow[i + 1] ** 2 + 2 * brake * ds))
    sub = 10
    dt = 1.0 / (rate_hz * sub)
    s, v = 0.0, 0.0
    episode_end, desired = 0.0, 0.0
    out_s, out_v, out_a = [], [], []
    t = 0.0
    first = True
    for f in range(frames):
        for k in range(sub):
            if t >= episode_end:
                if g.random() < 0.12 and not first:
                    desired, episode_end = 0.0, t + g.uniform(2.0, 6.0)
                else:
                    desired, episode_end = g.uniform(3.0, max_speed), t + g.uniform(4.0, 12.0)
                if first:
                    v = min(desired, float(np.interp(0.0, s_path, allow)))
                    first = False
            target = min(desired, float(np.interp(s, s_path, allow)))
            a = float(np.clip(1.2 * (target - v), -3.0, accel))
            if k == 0:
                out_s.append(s)
                out_v.append(v)
                out_a.append(a)
            v = max(0.0, v + a * dt)
            s += v * dt
            t += dt
    return np.array(out_s), np.array(out_v), np.array(out_a)


def drive(world: World, frames: int, seed: int | None = None, rate_hz: float = 10.0, max_speed: float = 15.0,
          mount_height: float = 1.73) -> Trajectory:
    """A seeded drive of ``frames`` frames through ``world`` (see the module docstring).

    Args:
        world: the city.
        frames: number of frames.
        seed: trajectory seed (default: the world's seed).
        rate_hz: frame rate.
        max_speed: speed limit in m/s (0-15 gives KITTI-like motion).
        mount_height: sensor height above the ground.
    """
    if not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be a positive int, got {frames!r}")
    if not 0 < max_speed <= 40:
        raise ValueError(f"max_speed must be in (0, 40] m/s, got {max_speed}")
    seed = world.seed if seed is None else int(seed)
    g_route = rng(seed, TAG["trajectory"], 2)
    g_speed = rng(seed, TAG["trajectory"], 3)
    length = frames / rate_hz * max_speed + 150.0
    verts = _route(world, seed, length)
    s_path, x, y, h, kappa = _sample_path(verts, g_route)
    s, v, a = _speed_profile(s_path, kappa, frames, rate_hz, max_speed, g_speed)
    px, py = np.interp(s, s_path, x), np.interp(s, s_path, y)
    yaw = np.interp(s, s_path, h)
    kap = np.interp(s, s_path, kappa)
    terrain = world.terrain
    # follow the terrain: slope under the car (over its wheelbase / track)
    c, sn = np.cos(yaw), np.sin(yaw)
    hf = terrain.height(px + 1.35 * c, py + 1.35 * sn)
    hb = terrain.height(px - 1.35 * c, py - 1.35 * sn)
    hl = terrain.height(px - 0.78 * sn, py + 0.78 * c)
    hr = terrain.height(px + 0.78 * sn, py - 0.78 * c)
    pitch = -np.arctan((hf - hb) / 2.7)
    roll = np.arctan((hl - hr) / 1.56)
    g_body = rng(seed, TAG["trajectory"], 4)
    times = g_body.uniform(0.0, 600.0) + np.arange(frames) / rate_hz
    f1, f2, ph1, ph2 = g_body.uniform(1.1, 1.8), g_body.uniform(1.8, 2.6), *g_body.uniform(0, 2 * math.pi, 2)
    w1, w2 = 2 * math.pi * f1 * times, 2 * math.pi * f2 * times
    moving = np.minimum(1.0, v / 3.0)
    bounce = np.radians(0.08) * (np.sin(w1 + ph1) + 0.5 * np.sin(w2 + ph2)) * moving
    sway = np.radians(0.05) * (np.sin(w2 + ph1) + 0.5 * np.sin(w1 + ph2)) * moving
    pitch = pitch - np.radians(0.3) * a + bounce
    roll = roll + np.radians(0.3) * v * v * kap + sway
    ground = terrain.height(px, py)
    base = pose_matrix(px, py, ground, yaw, pitch, roll)
    # sensor: mount_height above the ground along the car's up axis
    base[:, :3, 3] += base[:, :3, 2] * mount_height
    return Trajectory(times=times, poses=base, speeds=v)
