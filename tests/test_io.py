"""Tests for lidarreg.data.io: point-file readers and writers."""

from __future__ import annotations

import struct
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidarreg.data.io import (
    SUPPORTED_EXTENSIONS,
    WRITABLE_EXTENSIONS,
    NonFinitePointsWarning,
    PointFileError,
    PointFileInfo,
    TruncatedFileError,
    UnsupportedFormatError,
    read_points,
    write_points,
)
from lidarreg.data.io._lzf import lzf_compress, lzf_decompress
from lidarreg.data.io._read import _READERS

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def data_file(relative: str) -> Path:
    path = DATA / relative
    if not path.exists():
        pytest.skip(f"real-data fixture {path} not found (expected ../shared/data beside the repository)")
    return path


def rng_points(n: int, c: int, seed: int = 0) -> np.ndarray:
    """Float32 values over a wide exponent range, including -0.0 and subnormals."""
    rng = np.random.default_rng(seed)
    pts = (rng.standard_normal((n, c)) * 10.0 ** rng.uniform(-8, 8, (n, c))).astype(np.float32)
    if n > 2:
        pts[0, 3 % c] = -0.0
        pts[1, c - 1] = np.float32(1e-42)  # subnormal
    return pts


def literal_lzf(raw: bytes) -> bytes:
    """An LZF stream of literal runs only (valid, built independently of lzf_compress)."""
    out = bytearray()
    for a in range(0, len(raw), 32):
        chunk = raw[a : a + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def pcd_file(
    path: Path,
    fields: list[tuple[str, str, int, int]],
    rows: list[np.ndarray],
    data: str,
    *,
    version: str = "0.7",
    compress=lzf_compress,
    with_count: bool = True,
) -> Path:
    """Hand-build a PCD file. fields: (name, TYPE, SIZE, COUNT); rows[i]: (N, COUNT) values of field i."""
    n = len(rows[0])
    head = [f"# .PCD v{version} - test", f"VERSION {version}"]
    head.append("FIELDS " + " ".join(f[0] for f in fields))
    head.append("SIZE " + " ".join(str(f[2]) for f in fields))
    head.append("TYPE " + " ".join(f[1] for f in fields))
    if with_count:
        head.append("COUNT " + " ".join(str(f[3]) for f in fields))
    head += [f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}", f"DATA {data}"]
    body = ("\n".join(head) + "\n").encode()
    dtypes = [np.dtype("<" + {"F": "f", "I": "i", "U": "u"}[t] + str(s)) for _, t, s, _ in fields]
    cols = [np.asarray(r).reshape(n, f[3]).astype(dt) for r, f, dt in zip(rows, fields, dtypes)]
    if data == "ascii":
        lines = [" ".join(repr(v.item()) for c in cols for v in c[i]) for i in range(n)]
        body += ("\n".join(lines) + ("\n" if lines else "")).encode()
    elif data == "binary":
        row = np.dtype([(f"f{i}", dt, (f[3],)) for i, (f, dt) in enumerate(zip(fields, dtypes))])
        rec = np.empty(n, row)
        for i, c in enumerate(cols):
            rec[f"f{i}"] = c
        body += rec.tobytes()
    else:
        raw = b"".join(c.tobytes() for c in cols)  # column-wise
        packed = compress(raw)
        body += struct.pack("<II", len(packed), len(raw)) + packed
    path.write_bytes(body)
    return path


# ---------------------------------------------------------------- real data


def test_kitti_bin_real_frames_match_direct_decode():
    files = sorted(data_file("kitti_hdl64_6frames").glob("*.bin"))
    assert len(files) == 6
    for f in files:
        pts, info = read_points(f, with_info=True)
        direct = np.fromfile(f, dtype="<f4").reshape(-1, 4)
        assert pts.dtype == np.float32 and pts.flags.c_contiguous
        assert pts.shape == (f.stat().st_size // 16, 4) == direct.shape
        assert info == PointFileInfo(str(f), "kitti_bin", ("x", "y", "z", "intensity"), len(direct), 0)
        np.testing.assert_array_equal(pts, direct)
    pts = read_points(data_file("kitti_hdl64_6frames/000003.bin"))
    assert pts.shape == (124_167, 4)
    assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0  # KITTI reflectance
    assert np.abs(pts[:, :3]).max() < 200.0


def test_nuscenes_pcd_bin_real_sweep():
    (f,) = data_file("nuscenes_sweep").glob("*.pcd.bin")
    pts, info = read_points(f, with_info=True)
    assert pts.shape == (34_688, 5)
    assert info.format == "nuscenes_bin"
    assert info.names == ("x", "y", "z", "intensity", "ring")
    np.testing.assert_array_equal(pts, np.fromfile(f, dtype="<f4").reshape(-1, 5))
    ring = pts[:, 4]
    assert np.all(ring == np.round(ring))
    assert ring.min() == 0 and ring.max() == 31
    assert len(np.unique(ring)) == 32


def test_av2_feather_real_sweep():
    import pyarrow.feather as feather

    for f in sorted(data_file("av2_pair/sensors/lidar").glob("*.feather")):
        pts, info = read_points(f, with_info=True)
        table = feather.read_table(f)
        assert info.format == "feather"
        assert info.names == ("x", "y", "z", "intensity", "laser_number", "offset_ns")
        assert info.num_points_in_file == table.num_rows > 90_000
        assert info.dropped_nonfinite == 0 and pts.shape == (table.num_rows, 6)
        for j, name in enumerate(info.names[:5]):  # float16 and uint8 are exact in float32
            np.testing.assert_array_equal(pts[:, j], table[name].to_numpy().astype(np.float32))
        offset = table["offset_ns"].to_numpy()
        np.testing.assert_allclose(pts[:, 5], offset, rtol=2**-24)
        laser = pts[:, 4]
        assert laser.min() == 0 and laser.max() == 63
        assert table["x"].type.bit_width == 16


def test_argoverse1_ply_real_sweep():
    f = data_file("argoverse1_sweep/PC_315971347819783000.ply")
    pts, info = read_points(f, with_info=True)
    assert pts.shape == (91_083, 5)
    assert info.names == ("x", "y", "z", "intensity", "laser_number")
    assert info.encoding == "binary_little_endian"
    raw = f.read_bytes()
    start = raw.index(b"end_header\n") + len(b"end_header\n")
    rows = np.frombuffer(
        raw, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "u1"), ("l", "<u2")]), offset=start
    )
    assert len(rows) == 91_083  # the vertex element is the whole payload
    for j, key in enumerate("xyzil"):
        np.testing.assert_array_equal(pts[:, j], rows[key].astype(np.float32))
    assert pts[:, 4].min() == 0 and pts[:, 4].max() <= 63
    assert np.all(pts[:, 4] == np.round(pts[:, 4]))


