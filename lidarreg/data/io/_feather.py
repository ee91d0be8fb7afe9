"""Apache Feather / Arrow IPC tables, as used by Argoverse 2 sweeps (needs pyarrow)."""

from __future__ import annotations

from typing import Any

from ._columns import Decoded, stack_xyz_first
from .errors import PointFileError

__all__ = ["read_feather"]


def _import_pyarrow() -> tuple[Any, Any]:
    try:
        import pyarrow
        import pyarrow.feather
    except ImportError as exc:
        raise ImportError(
            "reading .feather point files needs pyarrow: pip install pyarrow (or pip install 'lidarreg[io]')"
        ) from exc
    return pyarrow, pyarrow.feather


def read_feather(path: str) -> Decoded:
    """Read a Feather table into (N, C) float32: x, y, z, then the other numeric columns in file order.

    Argoverse 2 sweeps give ``("x", "y", "z", "intensity", "laser_number",
    "offset_ns")``. Every column is cast to float32: float16 x, y, z are exact;
    int32/int64 columns such as ``offset_ns`` keep only 24 significant bits
    (values above 2**24 = 16,777,216 are rounded, e.g. to a multiple of 8 ns
    near 1e8 ns). Non-numeric columns (strings, timestamps, ...) are skipped.
    Nulls become NaN.

    Raises:
        ImportError: pyarrow is not installed.
        PointFileError: not a readable Feather file, or no x/y/z column.
    """
    pa, feather = _import_pyarrow()
    try:
        table = feather.read_table(path, memory_map=False)
    except (pa.ArrowException, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise PointFileError(f"{path}: not a readable Feather file: {exc}") from None
    columns = []
    for field, column in zip(table.schema, table.columns):
        if pa.types.is_integer(field.type) or pa.types.is_floating(field.type):
            columns.append((field.name, column.to_numpy(zero_copy_only=False)))  # nulls -> NaN
    points, names = stack_xyz_first(path, columns)
    return Decoded(points, names, "binary")
