"""PLY (Stanford polygon) files: ``ascii``, ``binary_little_endian``, ``binary_big_endian``.

Only the ``vertex`` element is returned. Elements stored before it are
skipped, including ones with list properties (e.g. ``face``); elements after
it are not read.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from ._columns import Decoded, stack_xyz_first
from .errors import PointFileError, TruncatedFileError

__all__ = ["PLY_ENCODINGS", "read_ply", "write_ply"]

PLY_ENCODINGS: tuple[str, ...] = ("binary_little_endian", "ascii", "binary_big_endian")
_WRITE_ENCODINGS: tuple[str, ...] = ("binary_little_endian", "ascii")

_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}  # fmt: skip

_STRUCT_CODES: dict[str, str] = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}
_MAX_HEADER_BYTES = 1 << 20


@dataclass(frozen=True)
class _Property:
    name: str
    dtype: str  # numpy type code without byte order, e.g. "f4"
    list_count_dtype: str | None = None  # set for `property list <count> <item> name`


@dataclass
class _Element:
    name: str
    count: int
    properties: list[_Property]

    @property
    def has_lists(self) -> bool:
        return any(p.list_count_dtype for p in self.properties)


def _parse_header(path: str, buf: bytes) -> tuple[str, list[_Element], int]:
    """Returns (encoding, elements, payload offset)."""
    if not (buf.startswith(b"ply\n") or buf.startswith(b"ply\r\n")):
        raise PointFileError(f"{path}: not a PLY file (does not start with a 'ply' line)")
    lines: list[str] = []
    pos = 0
    while True:
        end = buf.find(b"\n", pos, _MAX_HEADER_BYTES)
        if end < 0:
            raise PointFileError(f"{path}: PLY header has no end_header line")
        try:
            line = buf[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise PointFileError(f"{path}: PLY header contains non-ASCII bytes") from None
        pos = end + 1
        if line == "end_header":
            break
        lines.append(line)

    encoding = ""
    elements: list[_Element] = []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) < 2 or words[1] not in PLY_ENCODINGS:
                raise PointFileError(f"{path}: PLY format must be one of {', '.join(PLY_ENCODINGS)}, got {line!r}")
            encoding = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise PointFileError(f"{path}: bad PLY element line {line!r}")
            elements.append(_Element(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise PointFileError(f"{path}: PLY property before any element: {line!r}")
            elements[-1].properties.append(_parse_property(path, words, line))
        else:
            raise PointFileError(f"{path}: unknown PLY header line {line!r}")
    if not encoding:
        raise PointFileError(f"{path}: PLY header has no format line")
    return encoding, elements, pos


def _parse_property(path: str, words: list[str], line: str) -> _Property:
    if len(words) == 5 and words[1] == "list":
        count_t, item_t = _TYPES.get(words[2]), _TYPES.get(words[3])
        if count_t is None or item_t is None or count_t[0] == "f":
            raise PointFileError(f"{path}: bad PLY list property {line!r}")
        return _Property(words[4], item_t, count_t)
    if len(words) != 3 or words[1] not in _TYPES:
        raise PointFileError(f"{path}: bad PLY property {line!r} (types: {', '.join(_TYPES)})")
    return _Property(words[2], _TYPES[words[1]])


def read_ply(path: str) -> Decoded:
    """Read the vertex element of a PLY file into (N, C) float32: x, y, z, then the other properties.

    Raises:
        PointFileError: malformed header, no vertex element, no x/y/z property,
            a list property in the vertex element, too few ascii values.
        TruncatedFileError: a binary file shorter than its vertex data needs.
    """
    with open(path, "rb") as f:
        buf = f.read()
    encoding, elements, offset = _parse_header(path, buf)
    index = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if index is None:
        raise PointFileError(f"{path}: PLY file has no vertex element (elements: {[e.name for e in elements]})")
    vertex = elements[index]
    lists = [p.name for p in vertex.properties if p.list_count_dtype]
    if lists:
        raise PointFileError(f"{path}: PLY vertex element has list properties {lists}, which are not supported")
    if encoding == "ascii":
        columns = _read_ascii_vertices(path, buf[offset:], elements[:index], vertex)
    else:
        order = "<" if encoding == "binary_little_endian" else ">"
        columns = _read_binary_vertices(path, buf, offset, order, elements[:index], vertex)
    points, names = stack_xyz_first(path, columns)
    return Decoded(points, names, encoding)


def _read_binary_vertices(
    path: str, buf: bytes, offset: int, order: str, before: list[_Element], vertex: _Element
) -> list[tuple[str, np.ndarray]]:
    for element in before:
        offset = _skip_binary(path, buf, offset, order, element)
    row = np.dtype([(f"p{i}", order + p.dtype) for i, p in enumerate(vertex.properties)])
    expected = offset + vertex.count * row.itemsize
    if len(buf) < expected:
        raise TruncatedFileError(
            path, expected, len(buf),
            f"PLY vertex element: {vertex.count} vertices x {row.itemsize} bytes from byte {offset}",
        )
    rows = np.frombuffer(buf, dtype=row, count=vertex.count, offset=offset)
    return [(p.name, rows[f"p{i}"]) for i, p in enumerate(vertex.properties)]


def _skip_binary(path: str, buf: bytes, offset: int, order: str, element: _Element) -> int:
    """Offset just past ``element``'s data."""
    if not element.has_lists:
        size = sum(np.dtype(p.dtype).itemsize for p in element.properties)
        end = offset + element.count * size
    else:  # one row at a time: each list's length is stored in the row
        # per property: (item size, struct of the list's count or None for a scalar)
        layout = [
            (np.dtype(p.dtype).itemsize, p.list_count_dtype and struct.Struct(order + _STRUCT_CODES[p.list_count_dtype]))
            for p in element.properties
        ]
        end = offset
        for _ in range(element.count):
            for item_size, count in layout:
                if not count:
                    end += item_size
                elif end + count.size > len(buf):
                    end += count.size
                    break
                else:
                    end += count.size + count.unpack_from(buf, end)[0] * item_size
            if end > len(buf):
                break
    if end > len(buf):
        raise TruncatedFileError(
            path, end, len(buf),
            f"PLY element {element.name!r}, stored before the vertex element, runs past the end of the file",
        )
    return end


