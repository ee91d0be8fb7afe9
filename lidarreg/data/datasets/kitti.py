"""KITTI odometry: ``sequences/XX/velodyne/*.bin`` with the ground-truth poses converted to the LiDAR frame."""

from __future__ import annotations

import os

import numpy as np

from ..io import read_points
from ._base import SequenceDataset, as_path, se3_inverse
from .poses import read_kitti_poses

__all__ = ["KITTIOdometry", "read_kitti_calib"]


def read_kitti_calib(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read a KITTI ``calib.txt`` (``NAME: numbers`` per line) into ``{name: float64 array}``.

    ``P0 .. P3`` are (3, 4) projection matrices; ``Tr`` (or ``Tr_velo_to_cam``)
    is returned as a (4, 4) rigid transform from the velodyne to the camera-0
    frame (``p_cam = Tr p_velo``). Other entries are returned flat.

    Raises:
        ValueError: a line without ``:``, a non-number, or a ``Tr`` / ``P*``
            line without 12 numbers.
    """
    name = os.fspath(path)
    out: dict[str, np.ndarray] = {}
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            s = line.strip()
            if not s:
                continue
            key, sep, rest = s.partition(":")
            if not sep:
                raise ValueError(f"{name}: line {lineno}: expected 'NAME: numbers', got {s[:60]!r}")
            try:
                values = np.array([float(t) for t in rest.split()], dtype=np.float64)
            except ValueError:
                raise ValueError(f"{name}: line {lineno}: {key}: not a list of numbers") from None
            key = key.strip()
            if key in ("Tr", "Tr_velo_to_cam") or (key.startswith("P") and key[1:].isdigit()):
                if values.size != 12:
                    raise ValueError(f"{name}: line {lineno}: {key}: expected 12 numbers (3x4 row-major), got {values.size}")
                m = values.reshape(3, 4)
                if key.startswith("Tr"):
                    T = np.eye(4)
                    T[:3] = m
                    out["Tr"] = T
                    continue
                values = m
            out[key] = values
    return out


class KITTIOdometry(SequenceDataset):
    """One KITTI odometry sequence, read lazily; poses in the **LiDAR frame**.

    Layouts:

    * ``KITTIOdometry(root, 9)`` (or ``"09"``): the official layout,
      ``root/sequences/09/velodyne/*.bin``, ``root/sequences/09/calib.txt``,
      optional ``root/sequences/09/times.txt`` and ``root/poses/09.txt``
      (ground truth exists for sequences 00-10 only; without the file the
      scans have ``pose=None``).
    * ``KITTIOdometry(folder)`` (``sequence=None``): a flat folder,
      ``folder/velodyne/*.bin``, ``folder/calib.txt``, optional
      ``folder/poses.txt`` and ``folder/times.txt`` (what the simulator writes).

    Poses: the KITTI pose files give the pose of the left grey camera (cam 0)
    in the world of the first camera frame. With ``Tr`` from ``calib.txt``
    (velodyne -> camera 0, ``p_cam = Tr p_velo``) the LiDAR pose is
    ``P_lidar = Tr^-1 . P_cam . Tr``: it maps the points of scan i into the
    LiDAR frame of scan 0 (``P_lidar[0] = I`` for the official files).
    ``camera_poses`` keeps the file's values and ``Tr`` the calibration.

    Points: ``(N, 4)`` float32 x, y, z, intensity in the LiDAR frame.
    Timestamps: ``times.txt`` seconds when present, else ``None``.

    Raises:
        FileNotFoundError: no velodyne folder; poses but no ``calib.txt``.
        ValueError: the number of pose rows differs from the number of scans
            (both counts in the message); malformed pose or calibration files.
    """

    #: the frame of the points and poses
    frame = "lidar"

    def __init__(self, root: str | os.PathLike[str], sequence: int | str | None = None) -> None:
        root = as_path(root)
        if sequence is None:
            seq_dir, poses_path, self.sequence = root, root / "poses.txt", None
        else:
            seq = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
            seq_dir, poses_path, self.sequence = root / "sequences" / seq, root / "poses" / f"{seq}.txt", seq
        velo = seq_dir / "velodyne"
        if not velo.is_dir():
            raise FileNotFoundError(f"KITTI: no velodyne folder at {velo}")
        paths = sorted(velo.glob("*.bin"))
        self.root = root
        self.Tr: np.ndarray | None = None
        calib_path = seq_dir / "calib.txt"
        if calib_path.exists():
            calib = read_kitti_calib(calib_path)
            self.Tr = calib.get("Tr")
        self.camera_poses: np.ndarray | None = None
        lidar_poses = None
        if poses_path.exists():
            cam, frames = read_kitti_poses(poses_path, return_frames=True)
            if len(cam) != len(paths):
                raise ValueError(
                    f"KITTI: {poses_path} has {len(cam)} poses but {velo} has {len(paths)} scans"
                )
            if not np.array_equal(frames, np.arange(len(cam))):
                raise ValueError(f"KITTI: {poses_path}: frame indices must be 0 .. {len(cam) - 1}")
            if self.Tr is None:
                raise FileNotFoundError(
                    f"KITTI: {poses_path} gives camera-0 poses but {calib_path} (with its 'Tr:' line) is missing, "
                    "so they cannot be converted to the LiDAR frame"
                )
            self.camera_poses = cam
            lidar_poses = se3_inverse(self.Tr) @ cam @ self.Tr
        times = None
        times_path = seq_dir / "times.txt"
        if times_path.exists():
            times = np.loadtxt(times_path, dtype=np.float64, ndmin=1)
            if times.shape != (len(paths),):
                raise ValueError(f"KITTI: {times_path} has {times.size} timestamps but {velo} has {len(paths)} scans")
        self._init_common(paths, lidar_poses, times, segment_names=(self.sequence or str(root.name),))

    def _read(self, index: int) -> tuple[np.ndarray, tuple[str, ...]]:
        points, info = read_points(self.paths[index], with_info=True)
        return points, info.names
