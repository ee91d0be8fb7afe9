"""``write_points``: the inverse of ``read_points`` for the simple formats."""

from __future__ import annotations

import os
import re
from typing import Sequence

import numpy as np

from ._bin import KITTI_NAMES, NUSCENES_NAMES, write_bin
from ._columns import XYZ, default_names
from ._extensions import extension_of
from ._numpy import write_npy
from ._pcd import PCD_ENCODINGS, write_pcd
from ._ply import write_ply
from .errors import UnsupportedFormatError

__all__ = ["WRITABLE_EXTENSIONS", "write_points"]

#: Extensions :func:`write_points` can write.
WRITABLE_EXTENSIONS: tuple[str, ...] = (".bin", ".pcd.bin", ".npy", ".pcd", ".ply")

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def write_points(
    path: str | os.PathLike[str],
    points: np.ndarray,
    names: Sequence[str] | None = None,
    *,
    encoding: str | None = None,
) -> None:
    """Write (N, C >= 3) points (x, y, z first) as float32, chosen by extension.

    ==============  ===========================================================
    ``.bin``        KITTI records; C must be 4
    ``.pcd.bin``    nuScenes records; C must be 5
    ``.npy``        float32 (N, C) array
    ``.pcd``        PCD v0.7, ``encoding`` ``"binary"`` (default), ``"ascii"``
                    or ``"binary_compressed"`` (LZF, pure Python: ~1 s per MB)
    ``.ply``        PLY vertices, ``encoding`` ``"binary_little_endian"``
                    (default) or ``"ascii"``
    ==============  ===========================================================

    ``read_points(path)`` returns the same float32 values bit for bit (rows
    with a non-finite x, y or z are written, but dropped again on reading).

    Args:
        path: the file to create or overwrite.
        points: (N, C) array, any real dtype; it is cast to float32.
        names: C channel names stored in PCD / PLY headers; must start with
            ``x, y, z`` and be unique identifiers. Default ``x, y, z, c3, ...``.
            The ``.bin``, ``.pcd.bin`` and ``.npy`` formats do not store names.
        encoding: see the table; only for ``.pcd`` and ``.ply``.

    Raises:
        UnsupportedFormatError: the extension is not writable (lists the writable ones).
        ValueError: bad shape, names, or encoding.
    """
    name = os.fspath(path)
    ext = extension_of(name)
    if ext not in WRITABLE_EXTENSIONS:
        raise UnsupportedFormatError(
            f"{name}: cannot write extension {ext or '(none)'!r}; writable: {', '.join(WRITABLE_EXTENSIONS)}"
        )
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 3:
        raise ValueError(f"{name}: points must have shape (N, C >= 3), got {array.shape}")
    if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_) or np.iscomplexobj(array):
        raise ValueError(f"{name}: points must be real numbers, got dtype {array.dtype}")
    channel_names = _check_names(name, names, array.shape[1])
    if encoding is not None and ext not in (".pcd", ".ply"):
        raise ValueError(f"{name}: encoding is only used for .pcd and .ply files")
    data = array.astype(np.float32, copy=False)

    if ext == ".bin":
        write_bin(name, data, KITTI_NAMES)
    elif ext == ".pcd.bin":
        write_bin(name, data, NUSCENES_NAMES)
    elif ext == ".npy":
        write_npy(name, data)
    elif ext == ".pcd":
        write_pcd(name, data, channel_names, encoding or PCD_ENCODINGS[0])
    else:
        write_ply(name, data, channel_names, encoding or "binary_little_endian")


def _check_names(path: str, names: Sequence[str] | None, num_channels: int) -> tuple[str, ...]:
    if names is None:
        return default_names(num_channels)
    result = tuple(names)
    if len(result) != num_channels:
        raise ValueError(f"{path}: {len(result)} names for {num_channels} channels")
    if result[:3] != XYZ:
        raise ValueError(f"{path}: names must start with x, y, z, got {result[:3]}")
    bad = [n for n in result if not isinstance(n, str) or not _NAME.match(n) or n == "_"]
    if bad:
        raise ValueError(f"{path}: channel names must be identifiers (letters, digits, _) other than '_': {bad}")
    if len(set(result)) != len(result):
        raise ValueError(f"{path}: duplicate channel names in {result}")
    return result