@pytest.mark.parametrize("name", ["251370668.pcd", "251371071.pcd"])
def test_fastgicp_pcd_real_scans(name):
    f = data_file(f"fastgicp_pcd/{name}")
    raw = f.read_bytes()
    header_end = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    header = raw[:header_end].decode()
    declared = int(header.split("POINTS ")[1].split()[0])
    pts, info = read_points(f, with_info=True)
    assert (info.format, info.encoding, info.names) == ("pcd", "binary", ("x", "y", "z", "intensity"))
    assert info.num_points_in_file == declared == (len(raw) - header_end) // 16
    direct = np.frombuffer(raw, "<f4", offset=header_end).reshape(-1, 4)
    finite = np.isfinite(direct[:, :3]).all(1)
    assert info.dropped_nonfinite == int((~finite).sum())
    np.testing.assert_array_equal(pts, direct[finite])
    np.testing.assert_array_equal(pts[:10], direct[:10])


def test_real_kitti_through_binary_compressed_pcd(tmp_path):
    pts = read_points(data_file("kitti_hdl64_6frames/000000.bin"))[:6000]
    names = ("x", "y", "z", "intensity")
    out = tmp_path / "kitti.pcd"
    write_points(out, pts, names, encoding="binary_compressed")
    body = out.read_bytes()
    comp, uncomp = struct.unpack_from("<II", body, body.index(b"DATA binary_compressed\n") + 23)
    assert uncomp == pts.nbytes and comp < uncomp  # it really compresses
    back, info = read_points(out, with_info=True)
    assert info.encoding == "binary_compressed" and info.names == names
    np.testing.assert_array_equal(back, pts)


# ---------------------------------------------------------------- LZF


def test_lzf_hand_built_streams():
    # literal run of 3 bytes
    assert lzf_decompress(bytes([2]) + b"abc", 3) == b"abc"
    # "abcd" then back-reference distance 4, length 4 (ctrl: L=2 -> 2+2=4 bytes)
    assert lzf_decompress(bytes([3]) + b"abcd" + bytes([2 << 5, 3]), 8) == b"abcdabcd"
    # overlapping reference: "a" then distance 1, length 9 (L=7 extended by 0 -> 9) = run of 'a'
    assert lzf_decompress(bytes([0]) + b"a" + bytes([7 << 5, 0, 0]), 10) == b"a" * 10
    # extended length 7 + 255 + 2 = 264 with a 2-byte period
    assert lzf_decompress(bytes([1]) + b"xy" + bytes([7 << 5, 255, 1]), 266) == b"xy" * 133
    # distance with high bits: 300 literal bytes, then copy 5 bytes from 300 back (d-1 = 299 = 0x12b)
    lit = bytes(range(256)) + bytes(range(44))
    stream = literal_lzf(lit) + bytes([3 << 5 | 0x01, 0x2B])
    assert lzf_decompress(stream, 305) == lit + lit[:5]
    assert lzf_decompress(b"", 0) == b""


