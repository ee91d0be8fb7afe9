"""Sequence datasets: LiDAR scans with their poses, read lazily.

>>> from lidarreg.data.datasets import KITTIOdometry
>>> seq = KITTIOdometry("/data/kitti/odometry", 8)  # doctest: +SKIP
>>> scan = seq[0]  # doctest: +SKIP
>>> scan.points.shape, scan.pose.shape  # doctest: +SKIP
((124668, 4), (4, 4))

Every dataset is a sequence of :class:`Scan` (``len``, indexing, iteration)
with ``poses`` ``(N, 4, 4)`` (LiDAR poses in the dataset's world),
``timestamps`` and ``segment_ids`` available without reading any points.
See ``docs/datasets.md``.
"""

from ._base import Scan, SequenceDataset
from .argoverse2 import Argoverse2
from .generic import GenericFolder
from .kitti import KITTIOdometry, read_kitti_calib
from .nuscenes import NUSCENES_MINI_SPLITS, NuScenes
from .poses import read_kitti_poses, read_tum_poses, write_kitti_poses, write_tum_poses

__all__ = [
    "NUSCENES_MINI_SPLITS",
    "Argoverse2",
    "GenericFolder",
    "KITTIOdometry",
    "NuScenes",
    "Scan",
    "SequenceDataset",
    "read_kitti_calib",
    "read_kitti_poses",
    "read_tum_poses",
    "write_kitti_poses",
    "write_tum_poses",
]
