"""Raw float32 scan files: KITTI ``.bin`` (4 channels) and nuScenes ``.pcd.bin`` (5 channels)."""

from __future__ import annotations

import os

import numpy as np

from ._columns import Decoded
from .errors import PointFileError, TruncatedFileError

__all__ = ["KITTI_NAMES", "NUSCENES_NAMES", "read_bin", "write_bin"]

KITTI_NAMES: tuple[str, ...] = ("x", "y", "z", "intensity")
NUSCENES_NAMES: tuple[str, ...] = ("x", "y", "z", "intensity", "ring")


def read_bin(path: str, names: tuple[str, ...]) -> Decoded:
    """Read headerless little-endian float32 records of ``len(names)`` values.

    Returns (N, C) float32 with C = ``len(names)``. An empty file gives (0, C).

    Raises:
        TruncatedFileError: the size is not a multiple of ``4 * C`` bytes; the
            message gives the size the last complete record would need.
    """
    record = 4 * len(names)
    size = os.path.getsize(path)
    if size % record:
        raise TruncatedFileError(
            path,
            expected_bytes=(size // record + 1) * record,
            actual_bytes=size,
            detail=f"size must be a multiple of {record} bytes: {len(names)} float32 per point "
            f"({', '.join(names)}); {size % record} trailing bytes",
        )
    points = np.fromfile(path, dtype="<f4").reshape(-1, len(names))
    return Decoded(points.astype(np.float32, copy=False), names, "binary")


def write_bin(path: str, points: np.ndarray, expected: tuple[str, ...]) -> None:
    """Write (N, C) points as little-endian float32 records; C must be ``len(expected)``."""
    if points.shape[1] != len(expected):
        raise PointFileError(
            f"{path}: this format stores exactly {len(expected)} channels ({', '.join(expected)}), "
            f"got {points.shape[1]}"
        )
    np.ascontiguousarray(points, dtype="<f4").tofile(path)
