"""``Simulator``: a world, a sensor and a trajectory -> scans with known poses."""

from __future__ import annotations

from typing import Iterator

import numpy as np

from ._random import TAG, rng
from .lidar import LidarModel, SimulatedScan, cast_scan, get_lidar_model
from .trajectory import Trajectory, drive
from .world import World, WorldConfig

__all__ = ["Simulator"]


class Simulator:
    """Simulated LiDAR sequences, deterministic by seed.

    Args:
        sensor: a preset name (``"hdl64"``, ``"hdl32"``, ``"av2"``, ``"vlp16"``,
            ``"os1-64"``, ``"os1-128"``) or a :class:`~lidarreg.data.sim.LidarModel`.
        seed: seeds the city, the trajectory and the sensor noise.
        world_config: :class:`~lidarreg.data.sim.WorldConfig` of the city.
        rate_hz: frame rate (10 Hz as KITTI).
        max_speed: speed limit of the ego vehicle in m/s.
        dynamic: simulate moving cars and pedestrians.

    Example::

        >>> from lidarreg.data.sim import Simulator
        >>> sim = Simulator("hdl64", seed=0)
        >>> frames = sim.sequence(11)              # [(points (N, 4) float32, pose (4, 4)), ...]
        >>> T_0_to_10 = np.linalg.inv(frames[10][1]) @ frames[0][1]  # doctest: +SKIP

    Poses of :meth:`sequence` are KITTI-style: the pose of every frame in the sensor frame
    of frame 0 (``P_0 = I``), mapping that frame's points into frame 0.
    """

    def __init__(self, sensor: str | LidarModel = "hdl64", seed: int = 0, world_config: WorldConfig | None = None,
                 rate_hz: float = 10.0, max_speed: float = 15.0, dynamic: bool = True) -> None:
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        self.model = get_lidar_model(sensor)
        self.seed = int(seed)
        self.world = World(self.seed, world_config)
        self.rate_hz = float(rate_hz)
        self.max_speed = float(max_speed)
        self.dynamic = bool(dynamic)
        self._traj: Trajectory | None = None

    def __repr__(self) -> str:
        return f"Simulator(sensor={self.model.name!r}, seed={self.seed}, dynamic={self.dynamic})"

    def trajectory(self, frames: int) -> Trajectory:
        """World-from-sensor poses of the first ``frames`` frames (cached; prefixes agree)."""
        if self._traj is None or len(self._traj) < frames:
            self._traj = drive(self.world, max(frames, 16), self.seed, self.rate_hz, self.max_speed,
                               self.model.mount_height)
        t = self._traj
        return Trajectory(times=t.times[:frames], poses=t.poses[:frames], speeds=t.speeds[:frames])

    def scan(self, frame: int, trajectory: Trajectory | None = None) -> SimulatedScan:
        """The scan of frame ``frame`` (world pose, labels, rings); same bytes for the same seed."""
        if not isinstance(frame, (int, np.integer)) or frame < 0:
            raise ValueError(f"frame must be a non-negative int, got {frame!r}")
        traj = trajectory if trajectory is not None and len(trajectory) > frame else self.trajectory(int(frame) + 1)
        noise = rng(self.seed, TAG["scan"], int(frame))
        return cast_scan(self.model, self.world, traj.poses[frame], float(traj.times[frame]), noise, self.dynamic)

    def scans(self, frames: int, start: int = 0) -> Iterator[SimulatedScan]:
        """Scans of frames ``start .. start + frames - 1``, one at a time."""
        traj = self.trajectory(start + frames)
        for k in range(start, start + frames):
            yield self.scan(k, traj)

    def sequence(self, frames: int, start: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
        """``[(points, pose), ...]``: (N, 4) float32 x, y, z, intensity in the sensor frame
        and the (4, 4) float64 pose of the frame in the sensor frame of the first one."""
        out = []
        first_inv = None
        for scan in self.scans(frames, start):
            if first_inv is None:
                first_inv = np.linalg.inv(scan.pose)
            out.append((scan.points, first_inv @ scan.pose))
        return out
