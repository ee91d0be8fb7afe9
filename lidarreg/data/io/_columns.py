"""Assembling decoded columns into the (N, C) float32 array every reader returns."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from .errors import PointFileError

__all__ = ["Decoded", "XYZ", "default_names", "stack_xyz_first"]

XYZ: tuple[str, str, str] = ("x", "y", "z")


class Decoded(NamedTuple):
    """A format reader's result, before non-finite points are dropped.

    points: (N, C) float32, x, y, z in columns 0..2. names: C channel names.
    encoding: see :attr:`PointFileInfo.encoding`.
    """

    points: np.ndarray
    names: tuple[str, ...]
    encoding: str


def default_names(num_channels: int) -> tuple[str, ...]:
    """``("x", "y", "z", "c3", "c4", ...)`` for arrays that carry no channel names."""
    return XYZ + tuple(f"c{i}" for i in range(3, num_channels))


def stack_xyz_first(path: str, columns: Sequence[tuple[str, np.ndarray]]) -> tuple[np.ndarray, tuple[str, ...]]:
    """Stack named columns into (N, C) float32 with x, y, z first.

    Args:
        path: the file, for error messages.
        columns: ``(name, values)`` in file order; ``values`` is (N,) or (N, k).
            A (N, k) column named ``n`` becomes channels ``n_0 .. n_{k-1}``.

    Returns:
        ``(points, names)``: x, y, z, then every other channel in file order.

    Raises:
        PointFileError: x, y or z missing or not scalar, or a duplicated name.
    """
    by_name: dict[str, np.ndarray] = {}
    for name, values in columns:
        if name in by_name:
            raise PointFileError(f"{path}: channel {name!r} appears twice")
        by_name[name] = values
    missing = [n for n in XYZ if n not in by_name]
    if missing:
        raise PointFileError(
            f"{path}: no {', '.join(missing)} channel (found: {', '.join(by_name) or 'none'})"
        )
    for n in XYZ:
        if by_name[n].ndim != 1:
            raise PointFileError(f"{path}: channel {n!r} must be scalar per point, got shape {by_name[n].shape[1:]}")

    ordered = [(n, by_name[n]) for n in XYZ] + [(n, v) for n, v in columns if n not in XYZ]
    names: list[str] = []
    for name, values in ordered:
        if values.ndim == 1:
            names.append(name)
        else:
            names.extend(f"{name}_{k}" for k in range(values.shape[1]))
    if len(set(names)) != len(names):
        raise PointFileError(f"{path}: channel names collide after expanding multi-valued fields: {names}")
    num = len(by_name["x"])
    out = np.empty((num, len(names)), dtype=np.float32)
    j = 0
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf, like a C cast
        for _, values in ordered:
            width = 1 if values.ndim == 1 else values.shape[1]
            out[:, j : j + width] = values.reshape(num, width)
            j += width
    return out, tuple(names)
