"""LiDAR sensor models: the geometry of a range image.

A :class:`Sensor` fixes the image size, the vertical field of view and the
range limits used by :class:`lidarreg.RangeProjection`. Presets cover the
sensors of the benchmarks; ``dataclasses.replace`` derives custom ones::

    >>> import dataclasses, lidarreg
    >>> hdl64 = lidarreg.get_sensor("hdl64")
    >>> big = dataclasses.replace(hdl64, height=128, width=3584)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["Sensor", "SENSOR_PRESETS", "get_sensor", "list_sensors"]

ROW_MODES = ("elevation", "ring")


@dataclass(frozen=True)
class Sensor:
    """Geometry of a spinning LiDAR and of its H x W range image.

    Attributes:
        height: rows H (one per laser in ring mode).
        width: columns W (azimuth bins over 360 degrees).
        fov_up: upper edge of the vertical field of view, degrees.
        fov_down: lower edge of the vertical field of view, degrees (< ``fov_up``).
        max_range: points farther than this (metres, 3D range) are dropped.
        min_range: points at or closer than this are dropped (the origin always is).
        rows: preferred row mode, ``"elevation"`` (even elevation bins over the field
            of view) or ``"ring"`` (one row per laser). Presets prefer ``"ring"`` where
            it was measured to keep more points (see docs/projection.md).
        name: a label for messages and configs.
    """

    height: int
    width: int
    fov_up: float
    fov_down: float
    max_range: float
    min_range: float = 0.0
    rows: str = "elevation"
    name: str = "custom"

    def __post_init__(self) -> None:
        for field in ("height", "width"):
            v = getattr(self, field)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"Sensor.{field} must be a positive int, got {v!r}")
        for field in ("fov_up", "fov_down", "max_range", "min_range"):
            v = getattr(self, field)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or math.isnan(v):
                raise ValueError(f"Sensor.{field} must be a number, got {v!r}")
        if not -90.0 <= self.fov_down < self.fov_up <= 90.0:
            raise ValueError(
                f"Sensor needs -90 <= fov_down < fov_up <= 90 degrees, got fov_up={self.fov_up}, fov_down={self.fov_down}"
            )
        if not 0.0 <= self.min_range < self.max_range:
            raise ValueError(
                f"Sensor needs 0 <= min_range < max_range, got min_range={self.min_range}, max_range={self.max_range}"
            )
        if self.rows not in ROW_MODES:
            raise ValueError(f"Sensor.rows must be one of {ROW_MODES}, got {self.rows!r}")

    @property
    def fov(self) -> float:
        """Vertical field of view in degrees."""
        return self.fov_up - self.fov_down

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)


def _even_beams(name: str, beams: int, top: float, bottom: float, width: int, max_range: float) -> Sensor:
    # evenly spaced beams: widen the field of view by half a spacing on each side so
    # that every beam falls in the middle of its elevation bin
    half = (top - bottom) / (beams - 1) / 2.0
    return Sensor(beams, width, top + half, bottom - half, max_range, name=name)


SENSOR_PRESETS: dict[str, Sensor] = {
    # KITTI Velodyne HDL-64E; the field of view of the RegFormer reference code
    "hdl64": Sensor(64, 1792, 2.0, -24.8, 120.0, rows="ring", name="hdl64"),
    # nuScenes Velodyne HDL-32E; the field of view of the RegFormer reference code
    "hdl32": Sensor(32, 1792, 10.0, -30.0, 100.0, rows="ring", name="hdl32"),
    # Argoverse 2: two stacked VLP-32C (laser_number 0..63), the lower one upside down,
    # so +15/-25 and +25/-15 degrees together; points in the up_lidar frame
    "av2": Sensor(64, 1792, 25.0, -25.0, 200.0, rows="ring", name="av2"),
    # Velodyne VLP-16 (Puck): 16 beams, 2 degrees apart over +-15 degrees
    "vlp16": _even_beams("vlp16", 16, 15.0, -15.0, 1792, 100.0),
    # Ouster OS1 (Gen 2): 45 degrees vertical, evenly spaced beams, 2048 columns
    "os1-64": _even_beams("os1-64", 64, 22.5, -22.5, 2048, 120.0),
    "os1-128": _even_beams("os1-128", 128, 22.5, -22.5, 2048, 120.0),
}


def list_sensors() -> list[str]:
    """Names of the sensor presets."""
    return sorted(SENSOR_PRESETS)


def get_sensor(name: str | Sensor | Mapping[str, Any]) -> Sensor:
    """A sensor preset by name (case-insensitive); a :class:`Sensor` is returned as is, and a
    mapping of its fields (from JSON or YAML, e.g. a checkpoint's keyword arguments) built.

    Raises:
        ValueError: an unknown name (the message lists the presets), or bad field values.
        TypeError: neither a string, a Sensor nor a mapping of Sensor fields.
    """
    if isinstance(name, Sensor):
        return name
    if isinstance(name, Mapping):
        try:
            return Sensor(**name)
        except TypeError as exc:
            raise TypeError(f"sensor: {exc}") from None
    if not isinstance(name, str):
        raise TypeError(f"sensor must be a preset name or a lidarreg.Sensor, got {type(name).__name__}")
    key = name.strip().lower()
    if key not in SENSOR_PRESETS:
        raise ValueError(f"unknown sensor {name!r}; presets: {', '.join(list_sensors())}")
    return SENSOR_PRESETS[key]


