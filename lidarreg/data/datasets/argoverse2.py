"""Argoverse 2 (sensor / lidar datasets): sweeps of ``<split>/<log_id>/sensors/lidar/*.feather``."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..io import read_points
from ._base import SequenceDataset, as_path, quat_wxyz_to_matrix, se3, se3_inverse, transform_xyz

__all__ = ["Argoverse2"]


def _read_table(path: Path) -> dict[str, list[Any]]:
    try:
        import pyarrow.feather as feather
    except ImportError as exc:
        raise ImportError(
            "Argoverse 2 pose and calibration tables need pyarrow: pip install pyarrow (or pip install 'lidarreg[io]')"
        ) from exc
    if not path.exists():
        raise FileNotFoundError(f"Argoverse 2: {path} not found")
    return feather.read_table(path, memory_map=False).to_pydict()


def _columns(table: dict[str, list[Any]], path: Path, names: tuple[str, ...]) -> list[np.ndarray]:
    missing = [n for n in names if n not in table]
    if missing:
        raise ValueError(f"Argoverse 2: {path}: missing columns {missing} (has {sorted(table)})")
    return [np.asarray(table[n]) for n in names]


_SE3_COLUMNS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


def _se3_rows(cols: list[np.ndarray], what: str) -> np.ndarray:
    qw, qx, qy, qz, tx, ty, tz = (c.astype(np.float64) for c in cols)
    out = np.zeros((len(qw), 4, 4))
    for i in range(len(qw)):
        out[i] = se3(quat_wxyz_to_matrix((qw[i], qx[i], qy[i], qz[i]), what=f"{what} row {i}"), (tx[i], ty[i], tz[i]))
    return out


class Argoverse2(SequenceDataset):
    """Argoverse 2 LiDAR sweeps of one split, one segment per log, read lazily.

    Layout: ``root/<split>/<log_id>/sensors/lidar/<timestamp_ns>.feather``,
    ``root/<split>/<log_id>/city_SE3_egovehicle.feather`` (timestamp_ns, qw,
    qx, qy, qz, tx_m, ty_m, tz_m) and
    ``root/<split>/<log_id>/calibration/egovehicle_SE3_sensor.feather``.

    The sweep files hold both stacked lidars' points in the **ego-vehicle**
    frame at the sweep's timestamp. With ``frame="lidar"`` (default) the points
    are moved into the frame of ``sensor`` (``up_lidar``) and the poses are
    ``city_SE3_ego(t) . ego_SE3_up_lidar``; with ``frame="ego"`` the points stay
    in the ego frame and the poses are ``city_SE3_ego(t)``. Poses are in the
    log's city frame (maps a sweep's points into it).

    The ego pose of a sweep is the one whose ``timestamp_ns`` equals the
    sweep's (the file name); the nearest one is taken, and if it is further
    than ``pose_tolerance_ns`` away a ``ValueError`` names the log, the sweep
    and the gap.

    Args:
        root: the dataset folder holding ``<split>/``.
        split: ``"train"``, ``"val"``, ``"test"``, or any folder name under ``root``.
        log_ids: only these logs (default: every log folder, sorted by name).
        frame: ``"lidar"`` or ``"ego"``, see above.
        sensor: the calibration row that defines the LiDAR frame.
        pose_tolerance_ns: largest accepted |sweep - pose| timestamp gap (1 ms).

    Points: ``(N, 6)`` float32 x, y, z, intensity, laser_number, offset_ns.
    Timestamps: seconds (float64; exact integers in ``timestamps_ns``).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str,
        *,
        log_ids: Iterable[str] | None = None,
        frame: Literal["lidar", "ego"] = "lidar",
        sensor: str = "up_lidar",
        pose_tolerance_ns: int = 1_000_000,
    ) -> None:
        if frame not in ("lidar", "ego"):
            raise ValueError(f"frame: expected 'lidar' or 'ego', got {frame!r}")
        base = as_path(root) / split
        if not base.is_dir():
            raise FileNotFoundError(f"Argoverse 2: split folder {base} not found")
        logs = sorted(p.name for p in base.iterdir() if (p / "sensors" / "lidar").is_dir())
        if log_ids is not None:
            wanted = list(log_ids)
            missing = [w for w in wanted if w not in logs]
            if missing:
                raise ValueError(f"Argoverse 2: logs {missing} not found under {base}")
            logs = sorted(wanted)
        if not logs:
            raise FileNotFoundError(f"Argoverse 2: no log with sensors/lidar/ under {base}")
        self.root = as_path(root)
        self.split = split
        self.frame = frame
        self.sensor = sensor
        paths: list[Path] = []
        stamps: list[int] = []
        seg: list[int] = []
        poses: list[np.ndarray] = []
        self._ego_to_sensor: list[np.ndarray] = []  # per segment: sensor_SE3_ego (moves ego points to the sensor frame)
        for k, log in enumerate(logs):
            log_dir = base / log
            files = sorted((log_dir / "sensors" / "lidar").glob("*.feather"), key=lambda p: p.name)
            try:
                ts = [int(p.stem) for p in files]
            except ValueError:
                raise ValueError(
                    f"Argoverse 2: {log_dir / 'sensors' / 'lidar'}: sweep files must be named <timestamp_ns>.feather"
                ) from None
            order = np.argsort(ts, kind="stable")
            files = [files[i] for i in order]
            ts = [ts[i] for i in order]
            pose_path = log_dir / "city_SE3_egovehicle.feather"
            table = _read_table(pose_path)
            (pose_ts,) = _columns(table, pose_path, ("timestamp_ns",))
            pose_ts = pose_ts.astype(np.int64)
            city_ego = _se3_rows(_columns(table, pose_path, _SE3_COLUMNS), str(pose_path))
            by_time = np.argsort(pose_ts, kind="stable")
            pose_ts, city_ego = pose_ts[by_time], city_ego[by_time]
            if frame == "lidar":
                calib_path = log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
                calib = _read_table(calib_path)
                (names,) = _columns(calib, calib_path, ("sensor_name",))
                hits = np.flatnonzero(names == sensor)
                if hits.size != 1:
                    raise ValueError(
                        f"Argoverse 2: {calib_path}: expected one {sensor!r} row, found {hits.size} "
                        f"(sensors: {names.tolist()})"
                    )
                cols = [c[hits] for c in _columns(calib, calib_path, _SE3_COLUMNS)]
                ego_sensor = _se3_rows(cols, str(calib_path))[0]
            else:
                ego_sensor = np.eye(4)
            self._ego_to_sensor.append(se3_inverse(ego_sensor))
            for f, t in zip(files, ts):
                j = _nearest(pose_ts, t)
                if j < 0 or abs(int(pose_ts[j]) - t) > pose_tolerance_ns:
                    gap = "no poses" if j < 0 else f"nearest pose at {int(pose_ts[j])} ns, {abs(int(pose_ts[j]) - t)} ns away"
                    raise ValueError(
                        f"Argoverse 2: log {log}: sweep {t} has no ego pose within {pose_tolerance_ns} ns ({gap}) "
                        f"in {pose_path}"
                    )
                paths.append(f)
                stamps.append(t)
                seg.append(k)
                poses.append(city_ego[j] @ ego_sensor)
        self.log_ids = tuple(logs)
        self.timestamps_ns = np.array(stamps, dtype=np.int64)
        self._init_common(
            paths,
            np.array(poses).reshape(-1, 4, 4),
            self.timestamps_ns.astype(np.float64) * 1e-9,
            segment_ids=np.array(seg, dtype=np.int64),
            segment_names=logs,
        )

    def _read(self, index: int) -> tuple[np.ndarray, tuple[str, ...]]:
        points, info = read_points(self.paths[index], with_info=True)
        if self.frame == "lidar":
            points = transform_xyz(points, self._ego_to_sensor[int(self.segment_ids[index])])
        return points, info.names


def _nearest(sorted_ts: np.ndarray, t: int) -> int:
    """Index of the timestamp of ``sorted_ts`` nearest ``t`` (-1 if empty)."""
    if sorted_ts.size == 0:
        return -1
    i = int(np.searchsorted(sorted_ts, t))
    cands = [c for c in (i - 1, i) if 0 <= c < sorted_ts.size]
    return min(cands, key=lambda c: abs(int(sorted_ts[c]) - t))
