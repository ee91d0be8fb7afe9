"""ASPRS LAS / LAZ files (needs laspy; LAZ also needs a laspy backend such as lazrs)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._columns import Decoded, stack_xyz_first
from .errors import PointFileError

__all__ = ["read_las"]

_RAW_XYZ = ("X", "Y", "Z")


def _import_laspy() -> Any:
    try:
        import laspy
    except ImportError as exc:
        raise ImportError(
            "reading .las/.laz point files needs laspy: pip install laspy (or pip install 'lidarreg[io]'); "
            "for .laz also pip install 'laspy[lazrs]'"
        ) from exc
    return laspy


def read_las(path: str) -> Decoded:
    """Read a LAS/LAZ file into (N, C) float32: scaled x, y, z, then every other dimension.

    The other dimensions follow the point format's order (``intensity``,
    ``return_number``, ``number_of_returns``, ..., ``gps_time``, colours, extra
    bytes). Beware: float32 keeps ~7 significant digits, so georeferenced
    coordinates are rounded (a UTM easting ~5e5 m to 3-6 cm, a northing ~5e6 m
    to 0.5 m) and standard ``gps_time`` (1e8-1e9 s) to 8-64 s; subtract an
    origin with laspy first when that matters.

    Raises:
        ImportError: laspy is not installed.
        PointFileError: laspy cannot read the file (corrupt, or .laz without a backend).
    """
    laspy = _import_laspy()
    try:
        las = laspy.read(path)
    except FileNotFoundError:
        raise
    except Exception as exc:  # laspy raises LaspyException and assorted errors for bad files
        raise PointFileError(f"{path}: laspy cannot read this file: {exc}") from None
    columns = [(n, np.asarray(getattr(las, n), dtype=np.float64)) for n in ("x", "y", "z")]
    for name in las.point_format.dimension_names:
        if name not in _RAW_XYZ:
            columns.append((name, np.asarray(las[name])))
    points, names = stack_xyz_first(path, columns)
    return Decoded(points, names, "compressed" if path.lower().endswith(".laz") else "binary")