@pytest.mark.parametrize(
    "stream, size, message",
    [
        (bytes([4]) + b"ab", 5, "ends inside a literal"),
        (bytes([0]) + b"a" + bytes([1 << 5]), 4, "ends inside a back reference"),
        (bytes([0]) + b"a" + bytes([1 << 5, 5]), 4, "before the start"),
        (bytes([2]) + b"abc", 2, "expected 2"),
        (bytes([2]) + b"abc", 4, "expands to 3 bytes, expected 4"),
    ],
)
def test_lzf_corrupt_streams(stream, size, message):
    with pytest.raises(ValueError, match=message):
        lzf_decompress(stream, size)


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=3000) | st.lists(st.sampled_from([b"ab", b"\0" * 7, b"xyz", b"q"]), max_size=600).map(b"".join))
def test_lzf_round_trip(data):
    packed = lzf_compress(data)
    assert lzf_decompress(packed, len(data)) == data


def test_lzf_compresses_repetitive_data_and_respects_the_window():
    data = bytes(range(256)) * 64 + b"\1\2\3" * 5000
    packed = lzf_compress(data)
    assert len(packed) < len(data) // 10
    assert lzf_decompress(packed, len(data)) == data
    far = b"hello world" + bytes(np.random.default_rng(1).integers(0, 256, 9000, dtype=np.uint8)) + b"hello world"
    assert lzf_decompress(lzf_compress(far), len(far)) == far


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize(
    "suffix, encoding, channels",
    [
        (".bin", None, 4),
        (".pcd.bin", None, 5),
        (".npy", None, 3),
        (".npy", None, 7),
        (".pcd", None, 4),
        (".pcd", "binary", 6),
        (".pcd", "ascii", 4),
        (".pcd", "binary_compressed", 4),
        (".ply", None, 4),
        (".ply", "binary_little_endian", 3),
        (".ply", "ascii", 5),
    ],
)
def test_write_read_round_trip_is_bit_exact(tmp_path, suffix, encoding, channels):
    pts = rng_points(500, channels, seed=channels)
    path = tmp_path / f"cloud{suffix}"
    write_points(path, pts, encoding=encoding)
    back, info = read_points(path, with_info=True)
    assert back.dtype == np.float32 and back.shape == pts.shape
    assert back.view(np.uint32).tolist() == pts.view(np.uint32).tolist()  # bit-exact, -0.0 included
    assert info.num_points_in_file == 500 and info.dropped_nonfinite == 0
    assert len(info.names) == channels and info.names[:3] == ("x", "y", "z")
    if suffix in (".pcd", ".ply"):
        assert info.encoding == (encoding or ("binary" if suffix == ".pcd" else "binary_little_endian"))


def test_names_round_trip_through_pcd_and_ply(tmp_path):
    pts = rng_points(20, 5)
    names = ("x", "y", "z", "intensity", "ring")
    for name in ("a.pcd", "a.ply"):
        write_points(tmp_path / name, pts, names)
        assert read_points(tmp_path / name, with_info=True)[1].names == names
    write_points(tmp_path / "a.pcd.bin", pts)  # names are implied by the format
    assert read_points(tmp_path / "a.pcd.bin", with_info=True)[1].names == names


@pytest.mark.parametrize("enc", ["binary", "ascii", "binary_compressed"])
def test_binary_compressed_equals_binary_for_same_data(tmp_path, enc):
    rng = np.random.default_rng(3)
    n = 257
    fields = [
        ("intensity", "F", 4, 1),
        ("x", "F", 8, 1),
        ("_", "U", 1, 3),  # padding
        ("y", "F", 4, 1),
        ("z", "F", 2, 1),
        ("normal", "F", 4, 3),
        ("label", "U", 2, 1),
        ("t", "I", 8, 1),
        ("_", "U", 1, 1),  # second padding field
        ("flag", "I", 1, 1),
        ("rgba", "U", 4, 1),
        ("id", "U", 8, 1),
        ("q", "I", 2, 1),
        ("w", "I", 4, 1),
    ]
    rows = [
        rng.random(n, np.float32),
        rng.standard_normal(n) * 100,
        rng.integers(0, 255, (n, 3)),
        rng.standard_normal(n).astype(np.float32),
        rng.standard_normal(n).astype(np.float16),
        rng.standard_normal((n, 3)).astype(np.float32),
        rng.integers(0, 65535, n),
        rng.integers(-(2**40), 2**40, n),
        rng.integers(0, 255, n),
        rng.integers(-128, 127, n),
        rng.integers(0, 2**24, n),
        rng.integers(0, 2**24, n),
        rng.integers(-(2**15), 2**15 - 1, n),
        rng.integers(-(2**31), 2**31 - 1, n),
    ]
    ref = pcd_file(tmp_path / "ref.pcd", fields, rows, "binary")
    path = pcd_file(tmp_path / f"{enc}.pcd", fields, rows, enc)
    pts, info = read_points(path, with_info=True)
    assert info.names == (
        "x", "y", "z", "intensity", "normal_0", "normal_1", "normal_2",
        "label", "t", "flag", "rgba", "id", "q", "w",
    )  # fmt: skip
    assert info.encoding == enc
    np.testing.assert_array_equal(pts, read_points(ref))
    np.testing.assert_array_equal(pts[:, 0], rows[1].astype(np.float32))  # float64 x, cast
    np.testing.assert_array_equal(pts[:, 2], rows[4].astype(np.float32))  # float16 z, exact
    np.testing.assert_array_equal(pts[:, 4:7], rows[5])
    np.testing.assert_array_equal(pts[:, 9], rows[9].astype(np.float32))  # signed int8


