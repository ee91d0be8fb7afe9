"""Reading and writing LiDAR point files as (N, C) float32 arrays.

>>> from lidarreg.data.io import read_points
>>> points, info = read_points("000000.bin", with_info=True)  # doctest: +SKIP
>>> info.names  # doctest: +SKIP
('x', 'y', 'z', 'intensity')

Formats: KITTI ``.bin``, nuScenes ``.pcd.bin``, PCD, PLY, Argoverse 2
``.feather`` (pyarrow), ``.npy`` / ``.npz``, ``.las`` / ``.laz`` (laspy).
See ``docs/io.md``.
"""

from ._extensions import SUPPORTED_EXTENSIONS
from ._info import PointFileInfo
from ._read import read_points
from ._write import WRITABLE_EXTENSIONS, write_points
from .errors import NonFinitePointsWarning, PointFileError, TruncatedFileError, UnsupportedFormatError

__all__ = [
    "SUPPORTED_EXTENSIONS",
    "WRITABLE_EXTENSIONS",
    "NonFinitePointsWarning",
    "PointFileError",
    "PointFileInfo",
    "TruncatedFileError",
    "UnsupportedFormatError",
    "read_points",
    "write_points",
]