def _read_ascii_vertices(
    path: str, body: bytes, before: list[_Element], vertex: _Element
) -> list[tuple[str, np.ndarray]]:
    tokens = body.split()
    pos = 0
    for element in before:
        if not element.has_lists:
            pos += element.count * len(element.properties)
            continue
        try:
            for _ in range(element.count):
                for p in element.properties:
                    pos += 1 + int(tokens[pos]) if p.list_count_dtype else 1
        except (IndexError, ValueError):
            raise PointFileError(f"{path}: bad or missing ascii data in PLY element {element.name!r}") from None
    width = len(vertex.properties)
    chunk = tokens[pos : pos + vertex.count * width]
    if len(chunk) < vertex.count * width:
        raise PointFileError(
            f"{path}: PLY ascii data ends early: {vertex.count} vertices x {width} values expected, "
            f"{len(chunk)} values found"
        )
    try:
        values = np.array(chunk, dtype=np.bytes_).astype(np.float64).reshape(vertex.count, width)
    except ValueError as exc:
        raise PointFileError(f"{path}: bad number in PLY ascii vertex data: {exc}") from None
    return [(p.name, values[:, i]) for i, p in enumerate(vertex.properties)]


def write_ply(path: str, points: np.ndarray, names: tuple[str, ...], encoding: str = "binary_little_endian") -> None:
    """Write (N, C) points as PLY vertices with float properties ``names``.

    ``encoding`` is ``"binary_little_endian"`` (default) or ``"ascii"`` (9
    significant digits, which round-trips float32 exactly).
    """
    if encoding not in _WRITE_ENCODINGS:
        raise ValueError(f"{path}: PLY encoding must be one of {', '.join(_WRITE_ENCODINGS)}, got {encoding!r}")
    header = (
        f"ply\nformat {encoding} 1.0\ncomment written by lidarreg.data.io\nelement vertex {points.shape[0]}\n"
        + "".join(f"property float {n}\n" for n in names)
        + "end_header\n"
    )
    data = np.ascontiguousarray(points, dtype="<f4")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        if encoding == "ascii":
            np.savetxt(f, data, fmt="%.9g")
        else:
            f.write(data.tobytes())
