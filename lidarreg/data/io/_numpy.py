"""NumPy ``.npy`` / ``.npz`` arrays of shape (N, C >= 3)."""

from __future__ import annotations

import os
import zipfile

import numpy as np

from ._columns import Decoded, default_names
from .errors import PointFileError, TruncatedFileError

__all__ = ["read_npy", "read_npz", "write_npy"]


def _as_points(path: str, array: np.ndarray, what: str) -> Decoded:
    if array.dtype.fields is not None or not (
        np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_
    ) or np.issubdtype(array.dtype, np.complexfloating):
        raise PointFileError(f"{path}: {what} must hold real numbers, got dtype {array.dtype}")
    if array.ndim != 2 or array.shape[1] < 3:
        raise PointFileError(f"{path}: {what} must have shape (N, C >= 3) with x, y, z first, got {array.shape}")
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range float64 becomes inf (then dropped)
        points = array.astype(np.float32)
    return Decoded(points, default_names(array.shape[1]), "binary")


def read_npy(path: str) -> Decoded:
    """Read an (N, C >= 3) numeric ``.npy`` array (no pickles) as float32; names x, y, z, c3, c4, ...

    Raises:
        TruncatedFileError: fewer data bytes than the array header announces.
        PointFileError: not an .npy file, object/structured dtype, or wrong shape.
    """
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
        except ValueError as exc:
            raise PointFileError(f"{path}: not a valid .npy file: {exc}") from None
        if dtype.hasobject:
            raise PointFileError(f"{path}: .npy array holds Python objects (dtype {dtype}); only numbers are read")
        expected = f.tell() + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        actual = os.fstat(f.fileno()).st_size
        if actual < expected:
            raise TruncatedFileError(path, expected, actual, f".npy header announces shape {shape} of {dtype}")
        f.seek(0)
        array = np.lib.format.read_array(f, allow_pickle=False)
    return _as_points(path, array, ".npy array")


def read_npz(path: str) -> Decoded:
    """Read the ``"points"`` array of an ``.npz`` archive, or its only array if it has one.

    Raises:
        PointFileError: not a zip archive, several arrays and none named
            ``points``, no arrays, or the array is not (N, C >= 3) numeric.
    """
    try:
        with np.load(path, allow_pickle=False) as archive:
            keys = list(archive.files)
            if "points" in keys:
                key = "points"
            elif len(keys) == 1:
                key = keys[0]
            else:
                raise PointFileError(
                    f"{path}: .npz archive holds {len(keys)} arrays ({', '.join(keys) or 'none'}); "
                    "store the point array under the key 'points'"
                )
            array = archive[key]
    except (zipfile.BadZipFile, EOFError, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise PointFileError(f"{path}: not a readable .npz archive: {exc}") from None
    except PointFileError:
        raise
    except ValueError as exc:  # e.g. an object array, refused with allow_pickle=False
        raise PointFileError(f"{path}: cannot read array from .npz archive: {exc}") from None
    return _as_points(path, array, f".npz array {key!r}")


def write_npy(path: str, points: np.ndarray) -> None:
    """Write (N, C) points as a float32 ``.npy`` array."""
    np.save(path, np.asarray(points, dtype=np.float32), allow_pickle=False)
