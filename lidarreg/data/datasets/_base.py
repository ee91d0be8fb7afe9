"""The pieces every sequence dataset shares: the ``Scan`` record, the lazy base class, SE(3) helpers."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import overload

import numpy as np

__all__ = ["Scan", "SequenceDataset"]


@dataclass(frozen=True, eq=False)
class Scan:
    """One LiDAR scan of a sequence dataset.

    Attributes:
        points: ``(N, C)`` float32, x, y, z in columns 0..2, in the frame the
            dataset documents (the LiDAR frame unless a ``frame=`` option says otherwise).
        names: the ``C`` channel names (``("x", "y", "z", "intensity", ...)``).
        pose: ``(4, 4)`` float64 pose of that frame in the dataset's world
            (maps the scan's points into the world: ``p_w = R p + t``), or
            ``None`` when the dataset has no pose for this scan.
        timestamp: seconds (float64) in the dataset's clock, or ``None``.
        index: position of the scan in the dataset (``0 .. len - 1``).
        path: the point file.
    """

    points: np.ndarray
    names: tuple[str, ...]
    pose: np.ndarray | None
    timestamp: float | None
    index: int
    path: Path


class SequenceDataset(Sequence):
    """A lazily read sequence of :class:`Scan`: ``len(ds)``, ``ds[i]``, ``for scan in ds``.

    Nothing but the file list, the poses and the timestamps is read up front;
    ``ds[i]`` reads scan ``i`` from disk. Subclasses set, in ``__init__``:

    * ``paths``: tuple of point files, one per scan;
    * ``poses``: ``(N, 4, 4)`` float64 or ``None`` (no poses at all); a scan
      without a pose has a NaN matrix here and ``Scan.pose is None``;
    * ``timestamps``: ``(N,)`` float64 seconds or ``None``;
    * ``segment_ids``: ``(N,)`` int64; scans with different ids belong to
      different recordings (scenes, logs) whose worlds are unrelated, and the
      pair protocols of :mod:`lidarreg.data.pairs` never pair across them;
    * ``segment_names``: one name per segment id.
    """

    paths: tuple[Path, ...]
    poses: np.ndarray | None
    timestamps: np.ndarray | None
    segment_ids: np.ndarray
    segment_names: tuple[str, ...]

    def _init_common(
        self,
        paths: Sequence[Path],
        poses: np.ndarray | None,
        timestamps: np.ndarray | None,
        segment_ids: np.ndarray | None = None,
        segment_names: Sequence[str] = ("0",),
    ) -> None:
        self.paths = tuple(Path(p) for p in paths)
        n = len(self.paths)
        if poses is not None:
            poses = np.asarray(poses, dtype=np.float64)
            if poses.shape != (n, 4, 4):
                raise ValueError(f"poses: expected shape ({n}, 4, 4), got {poses.shape}")
            poses.setflags(write=False)
        self.poses = poses
        if timestamps is not None:
            timestamps = np.asarray(timestamps, dtype=np.float64)
            if timestamps.shape != (n,):
                raise ValueError(f"timestamps: expected shape ({n},), got {timestamps.shape}")
            timestamps.setflags(write=False)
        self.timestamps = timestamps
        ids = np.zeros(n, dtype=np.int64) if segment_ids is None else np.asarray(segment_ids, dtype=np.int64)
        ids.setflags(write=False)
        self.segment_ids = ids
        self.segment_names = tuple(segment_names)

    # -- subclasses -------------------------------------------------------------------------
    def _read(self, index: int) -> tuple[np.ndarray, tuple[str, ...]]:
        """Read the points of scan ``index``: ``(N, C)`` float32 and the channel names."""
        raise NotImplementedError

    # -- sequence protocol ------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.paths)

    @overload
    def __getitem__(self, index: int) -> Scan: ...
    @overload
    def __getitem__(self, index: slice) -> list[Scan]: ...

    def __getitem__(self, index: int | slice) -> Scan | list[Scan]:
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"index: expected an int or a slice, got {type(index).__name__}")
        n = len(self)
        i = int(index) + n if index < 0 else int(index)
        if not 0 <= i < n:
            raise IndexError(f"index {index} out of range for a dataset of {n} scans")
        points, names = self._read(i)
        return Scan(
            points=points,
            names=tuple(names),
            pose=self.pose(i),
            timestamp=None if self.timestamps is None else float(self.timestamps[i]),
            index=i,
            path=self.paths[i],
        )

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self[i]

    def pose(self, index: int) -> np.ndarray | None:
        """The ``(4, 4)`` pose of scan ``index`` (a copy), or ``None``; reads no points."""
        if self.poses is None:
            return None
        p = self.poses[index]
        return None if not np.all(np.isfinite(p)) else p.copy()

    def __repr__(self) -> str:
        has = "with poses" if self.poses is not None else "no poses"
        return f"{type(self).__name__}({len(self)} scans, {len(self.segment_names)} segment(s), {has})"


# -- SE(3) helpers (float64 numpy) --------------------------------------------------------------


def quat_wxyz_to_matrix(q: Sequence[float] | np.ndarray, *, what: str = "quaternion") -> np.ndarray:
    """(3, 3) rotation of a (w, x, y, z) quaternion; normalised first (must be finite and non-zero)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"{what}: expected 4 numbers (w, x, y, z), got shape {q.shape}")
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"{what}: not a valid quaternion: {q.tolist()}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def se3(R: np.ndarray, t: Sequence[float] | np.ndarray) -> np.ndarray:
    """The (4, 4) matrix [[R, t], [0, 1]]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (..., 4, 4) transform (uses R^T, exact for rotations)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_xyz(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to the x, y, z columns of (N, C) points (float64 math, dtype kept)."""
    out = points.copy()
    xyz = points[:, :3].astype(np.float64)
    out[:, :3] = (xyz @ T[:3, :3].T + T[:3, 3]).astype(points.dtype)
    return out


def as_path(path: str | os.PathLike[str]) -> Path:
    return Path(os.fspath(path))