def test_binary_compressed_with_literal_only_stream(tmp_path):
    pts = rng_points(100, 4)
    fields = [(n, "F", 4, 1) for n in ("x", "y", "z", "intensity")]
    path = pcd_file(tmp_path / "lit.pcd", fields, list(pts.T), "binary_compressed", compress=literal_lzf)
    np.testing.assert_array_equal(read_points(path), pts)


def test_pcd_v05_ascii_without_count_line(tmp_path):
    pts = np.array([[1.5, -2.25, 3.0, 7.0], [0.0, 1e-3, -4e4, 255.0]], np.float32)
    fields = [("x", "F", 4, 1), ("y", "F", 4, 1), ("z", "F", 4, 1), ("i", "U", 1, 1)]
    path = pcd_file(tmp_path / "old.pcd", fields, list(pts.T), "ascii", version=".5", with_count=False)
    back, info = read_points(path, with_info=True)
    assert info.names == ("x", "y", "z", "i")
    np.testing.assert_array_equal(back, pts)


# ---------------------------------------------------------------- PLY specifics


def _ply(header_lines: list[str], fmt: str) -> bytes:
    return ("ply\n" + f"format {fmt} 1.0\n" + "".join(line + "\n" for line in header_lines) + "end_header\n").encode()


@pytest.mark.parametrize("order", ["<", ">"])
def test_binary_ply_mixed_types_and_face_element_before_vertices(tmp_path, order):
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    header = _ply(
        [
            "comment faces first, then vertices, then edges",
            "element face 3",
            "property uchar flags",
            "property list uchar int vertex_indices",
            "element vertex 4",
            "property int16 intensity",
            "property double x",
            "property float32 y",
            "property float z",
            "property char c",
            "property uint u",
            "property uint8 ring",
            "element edge 1",
            "property list ushort uint16 pair",
        ],
        fmt,
    )
    faces = b""
    for k, idx in enumerate(([0, 1, 2], [1, 2, 3, 0], [])):
        faces += struct.pack(order + "BB", k, len(idx)) + struct.pack(order + f"{len(idx)}i", *idx)
    vdt = np.dtype(
        [("i", order + "i2"), ("x", order + "f8"), ("y", order + "f4"), ("z", order + "f4"),
         ("c", "i1"), ("u", order + "u4"), ("r", "u1")]
    )  # fmt: skip
    verts = np.zeros(4, vdt)
    verts["i"] = [-3, 0, 7, 32767]
    verts["x"] = [1.0, 2.5, -1e5, 0.125]
    verts["y"] = [0, 1, 2, 3]
    verts["z"] = [-1, -2, -3, -4]
    verts["c"] = [-128, 0, 1, 127]
    verts["u"] = [0, 1, 2**24, 7]
    verts["r"] = [0, 31, 5, 255]
    edges = struct.pack(order + "HHH", 2, 0, 1)
    path = tmp_path / "mesh.ply"
    path.write_bytes(header + faces + verts.tobytes() + edges)
    pts, info = read_points(path, with_info=True)
    assert info.names == ("x", "y", "z", "intensity", "c", "u", "ring")
    assert info.encoding == fmt
    expected = np.stack([verts[k].astype(np.float32) for k in ("x", "y", "z", "i", "c", "u", "r")], 1)
    np.testing.assert_array_equal(pts, expected)


def test_ascii_ply_with_comments_and_faces(tmp_path):
    text = _ply(
        ["comment hi", "obj_info scanner", "element face 2", "property list uchar int vertex_indices",
         "element vertex 3", "property float x", "property float y", "property float z", "property uchar i",
         "element face2 1", "property list uchar int idx"],
        "ascii",
    ) + b"3 0 1 2\n4 0 1 2 0\n1 2 3 10\n4 5 6 20\n-7 nan 9 30\n3 0 1 2\n"  # fmt: skip
    path = tmp_path / "a.ply"
    path.write_bytes(text)
    with pytest.warns(NonFinitePointsWarning, match="dropped 1 of 3"):
        pts, info = read_points(path, with_info=True)
    np.testing.assert_array_equal(pts, [[1, 2, 3, 10], [4, 5, 6, 20]])
    assert (info.num_points_in_file, info.dropped_nonfinite) == (3, 1)


def test_ply_list_property_in_vertex_element_is_rejected(tmp_path):
    path = tmp_path / "v.ply"
    path.write_bytes(
        _ply(["element vertex 1", "property float x", "property float y", "property float z",
              "property list uchar float extra"], "binary_little_endian")  # fmt: skip
        + struct.pack("<3fBf", 1, 2, 3, 1, 4)
    )
    with pytest.raises(PointFileError, match=r"v\.ply.*list properties \['extra'\]"):
        read_points(path)


# ---------------------------------------------------------------- other formats


