"""Pose-file formats: KITTI (12 or 13 columns) and TUM.

* **KITTI**: one pose per line, the 12 numbers of the row-major 3x4 ``[R | t]``
  (``r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz``). A common variant (e.g.
  the estimates of kitti-odom-eval) has **13** columns: a frame index first,
  then the 12 numbers; its frame indices say which frames the rows belong to,
  and frames may be missing.
* **TUM**: ``timestamp tx ty tz qx qy qz qw`` per line (quaternion scalar
  **last**, as in the TUM RGB-D benchmark); ``#`` lines are comments.

A pose maps the points of its frame into the world: ``p_w = R p + t``.
Blank lines and lines starting with ``#`` are skipped in both formats. Every
content error is a ``ValueError`` that names the file and the line.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from ._base import quat_wxyz_to_matrix

__all__ = ["read_kitti_poses", "read_tum_poses", "write_kitti_poses", "write_tum_poses"]


def _rows(path: str | os.PathLike[str]) -> list[tuple[int, list[float]]]:
    """(line number, numbers) of every non-blank, non-comment line."""
    out = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            try:
                out.append((lineno, [float(tok) for tok in s.replace(",", " ").split()]))
            except ValueError:
                raise ValueError(f"{os.fspath(path)}: line {lineno}: not a list of numbers: {s[:80]!r}") from None
    return out


def read_kitti_pose_file(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """(poses (N, 4, 4), frame indices (N,) for the 13-column variant, else None)."""
    name = os.fspath(path)
    rows = _rows(path)
    if not rows:
        return np.zeros((0, 4, 4)), None
    ncols = len(rows[0][1])
    if ncols not in (12, 13):
        raise ValueError(
            f"{name}: line {rows[0][0]}: expected 12 numbers per row (row-major 3x4 [R|t]), "
            f"or 13 with a frame index first; got {ncols}"
        )
    for lineno, values in rows:
        if len(values) != ncols:
            raise ValueError(
                f"{name}: line {lineno}: expected {ncols} numbers like the first row, got {len(values)} "
                "(truncated or malformed row)"
            )
    data = np.array([v for _, v in rows], dtype=np.float64)
    frames = None
    if ncols == 13:
        f = data[:, 0]
        if not np.all(np.isfinite(f)) or np.any(f != np.round(f)) or np.any(f < 0):
            bad = int(np.flatnonzero(~np.isfinite(f) | (f != np.round(f)) | (f < 0))[0])
            raise ValueError(f"{name}: line {rows[bad][0]}: the frame index {f[bad]!r} is not a non-negative integer")
        frames = f.astype(np.int64)
        if np.any(np.diff(frames) <= 0):
            bad = int(np.flatnonzero(np.diff(frames) <= 0)[0]) + 1
            raise ValueError(
                f"{name}: line {rows[bad][0]}: frame indices must increase strictly ({frames[bad - 1]} then {frames[bad]})"
            )
        data = data[:, 1:]
    if not np.all(np.isfinite(data)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(data), axis=1))[0])
        raise ValueError(f"{name}: line {rows[bad][0]}: non-finite pose value")
    poses = np.zeros((len(data), 4, 4))
    poses[:, :3, :] = data.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses, frames


def read_kitti_poses(
    path: str | os.PathLike[str], *, return_frames: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Read a KITTI pose file into ``(N, 4, 4)`` float64 poses.

    Args:
        path: the text file (12 numbers per row, or 13 with a frame index first).
        return_frames: also return the ``(N,)`` int64 frame index of every row:
            the file's first column for the 13-column variant, ``0 .. N-1`` for
            the 12-column one.

    Returns:
        ``poses`` or ``(poses, frames)``. Rows keep the file's order.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a row whose count differs from 12/13 or from the first
            row's (a truncated row), a non-number, a non-finite value, a frame
            index that is not a non-negative integer or does not increase.
    """
    poses, frames = read_kitti_pose_file(path)
    if not return_frames:
        return poses
    return poses, (np.arange(len(poses), dtype=np.int64) if frames is None else frames)


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same float64


def write_kitti_poses(
    path: str | os.PathLike[str], poses: np.ndarray, frames: Sequence[int] | np.ndarray | None = None
) -> None:
    """Write ``(N, 4, 4)`` (or ``(N, 3, 4)``) poses as a KITTI pose file.

    Numbers are written with Python's shortest round-trip repr, so
    :func:`read_kitti_poses` gives back the same float64 values. With
    ``frames`` the 13-column variant is written (frame index first).
    """
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses: expected shape (N, 4, 4) or (N, 3, 4), got {P.shape}")
    rows = P[:, :3, :].reshape(len(P), 12)
    if frames is not None:
        fr = np.asarray(frames)
        if fr.shape != (len(P),) or not np.issubdtype(fr.dtype, np.integer):
            raise ValueError(f"frames: expected ({len(P)},) integers, got shape {fr.shape} dtype {fr.dtype}")
    with open(path, "w", encoding="utf-8") as f:
        for i, row in enumerate(rows):
            head = f"{int(frames[i])} " if frames is not None else ""
            f.write(head + " ".join(_fmt(x) for x in row) + "\n")


def read_tum_poses(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: ``timestamp tx ty tz qx qy qz qw`` per line.

    Returns:
        ``(timestamps (N,) float64, poses (N, 4, 4) float64)``. Quaternions are
        normalised; the file's scalar-last order is converted.

    Raises:
        ValueError: a row without exactly 8 numbers, a zero or non-finite
            quaternion, a non-finite value.
    """
    name = os.fspath(path)
    rows = _rows(path)
    stamps = np.zeros(len(rows))
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for k, (lineno, v) in enumerate(rows):
        if len(v) != 8:
            raise ValueError(f"{name}: line {lineno}: expected 8 numbers (timestamp tx ty tz qx qy qz qw), got {len(v)}")
        if not all(np.isfinite(v)):
            raise ValueError(f"{name}: line {lineno}: non-finite value")
        stamps[k] = v[0]
        poses[k, :3, 3] = v[1:4]
        qx, qy, qz, qw = v[4:8]
        poses[k, :3, :3] = quat_wxyz_to_matrix((qw, qx, qy, qz), what=f"{name}: line {lineno}: quaternion")
    return stamps, poses


def _matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def write_tum_poses(path: str | os.PathLike[str], timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Write a TUM trajectory (``timestamp tx ty tz qx qy qz qw``; round-trip repr numbers)."""
    P = np.asarray(poses, dtype=np.float64)
    ts = np.asarray(timestamps, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected shape (N, 4, 4), got {P.shape}")
    if ts.shape != (len(P),):
        raise ValueError(f"timestamps: expected shape ({len(P)},), got {ts.shape}")
    with open(path, "w", encoding="utf-8") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, T in zip(ts, P):
            w, x, y, z = _matrix_to_quat_wxyz(T[:3, :3])
            f.write(" ".join(_fmt(a) for a in (t, *T[:3, 3], x, y, z, w)) + "\n")
