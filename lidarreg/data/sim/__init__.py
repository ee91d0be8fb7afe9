"""``lidarreg.data.sim``: a procedural LiDAR simulator for registration pairs with known poses.

A seeded city (:class:`World`: streets, buildings with facade relief, trees, poles, parked
and moving cars, pedestrians on a sloped, bumpy ground), spinning-LiDAR models of the
presets of :mod:`lidarreg.sensors` (:data:`LIDAR_MODELS`), a fast vectorised ray caster
(:func:`cast_scan`) and KITTI-like drives (:func:`drive`), tied together by
:class:`Simulator`. :class:`SimulatedPairs` serves training pairs; :func:`write_kitti_sequence`
writes a KITTI-format sequence (``lidarreg simulate`` on the command line). See
``docs/simulator.md``.

>>> from lidarreg.data.sim import Simulator
>>> sim = Simulator("hdl64", seed=0)
>>> points, pose = sim.sequence(2)[1]  # doctest: +SKIP
"""

from .dataset import (
    KITTI_P,
    KITTI_TR,
    SimulatedPairs,
    cached_scan,
    camera_to_lidar_poses,
    collate_pairs,
    lidar_to_camera_poses,
    write_kitti_sequence,
)
from .lidar import (
    HDL64_ELEVATIONS,
    KITTI_EGO_BOXES,
    LIDAR_MODELS,
    LidarModel,
    SimulatedScan,
    beam_elevations,
    cast_scan,
    get_lidar_model,
)
from .simulator import Simulator
from .trajectory import Trajectory, drive, pose_matrix
from .world import DYNAMIC_LABELS, LABELS, Primitives, StreetLine, Terrain, World, WorldConfig

__all__ = [
    "DYNAMIC_LABELS",
    "HDL64_ELEVATIONS",
    "KITTI_EGO_BOXES",
    "KITTI_P",
    "KITTI_TR",
    "LABELS",
    "LIDAR_MODELS",
    "LidarModel",
    "Primitives",
    "SimulatedPairs",
    "SimulatedScan",
    "Simulator",
    "StreetLine",
    "Terrain",
    "Trajectory",
    "World",
    "WorldConfig",
    "beam_elevations",
    "cached_scan",
    "camera_to_lidar_poses",
    "cast_scan",
    "collate_pairs",
    "drive",
    "get_lidar_model",
    "lidar_to_camera_poses",
    "pose_matrix",
    "write_kitti_sequence",
]