def test_feather_synthetic_columns(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.feather as feather

    table = pa.table(
        {
            "intensity": pa.array([10, 20, 30], pa.uint8()),
            "x": pa.array(np.array([1, 2, np.nan], np.float16)),
            "name": pa.array(["a", "b", "c"]),
            "y": pa.array([0.5, 1.5, 2.5], pa.float64()),
            "z": pa.array([1, None, 3], pa.float32()),
            "offset_ns": pa.array([0, 2**24 + 1, 123], pa.int64()),
        }
    )
    path = tmp_path / "sweep.feather"
    feather.write_feather(table, str(path))
    with pytest.warns(NonFinitePointsWarning, match=r"sweep\.feather: dropped 2 of 3"):
        pts, info = read_points(path, with_info=True)
    assert info.names == ("x", "y", "z", "intensity", "offset_ns")  # string column skipped
    np.testing.assert_array_equal(pts, [[1, 0.5, 1, 10, 0]])
    assert np.float32(2**24 + 1) == 2**24  # the documented float32 rounding of large integers


def test_npy_and_npz(tmp_path):
    pts = rng_points(30, 4).astype(np.float64)
    np.save(tmp_path / "a.npy", pts)
    back, info = read_points(tmp_path / "a.npy", with_info=True)
    np.testing.assert_array_equal(back, pts.astype(np.float32))
    assert info.names == ("x", "y", "z", "c3") and info.format == "npy"
    np.save(tmp_path / "f.npy", np.asfortranarray(pts[:, :3].astype(np.int16)))
    np.testing.assert_array_equal(read_points(tmp_path / "f.npy"), pts[:, :3].astype(np.int16))

    np.savez(tmp_path / "one.npz", scan=pts)
    np.testing.assert_array_equal(read_points(tmp_path / "one.npz"), pts.astype(np.float32))
    np.savez(tmp_path / "keyed.npz", points=pts[:, :3], labels=np.arange(30))
    assert read_points(tmp_path / "keyed.npz").shape == (30, 3)
    np.savez(tmp_path / "two.npz", a=pts, b=pts)
    with pytest.raises(PointFileError, match=r"two\.npz.*2 arrays \(a, b\).*'points'"):
        read_points(tmp_path / "two.npz")


@pytest.mark.parametrize(
    "array, message",
    [
        (np.zeros(5), r"shape \(N, C >= 3\)"),
        (np.zeros((5, 2)), r"got \(5, 2\)"),
        (np.array([["a", "b", "c"]]), "real numbers"),
        (np.zeros(3, [("x", "f4"), ("y", "f4"), ("z", "f4")]), "real numbers"),
    ],
)
def test_npy_bad_arrays(tmp_path, array, message):
    np.save(tmp_path / "bad.npy", array)
    with pytest.raises(PointFileError, match=r"bad\.npy.*" + message):
        read_points(tmp_path / "bad.npy")


def test_npy_object_arrays_are_refused(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([[1, None, 3]], dtype=object), allow_pickle=True)
    with pytest.raises(PointFileError, match=r"obj\.npy.*objects"):
        read_points(tmp_path / "obj.npy")
    np.savez(tmp_path / "obj.npz", points=np.array([[1, None, 3]], dtype=object))
    with pytest.raises(PointFileError, match=r"obj\.npz"):
        read_points(tmp_path / "obj.npz")


def test_las_needs_laspy(tmp_path, monkeypatch):
    path = tmp_path / "a.las"
    path.write_bytes(b"LASF")
    monkeypatch.setitem(sys.modules, "laspy", None)  # makes `import laspy` fail
    with pytest.raises(ImportError, match=r"pip install laspy.*lidarreg\[io\]"):
        read_points(path)


def test_feather_needs_pyarrow(tmp_path, monkeypatch):
    path = tmp_path / "a.feather"
    path.write_bytes(b"ARROW1")
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.feather", None)
    with pytest.raises(ImportError, match=r"pip install pyarrow.*lidarreg\[io\]"):
        read_points(path)


def test_las_adapter_with_a_stand_in_laspy(tmp_path, monkeypatch):
    """Checks our use of the laspy 2 API (read, scaled x/y/z, point_format.dimension_names, las[name])."""
    n = 4
    dims = {"X": np.arange(n) * 1000, "Y": np.zeros(n), "Z": np.zeros(n),
            "intensity": np.array([1, 2, 3, 4], np.uint16), "classification": np.array([2, 2, 1, 0], np.uint8),
            "gps_time": np.array([1.0, 2.0, np.nan, 4.0])}  # fmt: skip

    class FakeLas:
        x = np.array([100.001, 100.002, 100.003, np.nan])
        y = np.array([1.0, 2.0, 3.0, 4.0])
        z = np.array([-1.0, -2.0, -3.0, -4.0])
        point_format = types.SimpleNamespace(dimension_names=iter(dims))

        def __getitem__(self, name):
            return dims[name]

    fake = types.ModuleType("laspy")
    fake.read = lambda p: FakeLas()
    monkeypatch.setitem(sys.modules, "laspy", fake)
    path = tmp_path / "a.LAZ"
    path.write_bytes(b"LASF")
    with pytest.warns(NonFinitePointsWarning):
        pts, info = read_points(path, with_info=True)
    assert info.format == "laz" and info.names == ("x", "y", "z", "intensity", "classification", "gps_time")
    np.testing.assert_array_equal(pts[:, 0], FakeLas.x[:3].astype(np.float32))
    np.testing.assert_array_equal(pts[:, 3:5], [[1, 2], [2, 2], [3, 1]])
    assert np.isnan(pts[2, 5])  # NaN outside x, y, z is kept


def test_las_real_laspy(tmp_path):
    laspy = pytest.importorskip("laspy", reason="laspy (optional extra lidarreg[io]) is not installed")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([0.01, 0.01, 0.01])
    header.offsets = np.array([0.0, 0.0, 0.0])
    las = laspy.LasData(header)
    las.x = np.array([1.25, 2.5, -3.75])
    las.y = np.array([0.0, 1.0, 2.0])
    las.z = np.array([10.0, 20.0, 30.0])
    las.intensity = np.array([5, 6, 7])
    las.write(str(tmp_path / "a.las"))
    pts, info = read_points(tmp_path / "a.las", with_info=True)
    assert info.names[:4] == ("x", "y", "z", "intensity")
    np.testing.assert_allclose(pts[:, :4], [[1.25, 0, 10, 5], [2.5, 1, 20, 6], [-3.75, 2, 30, 7]])


# ---------------------------------------------------------------- bad input


def test_kitti_bin_truncated(tmp_path):
    path = tmp_path / "000007.bin"
    path.write_bytes(np.zeros((10, 4), "<f4").tobytes() + b"\0" * 7)
    with pytest.raises(TruncatedFileError, match=r"000007\.bin.*expected 176 bytes, got 167 bytes") as e:
        read_points(path)
    assert isinstance(e.value, ValueError)
    assert (e.value.expected_bytes, e.value.actual_bytes) == (176, 167)
    nus = tmp_path / "s.pcd.bin"
    nus.write_bytes(b"\0" * 32)  # a KITTI-sized file given the nuScenes name: 32 % 20 != 0
    with pytest.raises(TruncatedFileError, match=r"s\.pcd\.bin.*expected 40 bytes, got 32 bytes.*5 float32"):
        read_points(nus)


@pytest.mark.parametrize("enc", ["binary", "binary_compressed"])
def test_pcd_truncated(tmp_path, enc):
    pts = rng_points(50, 4)
    path = tmp_path / "t.pcd"
    write_points(path, pts, encoding=enc)
    full = path.read_bytes()
    path.write_bytes(full[:-5])
    with pytest.raises(TruncatedFileError, match=rf"t\.pcd.*expected {len(full)} bytes, got {len(full) - 5} bytes"):
        read_points(path)


def test_pcd_compressed_stream_corrupt(tmp_path):
    path = tmp_path / "c.pcd"
    write_points(path, rng_points(50, 4), encoding="binary_compressed")
    raw = bytearray(path.read_bytes())
    start = raw.index(b"DATA binary_compressed\n") + 23
    raw[start + 4 : start + 8] = struct.pack("<I", 12)  # lie about the uncompressed size
    path.write_bytes(bytes(raw))
    with pytest.raises(PointFileError, match=r"c\.pcd.*expands to 12 bytes.*need 800"):
        read_points(path)


def test_ply_truncated(tmp_path):
    path = tmp_path / "t.ply"
    write_points(path, rng_points(50, 4))
    full = path.read_bytes()
    path.write_bytes(full[:-1])
    with pytest.raises(TruncatedFileError, match=rf"t\.ply.*expected {len(full)} bytes, got {len(full) - 1}"):
        read_points(path)
    # a face element with lists before the vertices that runs off the end
    path.write_bytes(_ply(["element face 2", "property list uchar int idx", "element vertex 0",
                           "property float x", "property float y", "property float z"],
                          "binary_little_endian") + bytes([3]) + b"\0" * 12 + bytes([3]) + b"\0" * 4)  # fmt: skip
    with pytest.raises(TruncatedFileError, match=r"element 'face'"):
        read_points(path)


def test_npy_truncated(tmp_path):
    path = tmp_path / "t.npy"
    np.save(path, np.zeros((10, 3), np.float32))
    full = path.read_bytes()
    path.write_bytes(full[:-4])
    with pytest.raises(TruncatedFileError, match=rf"t\.npy.*expected {len(full)} bytes, got {len(full) - 4}"):
        read_points(path)


def test_unknown_extension_lists_supported(tmp_path):
    path = tmp_path / "scan.xyz"
    path.write_text("1 2 3\n")
    with pytest.raises(UnsupportedFormatError, match=r"scan\.xyz.*'\.xyz'.*\.bin, \.pcd\.bin, \.pcd, \.ply") as e:
        read_points(path)
    assert isinstance(e.value, ValueError)
    with pytest.raises(ValueError, match=r"'\(none\)'"):
        read_points(tmp_path / "noext")
    with pytest.raises(UnsupportedFormatError, match=r"writable: \.bin, \.pcd\.bin, \.npy, \.pcd, \.ply"):
        write_points(tmp_path / "a.feather", np.zeros((1, 3)))


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nothere\.pcd"):
        read_points(tmp_path / "nothere.pcd")


@pytest.mark.parametrize(
    "header, message",
    [
        ("VERSION 0.7\nSIZE 4 4 4\nTYPE F F F\nPOINTS 0\nDATA binary\n", "no FIELDS line"),
        ("FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 0\nDATA binary\n", "3 FIELDS but 2 SIZE"),
        ("FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 0\nDATA binary\n", "unsupported TYPE F with SIZE 3"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F Q\nPOINTS 0\nDATA binary\n", "unsupported TYPE Q"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 0\nDATA zip\n", "DATA 'zip' is not one of"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS many\nDATA binary\n", "POINTS must be integers"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nHEIGHT 2\nPOINTS 5\nDATA binary\n", "POINTS 5 != WIDTH 3"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nDATA binary\n", "neither POINTS nor WIDTH"),
        ("FIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 0\nDATA binary\n", "no z channel"),
        ("FIELDS x y z x\nSIZE 4 4 4 4\nTYPE F F F F\nPOINTS 0\nDATA binary\n", "'x' appears twice"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 2 1 1\nPOINTS 0\nDATA binary\n", "'x' must be scalar"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 0\n", "no DATA line"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n4 5\n", "bad PCD ascii data"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n", "1 rows of 3 values"),
    ],
)
def test_pcd_malformed_headers(tmp_path, header, message):
    path = tmp_path / "bad.pcd"
    path.write_bytes(header.encode())
    with pytest.raises(PointFileError, match=r"bad\.pcd: .*" + message):
        read_points(path)


@pytest.mark.parametrize(
    "content, message",
    [
        (b"PLY\nformat ascii 1.0\nend_header\n", "not a PLY file"),
        (b"ply\nelement vertex 0\nproperty float x\nend_header\n", "no format line"),
        (b"ply\nformat binary_middle_endian 1.0\nend_header\n", "format must be one of"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no end_header"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n", "bad PLY property"),
        (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", "property before any element"),
        (b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no vertex element"),
        (b"ply\nformat ascii 1.0\nelement vertex -1\nend_header\n", "bad PLY element"),
        (b"ply\nformat ascii 1.0\nbogus line\nend_header\n", "unknown PLY header line"),
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n1 2 3\n4 5\n", "ends early: 2 vertices x 3 values expected, 5 values found"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n1 2 abc\n", "bad number"),
    ],
)  # fmt: skip
def test_ply_malformed_headers(tmp_path, content, message):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(PointFileError, match=r"bad\.ply: .*" + message):
        read_points(path)


def test_corrupt_feather_and_npz(tmp_path):
    pytest.importorskip("pyarrow")
    (tmp_path / "bad.feather").write_bytes(b"not arrow at all")
    with pytest.raises(PointFileError, match=r"bad\.feather: not a readable Feather file"):
        read_points(tmp_path / "bad.feather")
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(PointFileError, match=r"bad\.npz"):
        read_points(tmp_path / "bad.npz")
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPX")
    with pytest.raises(PointFileError, match=r"bad\.npy: not a valid \.npy"):
        read_points(tmp_path / "bad.npy")


# ---------------------------------------------------------------- empty files, non-finite points


@pytest.mark.parametrize(
    "suffix, encoding, channels",
    [(".bin", None, 4), (".pcd.bin", None, 5), (".npy", None, 3), (".pcd", "binary", 4), (".pcd", "ascii", 4),
     (".pcd", "binary_compressed", 6), (".ply", "binary_little_endian", 4), (".ply", "ascii", 3)],
)  # fmt: skip
def test_empty_files_give_zero_rows(tmp_path, suffix, encoding, channels):
    path = tmp_path / f"empty{suffix}"
    write_points(path, np.zeros((0, channels)), encoding=encoding)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pts, info = read_points(path, with_info=True)
    assert pts.shape == (0, channels) and pts.dtype == np.float32
    assert (info.num_points_in_file, info.dropped_nonfinite) == (0, 0)


def test_nonfinite_points_dropped_counted_and_warned(tmp_path):
    pts = rng_points(10, 4)
    pts[2, 0] = np.nan
    pts[5, 2] = np.inf
    pts[7, 1] = -np.inf
    pts[8, 3] = np.nan  # NaN intensity: kept
    keep = np.ones(10, bool)
    keep[[2, 5, 7]] = False
    for name in ("nan.bin", "nan.pcd", "nan.ply", "nan.npy"):
        path = tmp_path / name
        write_points(path, pts)
        with pytest.warns(NonFinitePointsWarning) as record:
            back, info = read_points(path, with_info=True)
        assert len(record) == 1
        message = str(record[0].message)
        assert str(path) in message and "dropped 3 of 10" in message
        assert record[0].filename == __file__  # points at the caller
        assert (info.num_points_in_file, info.dropped_nonfinite, info.num_points) == (10, 3, 7)
        np.testing.assert_array_equal(back, pts[keep])
        assert np.isnan(back[-2, 3])


def test_no_warning_when_all_points_finite(tmp_path):
    write_points(tmp_path / "ok.bin", rng_points(5, 4))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_points(tmp_path / "ok.bin").shape == (5, 4)


def test_float64_overflow_becomes_inf_and_is_dropped(tmp_path):
    np.save(tmp_path / "big.npy", np.array([[1e300, 0, 0], [1, 2, 3]]))
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        pts, info = read_points(tmp_path / "big.npy", with_info=True)
    assert [r.category for r in record] == [NonFinitePointsWarning]
    np.testing.assert_array_equal(pts, [[1, 2, 3]])


# ---------------------------------------------------------------- dispatch, writer validation


def test_extensions_are_case_insensitive_and_pcd_bin_first(tmp_path):
    pts = rng_points(4, 5)
    write_points(tmp_path / "S.PCD.BIN", pts)
    pts_back, info = read_points(tmp_path / "S.PCD.BIN", with_info=True)
    assert info.format == "nuscenes_bin" and pts_back.shape == (4, 5)
    write_points(tmp_path / "K.Bin", pts[:, :4])
    assert read_points(tmp_path / "K.Bin", with_info=True)[1].format == "kitti_bin"
    write_points(tmp_path / "P.PCD", pts, encoding="ascii")
    np.testing.assert_array_equal(read_points(tmp_path / "P.PCD"), pts)
    assert set(SUPPORTED_EXTENSIONS) == set(_READERS)
    assert set(WRITABLE_EXTENSIONS) <= set(SUPPORTED_EXTENSIONS)


def test_info_is_frozen(tmp_path):
    write_points(tmp_path / "a.npy", np.zeros((2, 3)))
    _, info = read_points(str(tmp_path / "a.npy"), with_info=True)
    assert info.path == str(tmp_path / "a.npy")
    with pytest.raises(AttributeError):
        info.path = "x"  # type: ignore[misc]


@pytest.mark.parametrize(
    "name, points, kwargs, message",
    [
        ("a.bin", np.zeros((2, 5)), {}, "exactly 4 channels"),
        ("a.pcd.bin", np.zeros((2, 4)), {}, "exactly 5 channels"),
        ("a.npy", np.zeros(3), {}, r"shape \(N, C >= 3\)"),
        ("a.pcd", np.zeros((2, 2)), {}, r"shape \(N, C >= 3\)"),
        ("a.pcd", np.zeros((2, 3), complex), {}, "real numbers"),
        ("a.pcd", np.zeros((2, 4)), {"names": ("x", "y", "z")}, "3 names for 4 channels"),
        ("a.pcd", np.zeros((2, 3)), {"names": ("y", "x", "z")}, "must start with x, y, z"),
        ("a.pcd", np.zeros((2, 4)), {"names": ("x", "y", "z", "a b")}, "identifiers"),
        ("a.pcd", np.zeros((2, 4)), {"names": ("x", "y", "z", "_")}, "identifiers"),
        ("a.pcd", np.zeros((2, 4)), {"names": ("x", "y", "z", "x")}, "duplicate"),
        ("a.pcd", np.zeros((2, 3)), {"encoding": "lz4"}, "PCD encoding must be one of"),
        ("a.ply", np.zeros((2, 3)), {"encoding": "binary_big_endian"}, "PLY encoding must be one of"),
        ("a.npy", np.zeros((2, 3)), {"encoding": "ascii"}, "only used for .pcd and .ply"),
    ],
)
def test_write_points_validation(tmp_path, name, points, kwargs, message):
    with pytest.raises(ValueError, match=message):
        write_points(tmp_path / name, points, **kwargs)


def test_empty_ascii_pcd_without_final_newline(tmp_path):
    path = tmp_path / "e.pcd"
    path.write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 0\nDATA ascii")
    assert read_points(path).shape == (0, 3)


EXACT_COUNTS = {
    "kitti_hdl64_6frames/000000.bin": (124_668, 4),
    "kitti_hdl64_6frames/000001.bin": (124_605, 4),
    "kitti_hdl64_6frames/000002.bin": (124_478, 4),
    "kitti_hdl64_6frames/000003.bin": (124_167, 4),
    "kitti_hdl64_6frames/000004.bin": (123_969, 4),
    "kitti_hdl64_6frames/000005.bin": (123_924, 4),
    "nuscenes_sweep/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin": (34_688, 5),
    "av2_pair/sensors/lidar/315966265259836000.feather": (99_229, 6),
    "av2_pair/sensors/lidar/315966265360032000.feather": (99_466, 6),
    "argoverse1_sweep/PC_315971347819783000.ply": (91_083, 5),
    "fastgicp_pcd/251370668.pcd": (69_088, 4),
    "fastgicp_pcd/251371071.pcd": (69_792, 4),
}


@pytest.mark.parametrize("rel", sorted(EXACT_COUNTS))
def test_exact_point_counts_and_channels_of_every_real_file(rel):
    if rel.endswith(".feather"):
        pytest.importorskip("pyarrow", reason="pyarrow reads the Argoverse 2 feather files")
    pts, info = read_points(data_file(rel), with_info=True)
    assert pts.shape == EXACT_COUNTS[rel]
    assert len(info.names) == pts.shape[1] and info.names[:3] == ("x", "y", "z")
    assert info.dropped_nonfinite == 0 and np.isfinite(pts[:, :3]).all()
