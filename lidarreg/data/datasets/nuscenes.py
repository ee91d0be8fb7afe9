"""nuScenes LIDAR_TOP keyframes and sweeps from the JSON tables, without nuscenes-devkit."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..io import read_points
from ._base import SequenceDataset, as_path, quat_wxyz_to_matrix, se3

__all__ = ["NUSCENES_MINI_SPLITS", "NuScenes"]

#: The two splits of v1.0-mini (nuscenes-devkit ``splits.py``: ``mini_train``, ``mini_val``).
NUSCENES_MINI_SPLITS: dict[str, tuple[str, ...]] = {
    "mini_train": (
        "scene-0061", "scene-0553", "scene-0655", "scene-0757",
        "scene-0796", "scene-1077", "scene-1094", "scene-1100",
    ),
    "mini_val": ("scene-0103", "scene-0916"),
}  # fmt: skip

_REQUIRED = ("sample_data", "ego_pose", "calibrated_sensor", "sensor")


def _load_table(folder: Path, name: str, *, required: bool = True) -> list[dict[str, Any]] | None:
    path = folder / f"{name}.json"
    if not path.exists():
        if required:
            raise FileNotFoundError(f"nuScenes: table {path} not found (needed: {', '.join(_REQUIRED)})")
        return None
    with open(path, encoding="utf-8") as f:
        try:
            table = json.load(f)
        except json.JSONDecodeError as exc:
            raise ValueError(f"nuScenes: {path} is not valid JSON: {exc}") from None
    if not isinstance(table, list):
        raise ValueError(f"nuScenes: {path}: expected a JSON list of records, got {type(table).__name__}")
    return table


def _pose(rec: dict[str, Any], what: str) -> np.ndarray:
    try:
        R = quat_wxyz_to_matrix(rec["rotation"], what=f"{what} rotation")
        t = np.asarray(rec["translation"], dtype=np.float64)
    except KeyError as exc:
        raise ValueError(f"nuScenes: {what}: missing field {exc}") from None
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"nuScenes: {what}: translation must be 3 finite numbers, got {rec['translation']!r}")
    return se3(R, t)


class NuScenes(SequenceDataset):
    """nuScenes LiDAR scans (keyframes and sweeps) with their LiDAR poses, read lazily.

    Reads the tables of ``root/<version>/``: ``sample_data.json``,
    ``ego_pose.json``, ``calibrated_sensor.json``, ``sensor.json`` and, when
    present, ``sample.json`` + ``scene.json`` (scene names, splits). The point
    files are ``root/<filename>`` (``samples/LIDAR_TOP/*.pcd.bin`` keyframes,
    ``sweeps/LIDAR_TOP/*.pcd.bin`` sweeps).

    Poses: ``P = ego_pose . calibrated_sensor`` (quaternions w, x, y, z): the
    pose of the LiDAR in nuScenes' global (map) frame of the scene's log; it
    maps the scan's points (LiDAR frame) into that frame.

    Order and segments: one segment per scene, scenes sorted by name, scans
    of a scene by timestamp. Without ``scene.json``/``sample.json`` the
    segments are the ``prev``/``next`` chains of ``sample_data`` (one per
    scene), named by their first token. Scans of different segments are never
    paired by :mod:`lidarreg.data.pairs`.

    Args:
        root: the dataset folder (holding ``samples/``, ``sweeps/``, ``<version>/``).
        version: the table folder, e.g. ``"v1.0-mini"``, ``"v1.0-trainval"``.
        split: ``None`` (every scene), ``"mini_train"`` / ``"mini_val"``
            (:data:`NUSCENES_MINI_SPLITS`), one scene name, or an iterable of
            scene names (for the trainval splits pass the lists of
            ``nuscenes.utils.splits``). Needs ``scene.json``.
        channel: the sensor channel (``"LIDAR_TOP"``).
        keyframes_only: keep only the keyframes (``is_key_frame``), not the sweeps.

    Points: ``(N, 5)`` float32 x, y, z, intensity, ring in the LiDAR frame.
    Timestamps: seconds (the tables' microseconds are in ``timestamps_us``).
    """

    frame = "lidar"

    def __init__(
        self,
        root: str | os.PathLike[str],
        version: str = "v1.0-mini",
        split: str | Iterable[str] | None = None,
        *,
        channel: str = "LIDAR_TOP",
        keyframes_only: bool = False,
    ) -> None:
        root = as_path(root)
        tables = root / version
        if not tables.is_dir():
            raise FileNotFoundError(f"nuScenes: table folder {tables} not found")
        sample_data = _load_table(tables, "sample_data")
        ego = {r["token"]: r for r in _load_table(tables, "ego_pose")}
        calib = {r["token"]: r for r in _load_table(tables, "calibrated_sensor")}
        sensors = [r for r in _load_table(tables, "sensor") if r.get("channel") == channel]
        if not sensors:
            raise ValueError(f"nuScenes: sensor.json has no channel {channel!r}")
        sensor_tokens = {r["token"] for r in sensors}
        calib_tokens = {t for t, r in calib.items() if r.get("sensor_token") in sensor_tokens}
        records = [r for r in sample_data if r.get("calibrated_sensor_token") in calib_tokens]
        samples = _load_table(tables, "sample", required=False)
        scenes = _load_table(tables, "scene", required=False)
        # segment key of every record, and the segment names
        if samples is not None and scenes is not None:
            scene_of_sample = {s["token"]: s["scene_token"] for s in samples}
            scene_name = {s["token"]: s["name"] for s in scenes}
            key_of = {}
            for r in records:
                st = scene_of_sample.get(r.get("sample_token"))
                if st is None or st not in scene_name:
                    raise ValueError(f"nuScenes: sample_data {r['token']}: its sample/scene is not in the tables")
                key_of[r["token"]] = scene_name[st]
        else:
            if split is not None:
                raise FileNotFoundError(f"nuScenes: split={split!r} needs {tables / 'scene.json'} and sample.json")
            key_of = _chains(records)
        if keyframes_only:
            records = [r for r in records if r.get("is_key_frame")]

        if split is not None:
            if isinstance(split, str):
                wanted = set(NUSCENES_MINI_SPLITS.get(split, (split,)))
            else:
                wanted = set(split)
            present = set(key_of.values())
            missing = sorted(wanted - present)
            if missing:
                raise ValueError(
                    f"nuScenes: split {split!r}: scenes {missing[:5]}{' ...' if len(missing) > 5 else ''} have no "
                    f"{channel} data in {tables} (known splits: {sorted(NUSCENES_MINI_SPLITS)}, or pass scene names)"
                )
            records = [r for r in records if key_of[r["token"]] in wanted]

        first_time: dict[str, int] = {}
        for r in records:
            k = key_of[r["token"]]
            first_time[k] = min(first_time.get(k, r["timestamp"]), r["timestamp"])
        by_name = samples is not None and scenes is not None
        names = sorted(first_time, key=(lambda k: k) if by_name else (lambda k: (first_time[k], k)))
        seg_index = {k: i for i, k in enumerate(names)}
        records.sort(key=lambda r: (seg_index[key_of[r["token"]]], r["timestamp"], r["token"]))

        poses = np.zeros((len(records), 4, 4))
        for i, r in enumerate(records):
            e = ego.get(r.get("ego_pose_token"))
            c = calib.get(r.get("calibrated_sensor_token"))
            if e is None:
                raise ValueError(f"nuScenes: sample_data {r['token']}: ego_pose {r.get('ego_pose_token')!r} not found")
            if c is None:  # cannot happen for the filtered records, kept for a clear message
                raise ValueError(f"nuScenes: sample_data {r['token']}: calibrated_sensor not found")
            poses[i] = _pose(e, f"ego_pose {e['token']}") @ _pose(c, f"calibrated_sensor {c['token']}")
        self.root = root
        self.version = version
        self.channel = channel
        self.timestamps_us = np.array([int(r["timestamp"]) for r in records], dtype=np.int64)
        self.is_key_frame = np.array([bool(r.get("is_key_frame")) for r in records], dtype=bool)
        self.sample_data_tokens = tuple(r["token"] for r in records)
        self._init_common(
            [root / r["filename"] for r in records],
            poses,
            self.timestamps_us.astype(np.float64) * 1e-6,
            segment_ids=np.array([seg_index[key_of[r["token"]]] for r in records], dtype=np.int64),
            segment_names=names,
        )

    def _read(self, index: int) -> tuple[np.ndarray, tuple[str, ...]]:
        points, info = read_points(self.paths[index], with_info=True)
        return points, info.names


def _chains(records: list[dict[str, Any]]) -> dict[str, str]:
    """Segment key (the first token of its prev/next chain) of every record."""
    by_token = {r["token"]: r for r in records}
    key_of: dict[str, str] = {}
    for r in records:
        if r["token"] in key_of:
            continue
        head = r
        seen = {head["token"]}
        while head.get("prev") in by_token and head["prev"] not in seen:
            head = by_token[head["prev"]]
            seen.add(head["token"])
        cur: dict[str, Any] | None = head
        while cur is not None and cur["token"] not in key_of:
            key_of[cur["token"]] = head["token"]
            cur = by_token.get(cur.get("next"))
    return key_of
