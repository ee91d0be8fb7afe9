"""Any folder of point files, with optional KITTI or TUM poses."""

from __future__ import annotations

import os
from typing import Literal

import numpy as np

from ..io import SUPPORTED_EXTENSIONS, read_points
from ..io._extensions import extension_of
from ._base import SequenceDataset, as_path
from .poses import read_kitti_pose_file, read_tum_poses

__all__ = ["GenericFolder"]


class GenericFolder(SequenceDataset):
    """The point files of a folder (any :data:`lidarreg.data.io.SUPPORTED_EXTENSIONS`), sorted by name.

    Poses are optional:

    * ``pose_format="kitti"``, 12 columns: one row per file, in the sorted
      order; the counts must be equal.
    * ``pose_format="kitti"``, 13 columns (frame index first): the row with
      frame index ``k`` belongs to the ``k``-th file of the sorted list
      (0-based). Files without a row get ``pose=None``; an index ``>=`` the
      number of files is an error.
    * ``pose_format="tum"`` (``timestamp tx ty tz qx qy qz qw``): one row per
      file, in the sorted order; the counts must be equal, and the TUM
      timestamps become the scans' timestamps.

    ``poses`` may also be an ``(N, 4, 4)`` array (one per file). Poses map a
    file's points into the trajectory's world; the points are returned as the
    files store them (their sensor frame, presumably).

    Args:
        root: the folder (not searched recursively).
        poses: ``None``, a pose file, or an ``(N, 4, 4)`` array.
        pose_format: ``"kitti"`` or ``"tum"`` (for a pose file).

    Raises:
        FileNotFoundError: no such folder.
        ValueError: pose and file counts differ (both counts in the message),
            a frame index beyond the files, malformed pose files.
    """

    frame = "sensor"

    def __init__(
        self,
        root: str | os.PathLike[str],
        poses: str | os.PathLike[str] | np.ndarray | None = None,
        pose_format: Literal["kitti", "tum"] = "kitti",
    ) -> None:
        root = as_path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"GenericFolder: {root} is not a folder")
        if pose_format not in ("kitti", "tum"):
            raise ValueError(f"pose_format: expected 'kitti' or 'tum', got {pose_format!r}")
        paths = sorted(
            (p for p in root.iterdir() if p.is_file() and extension_of(p) in SUPPORTED_EXTENSIONS),
            key=lambda p: p.name,
        )
        self.root = root
        n = len(paths)
        P = None
        times = None
        if isinstance(poses, np.ndarray):
            P = np.asarray(poses, dtype=np.float64)
            if P.ndim != 3 or P.shape[1:] != (4, 4):
                raise ValueError(f"poses: expected an (N, 4, 4) array, got shape {P.shape}")
            if len(P) != n:
                raise ValueError(f"GenericFolder: {len(P)} poses given but {root} has {n} point files")
        elif poses is not None:
            pose_path = os.fspath(poses)
            if pose_format == "tum":
                times, P = read_tum_poses(pose_path)
                if len(P) != n:
                    raise ValueError(f"GenericFolder: {pose_path} has {len(P)} poses but {root} has {n} point files")
            else:
                rows, frames = read_kitti_pose_file(pose_path)
                if frames is None:
                    if len(rows) != n:
                        raise ValueError(f"GenericFolder: {pose_path} has {len(rows)} poses but {root} has {n} point files")
                    P = rows
                else:
                    if len(frames) and frames[-1] >= n:
                        raise ValueError(
                            f"GenericFolder: {pose_path} has a pose for frame {int(frames[-1])} but {root} has only "
                            f"{n} point files (frames 0 .. {n - 1})"
                        )
                    P = np.full((n, 4, 4), np.nan)
                    P[frames] = rows
        self._init_common(paths, P, times)

    def _read(self, index: int) -> tuple[np.ndarray, tuple[str, ...]]:
        points, info = read_points(self.paths[index], with_info=True)
        return points, info.names
