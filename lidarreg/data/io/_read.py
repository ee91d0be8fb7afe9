"""``read_points``: pick the reader by extension, then drop points with non-finite x, y, z."""

from __future__ import annotations

import errno
import os
import warnings
from typing import Callable, Literal, overload

import numpy as np

from ._bin import KITTI_NAMES, NUSCENES_NAMES, read_bin
from ._columns import Decoded
from ._extensions import SUPPORTED_EXTENSIONS, extension_of
from ._feather import read_feather
from ._info import PointFileInfo
from ._las import read_las
from ._numpy import read_npy, read_npz
from ._pcd import read_pcd
from ._ply import read_ply
from .errors import NonFinitePointsWarning, UnsupportedFormatError

__all__ = ["read_points"]

_READERS: dict[str, tuple[str, Callable[[str], Decoded]]] = {
    ".bin": ("kitti_bin", lambda p: read_bin(p, KITTI_NAMES)),
    ".pcd.bin": ("nuscenes_bin", lambda p: read_bin(p, NUSCENES_NAMES)),
    ".pcd": ("pcd", read_pcd),
    ".ply": ("ply", read_ply),
    ".feather": ("feather", read_feather),
    ".npy": ("npy", read_npy),
    ".npz": ("npz", read_npz),
    ".las": ("las", read_las),
    ".laz": ("laz", read_las),
}


@overload
def read_points(path: str | os.PathLike[str], *, with_info: Literal[False] = ...) -> np.ndarray: ...
@overload
def read_points(path: str | os.PathLike[str], *, with_info: Literal[True]) -> tuple[np.ndarray, PointFileInfo]: ...


def read_points(
    path: str | os.PathLike[str], *, with_info: bool = False
) -> np.ndarray | tuple[np.ndarray, PointFileInfo]:
    """Read a LiDAR point file into an (N, C) float32 array with x, y, z in columns 0..2.

    The format follows the extension, case-insensitively (see
    :data:`SUPPORTED_EXTENSIONS`; ``.pcd.bin`` is tested before ``.bin``):

    ==============  =====================================================
    ``.bin``        KITTI: float32 x, y, z, intensity (C = 4)
    ``.pcd.bin``    nuScenes: float32 x, y, z, intensity, ring (C = 5)
    ``.pcd``        PCD ascii / binary / binary_compressed
    ``.ply``        PLY vertex element, ascii / binary little / big endian
    ``.feather``    Argoverse 2 sweep (needs pyarrow)
    ``.npy/.npz``   (N, C >= 3) numeric array (no pickles)
    ``.las/.laz``   scaled x, y, z, then intensity, ... (needs laspy)
    ==============  =====================================================

    Channels after x, y, z keep the file's order; every channel is cast to
    float32 (large integers and float64 coordinates lose precision). Channel
    names are in ``info.names``.

    Non-finite points: a point whose x, y or z is NaN or +-inf (after the cast
    to float32) is dropped; the number dropped is ``info.dropped_nonfinite``
    and, when it is not zero, one :class:`NonFinitePointsWarning` names the
    file and the count. NaN in other channels is kept as is.

    Args:
        path: the file.
        with_info: also return a :class:`PointFileInfo`.

    Returns:
        ``points`` of shape (N, C), or ``(points, info)``. A file with a valid
        header and no points gives shape (0, C).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        UnsupportedFormatError: unknown extension (a ``ValueError`` listing the supported ones).
        TruncatedFileError: a binary file shorter than its header or record size
            implies (a ``ValueError``; gives the expected and actual byte sizes).
        PointFileError: any other malformed content (a ``ValueError`` naming the
            file and the problem).
        ImportError: ``.feather`` without pyarrow, ``.las/.laz`` without laspy.
    """
    name = os.fspath(path)
    ext = extension_of(name)
    if ext not in _READERS:
        raise UnsupportedFormatError(
            f"{name}: unsupported point-file extension {ext or '(none)'!r}; "
            f"supported: {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    if not os.path.exists(name):
        raise FileNotFoundError(errno.ENOENT, "point file not found", name)
    if os.path.isdir(name):
        raise IsADirectoryError(errno.EISDIR, "expected a point file, got a directory", name)
    fmt, reader = _READERS[ext]
    decoded = reader(name)
    points, dropped = _drop_nonfinite(name, decoded.points)
    if not with_info:
        return points
    info = PointFileInfo(
        path=name,
        format=fmt,
        names=decoded.names,
        num_points_in_file=len(decoded.points),
        dropped_nonfinite=dropped,
        encoding=decoded.encoding,
    )
    return points, info


def _drop_nonfinite(path: str, points: np.ndarray) -> tuple[np.ndarray, int]:
    finite = np.isfinite(points[:, :3]).all(axis=1)
    dropped = int(len(points) - np.count_nonzero(finite))
    if dropped:
        warnings.warn(
            f"{path}: dropped {dropped} of {len(points)} points with a NaN or infinite x, y or z",
            NonFinitePointsWarning,
            stacklevel=3,
        )
        points = points[finite]
    return np.ascontiguousarray(points, dtype=np.float32), dropped
