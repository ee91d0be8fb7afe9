"""PCD (Point Cloud Library) files, v0.5 to v0.7: ``DATA ascii``, ``binary`` and ``binary_compressed``.

Layout: a text header (``VERSION``, ``FIELDS``, ``SIZE``, ``TYPE``, ``COUNT``,
``WIDTH``, ``HEIGHT``, ``VIEWPOINT``, ``POINTS``, ``DATA``; ``#`` comments),
then the payload.

* ``binary``: ``POINTS`` records, each the fields in order (row-wise),
  little-endian.
* ``binary_compressed``: uint32 compressed size, uint32 uncompressed size,
  then an LZF stream that expands to the fields stored column-wise: all
  points' first field, then all points' second field, ...
* ``ascii``: one point per line, whitespace-separated values.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ._columns import Decoded, stack_xyz_first
from ._lzf import lzf_compress, lzf_decompress
from .errors import PointFileError, TruncatedFileError

__all__ = ["PCD_ENCODINGS", "read_pcd", "write_pcd"]

PCD_ENCODINGS: tuple[str, ...] = ("binary", "ascii", "binary_compressed")

_TYPES = {("F", 2): "f2", ("F", 4): "f4", ("F", 8): "f8"}
_TYPES.update({("I", s): f"i{s}" for s in (1, 2, 4, 8)})
_TYPES.update({("U", s): f"u{s}" for s in (1, 2, 4, 8)})

_MAX_HEADER_LINES = 64


@dataclass(frozen=True)
class _Field:
    name: str
    dtype: np.dtype  # little-endian scalar type
    count: int

    @property
    def nbytes(self) -> int:
        return self.dtype.itemsize * self.count


@dataclass(frozen=True)
class _Header:
    fields: tuple[_Field, ...]
    num_points: int
    data: str
    data_offset: int  # first payload byte

    @property
    def row_bytes(self) -> int:
        return sum(f.nbytes for f in self.fields)

    def row_dtype(self) -> np.dtype:
        """Structured dtype of one row; fields get positional names (``_`` may repeat)."""
        return np.dtype(
            {
                "names": [f"f{i}" for i in range(len(self.fields))],
                "formats": [(f.dtype, (f.count,)) if f.count > 1 else f.dtype for f in self.fields],
            }
        )


def _parse_header(path: str, buf: bytes) -> _Header:
    entries: dict[str, list[str]] = {}
    pos = 0
    for _ in range(_MAX_HEADER_LINES):
        end = buf.find(b"\n", pos)
        if end < 0:  # a last line without newline (e.g. "DATA ascii" of an empty cloud)
            if pos >= len(buf):
                raise PointFileError(f"{path}: PCD header has no DATA line")
            end = len(buf)
        raw = buf[pos:end]
        pos = min(end + 1, len(buf))
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise PointFileError(f"{path}: PCD header contains non-ASCII bytes before the DATA line") from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key in entries:
            raise PointFileError(f"{path}: PCD header repeats {key}")
        entries[key] = values
        if key == "DATA":
            break
    else:
        raise PointFileError(f"{path}: PCD header has no DATA line in its first {_MAX_HEADER_LINES} lines")

    def ints(key: str) -> list[int]:
        try:
            values = [int(v) for v in entries[key]]
        except ValueError:
            raise PointFileError(f"{path}: PCD header {key} must be integers, got {' '.join(entries[key])!r}") from None
        if any(v < 0 for v in values):
            raise PointFileError(f"{path}: PCD header {key} must not be negative, got {values}")
        return values

    for key in ("FIELDS", "SIZE", "TYPE"):
        if not entries.get(key):
            raise PointFileError(f"{path}: PCD header has no {key} line")
    names = entries["FIELDS"]
    sizes = ints("SIZE")
    types = [t.upper() for t in entries["TYPE"]]
    counts = ints("COUNT") if "COUNT" in entries else [1] * len(names)
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise PointFileError(
            f"{path}: PCD header lists {len(names)} FIELDS but {len(sizes)} SIZE, "
            f"{len(types)} TYPE and {len(counts)} COUNT values"
        )
    fields = []
    for name, size, typ, count in zip(names, sizes, types, counts):
        code = _TYPES.get((typ, size))
        if code is None:
            raise PointFileError(f"{path}: PCD field {name!r} has unsupported TYPE {typ} with SIZE {size}")
        if count < 1:
            raise PointFileError(f"{path}: PCD field {name!r} has COUNT {count}")
        fields.append(_Field(name, np.dtype("<" + code), count))

    data = entries["DATA"][0].lower() if entries["DATA"] else ""
    if data not in PCD_ENCODINGS:
        raise PointFileError(f"{path}: PCD DATA {data!r} is not one of {', '.join(PCD_ENCODINGS)}")
    num_points = _num_points(path, entries, ints)
    return _Header(tuple(fields), num_points, data, pos)


def _num_points(path: str, entries: dict[str, list[str]], ints: Callable[[str], list[int]]) -> int:
    points = ints("POINTS") if "POINTS" in entries else None
    width = ints("WIDTH") if "WIDTH" in entries else None
    height = ints("HEIGHT") if "HEIGHT" in entries else [1]
    for key, value in (("POINTS", points), ("WIDTH", width), ("HEIGHT", height)):
        if value is not None and len(value) != 1:
            raise PointFileError(f"{path}: PCD header {key} must be one integer")
    if points is None and width is None:
        raise PointFileError(f"{path}: PCD header has neither POINTS nor WIDTH")
    if points is not None and width is not None and points[0] != width[0] * height[0]:
        raise PointFileError(
            f"{path}: PCD header POINTS {points[0]} != WIDTH {width[0]} x HEIGHT {height[0]}"
        )
    return points[0] if points is not None else width[0] * height[0]


def read_pcd(path: str) -> Decoded:
    """Read a PCD file into (N, C) float32: x, y, z, then the other fields in file order.

    A field with COUNT k > 1 becomes channels ``name_0 .. name_{k-1}``; padding
    fields named ``_`` are skipped. Integer and float64 fields are cast to
    float32 (integers above 2**24 and float64 values lose precision; packed
    ``rgb`` floats keep their bits). Binary data is read as little-endian.

    Raises:
        PointFileError: malformed header, no x/y/z field, wrong ascii value
            count, corrupt LZF stream.
        TruncatedFileError: a binary payload shorter than the header promises.
    """
    with open(path, "rb") as f:
        buf = f.read()
    header = _parse_header(path, buf)
    if header.data == "ascii":
        columns = _read_ascii(path, buf, header)
    elif header.data == "binary":
        columns = _read_binary(path, buf, header)
    else:
        columns = _read_compressed(path, buf, header)
    kept = [(f.name, col) for f, col in zip(header.fields, columns) if f.name != "_"]
    points, names = stack_xyz_first(path, kept)
    return Decoded(points, names, header.data)


def _read_binary(path: str, buf: bytes, header: _Header) -> list[np.ndarray]:
    expected = header.data_offset + header.num_points * header.row_bytes
    if len(buf) < expected:
        raise TruncatedFileError(
            path, expected, len(buf),
            f"PCD header promises {header.num_points} points x {header.row_bytes} bytes after a "
            f"{header.data_offset}-byte header",
        )
    rows = np.frombuffer(buf, dtype=header.row_dtype(), count=header.num_points, offset=header.data_offset)
    return [rows[f"f{i}"] for i in range(len(header.fields))]


def _read_compressed(path: str, buf: bytes, header: _Header) -> list[np.ndarray]:
    start = header.data_offset + 8
    if len(buf) < start:
        raise TruncatedFileError(path, start, len(buf), "PCD binary_compressed payload lacks its 8-byte size prefix")
    compressed, uncompressed = struct.unpack_from("<II", buf, header.data_offset)
    if len(buf) < start + compressed:
        raise TruncatedFileError(
            path, start + compressed, len(buf), f"PCD binary_compressed payload announces {compressed} compressed bytes"
        )
    expected = header.num_points * header.row_bytes
    if uncompressed != expected:
        raise PointFileError(
            f"{path}: PCD binary_compressed payload expands to {uncompressed} bytes, but the header's "
            f"{header.num_points} points x {header.row_bytes} bytes need {expected}"
        )
    try:
        raw = lzf_decompress(memoryview(buf)[start : start + compressed], uncompressed)
    except ValueError as exc:
        raise PointFileError(f"{path}: corrupt PCD binary_compressed payload: {exc}") from None
    columns = []
    offset = 0
    for f in header.fields:
        n = header.num_points * f.count
        col = np.frombuffer(raw, dtype=f.dtype, count=n, offset=offset)
        columns.append(col.reshape(header.num_points, f.count) if f.count > 1 else col)
        offset += n * f.dtype.itemsize
    return columns


def _read_ascii(path: str, buf: bytes, header: _Header) -> list[np.ndarray]:
    width = sum(f.count for f in header.fields)
    text = buf[header.data_offset :].decode("ascii", errors="replace")
    if not text.strip():
        values = np.empty((0, width))
    else:
        values = _loadtxt(path, text)
    if values.shape != (header.num_points, width):
        raise PointFileError(
            f"{path}: PCD ascii data has {values.shape[0]} rows of {values.shape[1]} values, the header "
            f"promises {header.num_points} rows of {width}"
        )
    columns = []
    j = 0
    for f in header.fields:
        col = values[:, j : j + f.count]
        columns.append(col if f.count > 1 else col[:, 0])
        j += f.count
    return columns


def _loadtxt(path: str, text: str) -> np.ndarray:
    try:
        return np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2, comments="#")
    except ValueError as exc:
        raise PointFileError(f"{path}: bad PCD ascii data: {exc}") from None


def write_pcd(path: str, points: np.ndarray, names: tuple[str, ...], encoding: str = "binary") -> None:
    """Write (N, C) points as a PCD v0.7 file with float32 fields ``names``.

    ``encoding`` is ``"binary"`` (default), ``"ascii"`` (9 significant digits,
    which round-trips float32 exactly) or ``"binary_compressed"`` (LZF; slow for
    millions of points, see :func:`lzf_compress`).
    """
    if encoding not in PCD_ENCODINGS:
        raise ValueError(f"{path}: PCD encoding must be one of {', '.join(PCD_ENCODINGS)}, got {encoding!r}")
    num, width = points.shape
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(names)}\n"
        f"SIZE {' '.join(['4'] * width)}\n"
        f"TYPE {' '.join(['F'] * width)}\n"
        f"COUNT {' '.join(['1'] * width)}\n"
        f"WIDTH {num}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {num}\n"
        f"DATA {encoding}\n"
    )
    data = np.asarray(points, dtype="<f4")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        if encoding == "binary":
            f.write(np.ascontiguousarray(data).tobytes())
        elif encoding == "binary_compressed":
            raw = np.ascontiguousarray(data.T).tobytes()
            packed = lzf_compress(raw)
            f.write(struct.pack("<II", len(packed), len(raw)))
            f.write(packed)
        else:
            text = io.StringIO()
            np.savetxt(text, data, fmt="%.9g")
            f.write(text.getvalue().encode("ascii"))
