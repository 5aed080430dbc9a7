"""Every reader: round trips through files written here, field layouts, NaN dropping and bad input."""

from __future__ import annotations

import logging
import struct
import zipfile
from pathlib import Path

import laspy
import numpy as np
import pytest

from findernet.errors import ConfigError, FinderNetError, ScanReadError, UnsupportedFormatError
from findernet.io import read_scan, supported_extensions
from findernet.io.kitti import write_kitti_bin
from findernet.io.pcd import lzf_pack, write_pcd
from findernet.io.ply import write_ply


@pytest.fixture
def cloud() -> np.ndarray:
    rng = np.random.default_rng(7)
    pts = rng.normal(scale=20.0, size=(257, 4)).astype(np.float32)
    pts[:, 3] = rng.uniform(0, 1, 257)
    return pts


def pcd_bytes(columns: list[tuple[str, str, np.ndarray]], data: str, header_extra: str = "") -> bytes:
    """A PCD file from (name, numpy dtype, N x COUNT values) columns, in the given order and DATA type."""
    n = len(columns[0][2])
    kinds = {"f": "F", "i": "I", "u": "U"}
    dts = [np.dtype(dt) for _, dt, _ in columns]
    counts = [1 if v.ndim == 1 else v.shape[1] for _, _, v in columns]
    header = (
        f"# hand-made\nVERSION 0.7\nFIELDS {' '.join(c[0] for c in columns)}\n"
        f"SIZE {' '.join(str(d.itemsize) for d in dts)}\nTYPE {' '.join(kinds[d.kind] for d in dts)}\n"
        f"COUNT {' '.join(map(str, counts))}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"{header_extra}POINTS {n}\nDATA {data}\n"
    ).encode()
    values = [v.reshape(n, -1).astype(dt) for (_, _, v), dt in zip(columns, dts, strict=True)]
    if data == "ascii":
        rows = [" ".join(" ".join(repr(x.item()) for x in v[k]) for v in values) for k in range(n)]
        return header + ("\n".join(rows) + "\n").encode()
    if data == "binary":
        layout = enumerate(zip(dts, counts, strict=True))
        record = np.dtype([(f"c{k}", d.newbyteorder("<"), (c,)) for k, (d, c) in layout])
        rec = np.zeros(n, record)
        for k, v in enumerate(values):
            rec[f"c{k}"] = v
        return header + rec.tobytes()
    plain = b"".join(np.ascontiguousarray(v, v.dtype.newbyteorder("<")).tobytes() for v in values)
    packed = lzf_pack(plain)
    return header + struct.pack("<II", len(packed), len(plain)) + packed


# ---- round trips -------------------------------------------------------------------------------


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip(tmp_path, cloud, data):
    write_pcd(tmp_path / "c.pcd", cloud, data)
    np.testing.assert_array_equal(read_scan(tmp_path / "c.pcd"), cloud)


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_any_field_order_types_counts_and_padding(tmp_path, cloud, data):
    n = len(cloud)
    columns = [
        ("rgb", "u4", np.arange(n)),
        ("reflectance", "u2", np.round(cloud[:, 3] * 1000)),
        ("z", "f8", cloud[:, 2]),
        ("_", "u1", np.zeros((n, 3))),
        ("normal", "f4", np.ones((n, 3))),
        ("y", "f4", cloud[:, 1]),
        ("x", "f4", np.stack([cloud[:, 0], -cloud[:, 0]], axis=1)),  # COUNT 2: the first element is x
    ]
    (tmp_path / "c.pcd").write_bytes(pcd_bytes(columns, data))
    got = read_scan(tmp_path / "c.pcd")
    np.testing.assert_array_equal(got[:, :3], cloud[:, :3])
    np.testing.assert_array_equal(got[:, 3], np.round(cloud[:, 3] * 1000))


def test_pcd_without_intensity_and_short_i_name(tmp_path, cloud):
    (tmp_path / "a.pcd").write_bytes(
        pcd_bytes([("x", "f4", cloud[:, 0]), ("y", "f4", cloud[:, 1]), ("z", "f4", cloud[:, 2])], "binary")
    )
    got = read_scan(tmp_path / "a.pcd")
    np.testing.assert_array_equal(got[:, :3], cloud[:, :3])
    assert np.all(got[:, 3] == 0)
    (tmp_path / "b.pcd").write_bytes(
        pcd_bytes(
            [
                ("i", "u1", np.full(len(cloud), 9)),
                ("x", "f4", cloud[:, 0]),
                ("y", "f4", cloud[:, 1]),
                ("z", "f4", cloud[:, 2]),
            ],
            "ascii",
        )
    )
    assert np.all(read_scan(tmp_path / "b.pcd")[:, 3] == 9)


def test_pcd_organized_cloud_with_crlf_header(tmp_path):
    text = (
        "VERSION .7\r\nFIELDS x y z\r\nSIZE 4 4 4\r\nTYPE F F F\r\nWIDTH 2\r\nHEIGHT 2\r\n"
        "POINTS 4\r\nDATA ascii\r\n1 2 3\r\n4 5 6\r\n7 8 9\r\n10 11 12\r\n"
    )
    (tmp_path / "o.pcd").write_text(text, newline="")
    np.testing.assert_array_equal(read_scan(tmp_path / "o.pcd")[:, 2], [3, 6, 9, 12])


def test_pcd_hand_assembled_lzf_stream(tmp_path):
    # liblzf stream for the x, y, z columns of 4 uint8 points: literal 1 2 3 4, back reference (length 8,
    # distance 4, overlapping: repeats the last 4 bytes twice).
    stream = bytes([3, 1, 2, 3, 4, (6 << 5) | 0, 3])
    header = b"FIELDS x y z\nSIZE 1 1 1\nTYPE U U U\nWIDTH 4\nPOINTS 4\nDATA binary_compressed\n"
    (tmp_path / "l.pcd").write_bytes(header + struct.pack("<II", len(stream), 12) + stream)
    np.testing.assert_array_equal(read_scan(tmp_path / "l.pcd"), [[k, k, k, 0] for k in (1, 2, 3, 4)])


def test_pcd_incompressible_binary_compressed_round_trip(tmp_path):
    noise = np.random.default_rng(3).integers(0, 2**32, size=(300, 4), dtype=np.uint32).view(np.float32)
    noise[~np.isfinite(noise)] = 0  # LZF output longer than its input must still be written
    write_pcd(tmp_path / "r.pcd", noise, "binary_compressed")
    np.testing.assert_array_equal(read_scan(tmp_path / "r.pcd"), noise)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_round_trip(tmp_path, cloud, fmt):
    write_ply(tmp_path / "c.ply", cloud, fmt)
    np.testing.assert_array_equal(read_scan(tmp_path / "c.ply"), cloud)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_mixed_types_any_order_and_faces_first(tmp_path, cloud, fmt):
    n = len(cloud)
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    header = (
        f"ply\nformat {fmt} 1.0\ncomment faces come first\nelement face 2\n"
        "property list uchar int vertex_indices\nproperty uchar flag\n"
        f"element vertex {n}\nproperty double z\nproperty uchar red\nproperty ushort intensity\n"
        "property float y\nproperty float x\nend_header\n"
    )
    intensity = np.arange(n) % 500
    faces = [[0, 1, 2], [3, 4, 5, 6]]
    if order is None:
        body = "".join(f"{len(f)} {' '.join(map(str, f))} 1\n" for f in faces)
        body += "".join(
            f"{repr(float(cloud[k, 2]))} 7 {intensity[k]} {repr(float(cloud[k, 1]))} {repr(float(cloud[k, 0]))}\n"
            for k in range(n)
        )
        data = header.encode() + body.encode()
    else:
        data = header.encode()
        for f in faces:
            data += struct.pack(f"{order}B{len(f)}iB", len(f), *f, 1)
        rows = np.zeros(
            n,
            np.dtype([("z", order + "f8"), ("r", "u1"), ("i", order + "u2"), ("y", order + "f4"), ("x", order + "f4")]),
        )
        rows["z"], rows["r"], rows["i"], rows["y"], rows["x"] = cloud[:, 2], 7, intensity, cloud[:, 1], cloud[:, 0]
        data += rows.tobytes() + b"trailing element data is ignored"
    (tmp_path / "m.ply").write_bytes(data)
    got = read_scan(tmp_path / "m.ply")
    np.testing.assert_array_equal(got[:, :3], cloud[:, :3])
    np.testing.assert_array_equal(got[:, 3], intensity)


def test_ply_cr_line_ends_and_vertex_list_property(tmp_path):
    header = (
        "ply\rformat ascii 1.0\relement vertex 2\rproperty float x\rproperty float y\rproperty float z\r"
        "property list uchar float normal\rproperty uchar intensity\rend_header\r"
    )
    (tmp_path / "l.ply").write_bytes((header + "1 2 3 3 0 0 1 9\r4 5 6 1 0 7\r").encode())
    np.testing.assert_array_equal(read_scan(tmp_path / "l.ply"), [[1, 2, 3, 9], [4, 5, 6, 7]])
    listed_x = header.replace("property float x", "property list uchar float x")
    (tmp_path / "x.ply").write_bytes((listed_x + "1 1 2 3 3 0 0 1 9\r1 4 5 6 1 0 7\r").encode())
    with pytest.raises(ScanReadError, match="x.ply: PLY vertex property x is a list"):
        read_scan(tmp_path / "x.ply")


@pytest.mark.parametrize("columns", [3, 4])
def test_npy_round_trip(tmp_path, cloud, columns):
    np.save(tmp_path / "c.npy", cloud[:, :columns].astype(np.float64))
    got = read_scan(tmp_path / "c.npy")
    np.testing.assert_array_equal(got[:, :columns], cloud[:, :columns])
    assert got.shape == (len(cloud), 4) and got.dtype == np.float32


def test_npy_fortran_order_and_structured(tmp_path, cloud):
    np.save(tmp_path / "f.npy", np.asfortranarray(cloud))
    np.testing.assert_array_equal(read_scan(tmp_path / "f.npy"), cloud)
    rec = np.zeros(len(cloud), [("intensity", "f4"), ("z", "f4"), ("ring", "u2"), ("y", "f4"), ("x", "f4")])
    rec["x"], rec["y"], rec["z"], rec["intensity"] = cloud[:, 0], cloud[:, 1], cloud[:, 2], cloud[:, 3]
    np.save(tmp_path / "s.npy", rec)
    np.testing.assert_array_equal(read_scan(tmp_path / "s.npy"), cloud)


def test_npz_points_key_or_single_array(tmp_path, cloud):
    np.savez_compressed(tmp_path / "k.npz", meta=np.arange(3), points=cloud)
    np.testing.assert_array_equal(read_scan(tmp_path / "k.npz"), cloud)
    np.savez(tmp_path / "one.npz", scan=cloud)
    np.testing.assert_array_equal(read_scan(tmp_path / "one.npz"), cloud)
    np.savez(tmp_path / "two.npz", a=cloud, b=cloud)
    with pytest.raises(ScanReadError, match="which one is the cloud"):
        read_scan(tmp_path / "two.npz")


def test_npy_refuses_pickled_objects(tmp_path):
    np.save(tmp_path / "o.npy", np.array([[1, 2, 3]], dtype=object), allow_pickle=True)
    with pytest.raises(ScanReadError, match="never unpickled"):
        read_scan(tmp_path / "o.npy")


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_round_trip_scales_intensity(tmp_path, cloud, suffix):
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = np.full(3, 1e-3), np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud[:, 0], cloud[:, 1], cloud[:, 2]
    raw_intensity = (np.arange(len(cloud)) * 250 % 65536).astype(np.uint16)
    las.intensity = raw_intensity
    las.write(tmp_path / f"c{suffix}")
    got = read_scan(tmp_path / f"c{suffix}")
    np.testing.assert_allclose(got[:, :3], cloud[:, :3], atol=6e-4)
    np.testing.assert_allclose(got[:, 3], raw_intensity / 65535.0, rtol=1e-6)
    assert got[:, 3].max() <= 1.0


def test_kitti_bin_round_trip(tmp_path, cloud):
    write_kitti_bin(tmp_path / "000000.bin", cloud)
    np.testing.assert_array_equal(read_scan(tmp_path / "000000.bin"), cloud)


def test_every_format_is_registered():
    assert {".bin", ".pcd", ".ply", ".npy", ".npz", ".las", ".laz"} <= set(supported_extensions())


def test_real_kitti_frame_zero(kitti_head):
    points = read_scan(kitti_head / "velodyne" / "000000.bin")
    assert points.shape == (124668, 4) and points.dtype == np.float32
    assert -78.2 < points[:, 0].min() < -78.0 and 0 <= points[:, 3].min() and points[:, 3].max() < 1


@pytest.mark.parametrize("data", ["binary", "binary_compressed"])
def test_real_kitti_frame_through_pcd(tmp_path, kitti_head, data):
    points = read_scan(kitti_head / "velodyne" / "000000.bin")
    write_pcd(tmp_path / "k.pcd", points, data)
    np.testing.assert_array_equal(read_scan(tmp_path / "k.pcd"), points)


# ---- NaN / Inf -----------------------------------------------------------------------------------


def _write_any(path: Path, pts: np.ndarray) -> None:
    suffix = path.suffix
    if suffix == ".pcd":
        write_pcd(path, pts, "binary")
    elif suffix == ".ply":
        write_ply(path, pts)
    elif suffix == ".npy":
        np.save(path, pts)
    else:
        write_kitti_bin(path, pts)


@pytest.mark.parametrize("suffix", [".bin", ".pcd", ".ply", ".npy"])
def test_nan_and_inf_rows_are_dropped_and_counted(tmp_path, cloud, suffix, caplog):
    bad = cloud.copy()
    bad[[3, 10, 11], 0] = np.nan
    bad[20, 2] = np.inf
    bad[30, 3] = -np.inf
    _write_any(tmp_path / f"n{suffix}", bad)
    with caplog.at_level(logging.WARNING, logger="findernet.io"):
        result = read_scan(tmp_path / f"n{suffix}", return_dropped=True)
    assert result.dropped == 5
    keep = np.ones(len(cloud), bool)
    keep[[3, 10, 11, 20, 30]] = False
    np.testing.assert_array_equal(result.points, cloud[keep])
    assert "dropped 5 of 257 points" in caplog.text and f"n{suffix}" in caplog.text
    np.testing.assert_array_equal(read_scan(tmp_path / f"n{suffix}"), cloud[keep])


def test_pcd_ascii_nan_and_double_overflow_are_dropped(tmp_path):
    text = (
        "FIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n"
        "1 2 3\nnan nan nan\n1e300 0 0\n"
    )
    (tmp_path / "n.pcd").write_text(text)
    points, dropped = read_scan(tmp_path / "n.pcd", return_dropped=True)
    assert dropped == 2
    np.testing.assert_array_equal(points, [[1, 2, 3, 0]])


def test_clean_scan_reports_zero_dropped(tmp_path, cloud):
    write_kitti_bin(tmp_path / "c.bin", cloud)
    assert read_scan(tmp_path / "c.bin", return_dropped=True).dropped == 0


# ---- bad input -----------------------------------------------------------------------------------


def test_truncated_kitti_bin(tmp_path, cloud):
    (tmp_path / "t.bin").write_bytes(cloud.tobytes()[:-6])
    with pytest.raises(ScanReadError, match=r"t\.bin.*not a multiple of 16"):
        read_scan(tmp_path / "t.bin")


def test_unknown_extension(tmp_path):
    (tmp_path / "scan.xyz").write_text("1 2 3\n")
    with pytest.raises(UnsupportedFormatError, match=r"scan\.xyz.*unknown extension '\.xyz'.*\.pcd"):
        read_scan(tmp_path / "scan.xyz")


@pytest.mark.parametrize("suffix", [".bin", ".pcd", ".ply", ".npy", ".npz", ".las", ".laz"])
def test_missing_and_empty_files(tmp_path, suffix):
    with pytest.raises(ScanReadError, match=f"nothing{suffix}: no such file"):
        read_scan(tmp_path / f"nothing{suffix}")
    (tmp_path / f"empty{suffix}").write_bytes(b"")
    with pytest.raises(ScanReadError, match=f"empty{suffix}: empty file"):
        read_scan(tmp_path / f"empty{suffix}")
    (tmp_path / f"dir{suffix}").mkdir()
    with pytest.raises(ScanReadError, match="not a regular file"):
        read_scan(tmp_path / f"dir{suffix}")


GOOD_HEADER = (
    "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n"
)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("DATA ascii\n", "", "no 'DATA' line"),
        ("SIZE 4 4 4\n", "SIZE 4 4\n", "3 FIELDS but 2 SIZE"),
        ("SIZE 4 4 4\n", "SIZE 4 four 4\n", "SIZE must be integers"),
        ("TYPE F F F\n", "TYPE F F Q\n", "unsupported TYPE Q SIZE 4"),
        ("COUNT 1 1 1\n", "COUNT 1 0 1\n", "COUNT values must be >= 1"),
        ("COUNT 1 1 1\n", "COUNT 1 1 1000000000000\n", "bytes per point"),
        ("WIDTH 2\n", "WIDTH -2\n", "WIDTH values must be >= 0"),
        ("WIDTH 2\n", "", "no WIDTH line"),
        ("FIELDS x y z\n", "FIELDS x y w\n", "no field z"),
        ("DATA ascii\n", "DATA zip\n", "DATA 'zip'"),
        ("HEIGHT 1\n", "HEIGHT 1\nHEIGHT 1\n", "HEIGHT appears twice"),
    ],
)
def test_malformed_pcd_header(tmp_path, old, new, message):
    (tmp_path / "h.pcd").write_text(GOOD_HEADER.replace(old, new) + "1 2 3\n4 5 6\n")
    with pytest.raises(ScanReadError, match=message) as info:
        read_scan(tmp_path / "h.pcd")
    assert "h.pcd" in str(info.value)


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_wrong_counts(tmp_path, cloud, data):
    write_pcd(tmp_path / "c.pcd", cloud, data)
    raw = (tmp_path / "c.pcd").read_bytes()
    for old, new in [
        (b"POINTS 257", b"POINTS 256"),
        (
            b"WIDTH 257\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 257",
            b"WIDTH 300\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 300",
        ),
    ]:
        (tmp_path / "w.pcd").write_bytes(raw.replace(old, new))
        with pytest.raises(ScanReadError, match="wrong counts|truncated") as info:
            read_scan(tmp_path / "w.pcd")
        assert "w.pcd" in str(info.value)


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_truncated_data(tmp_path, cloud, data):
    write_pcd(tmp_path / "c.pcd", cloud, data)
    raw = (tmp_path / "c.pcd").read_bytes()
    (tmp_path / "t.pcd").write_bytes(raw[:-40])
    with pytest.raises(ScanReadError, match="wrong counts|truncated|corrupt"):
        read_scan(tmp_path / "t.pcd")


def test_pcd_corrupt_lzf_stream(tmp_path, cloud):
    write_pcd(tmp_path / "c.pcd", cloud, "binary_compressed")
    raw = bytearray((tmp_path / "c.pcd").read_bytes())
    start = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") + 8
    raw[start] = 0xFF  # a back reference before any output exists
    (tmp_path / "z.pcd").write_bytes(bytes(raw))
    with pytest.raises(ScanReadError, match="corrupt PCD binary_compressed data"):
        read_scan(tmp_path / "z.pcd")


def test_pcd_non_numeric_ascii_value(tmp_path):
    (tmp_path / "v.pcd").write_text(GOOD_HEADER + "1 2 3\n4 five 6\n")
    with pytest.raises(ScanReadError, match="not a number"):
        read_scan(tmp_path / "v.pcd")


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("ply\n", "plx\n", "malformed PLY: line 1: expected 'ply'"),
        ("format binary_little_endian 1.0\n", "format binary_middle_endian 1.0\n", "don't understand format"),
        ("element vertex 257\n", "element vertex many\n", "expected integer count"),
        ("element vertex 257\n", "element vertex 300\n", "element 'vertex': row 257: early end-of-file"),
        ("element vertex 257\n", "element vertex 10000000000\n", "declares 10000000000 rows, the file has"),
        ("element vertex 257\n", "element vertex -1\n", "declares -1 rows"),
        ("property float x\n", "property quad x\n", "field type 'quad'"),
        ("property float z\n", "property float w\n", "no property z"),
        ("end_header\n", "", "no 'end_header' line"),
        ("element vertex 257\n", "element face 257\n", "no vertex element"),
    ],
)
def test_malformed_ply(tmp_path, cloud, old, new, message):
    write_ply(tmp_path / "c.ply", cloud)
    raw = (tmp_path / "c.ply").read_bytes()
    (tmp_path / "m.ply").write_bytes(raw.replace(old.encode(), new.encode(), 1))
    with pytest.raises(ScanReadError, match=message) as info:
        read_scan(tmp_path / "m.ply")
    assert "m.ply" in str(info.value)


def test_ply_ascii_wrong_counts(tmp_path, cloud):
    write_ply(tmp_path / "c.ply", cloud, "ascii")
    lines = (tmp_path / "c.ply").read_text().splitlines(keepends=True)
    lines[-1] = "1 2 3\n"
    (tmp_path / "w.ply").write_text("".join(lines))
    with pytest.raises(ScanReadError, match="row 256: property 'intensity': early end-of-line"):
        read_scan(tmp_path / "w.ply")


def test_npy_bad_shape_and_header(tmp_path, cloud):
    np.save(tmp_path / "s.npy", cloud[:, :2])
    with pytest.raises(ScanReadError, match=r"N x 3 or N x 4.*\(257, 2\)"):
        read_scan(tmp_path / "s.npy")
    raw = (tmp_path / "s.npy").read_bytes().replace(b"(257, 2)", b"(1e12,2)")
    (tmp_path / "h.npy").write_bytes(raw)
    with pytest.raises(ScanReadError, match="h.npy"):
        read_scan(tmp_path / "h.npy")
    np.save(tmp_path / "c.npy", cloud)
    raw = (tmp_path / "c.npy").read_bytes().replace(b"(257, 4)", b"(9999,4)")
    (tmp_path / "big.npy").write_bytes(raw)
    with pytest.raises(ScanReadError, match="declares shape"):
        read_scan(tmp_path / "big.npy")


def test_npz_not_a_zip_and_crc_error(tmp_path, cloud):
    (tmp_path / "x.npz").write_bytes(b"PK\x03\x04 not really a zip archive")
    with pytest.raises(ScanReadError, match="not a readable .npz"):
        read_scan(tmp_path / "x.npz")
    with zipfile.ZipFile(tmp_path / "c.npz", "w", zipfile.ZIP_STORED) as archive:
        with archive.open("points.npy", "w") as stream:
            np.save(stream, cloud)
    raw = bytearray((tmp_path / "c.npz").read_bytes())
    raw[200] ^= 0xFF  # inside the stored array: the CRC no longer matches
    (tmp_path / "crc.npz").write_bytes(bytes(raw))
    with pytest.raises(ScanReadError, match="crc.npz"):
        read_scan(tmp_path / "crc.npz")


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_declaring_more_points_than_present(tmp_path, cloud, suffix):
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.x, las.y, las.z = cloud[:, 0], cloud[:, 1], cloud[:, 2]
    las.write(tmp_path / f"c{suffix}")
    raw = bytearray((tmp_path / f"c{suffix}").read_bytes())
    raw[107:111] = struct.pack("<I", 10**9)  # legacy point count
    (tmp_path / f"w{suffix}").write_bytes(bytes(raw))
    with pytest.raises(ScanReadError, match=f"w\\{suffix}") as info:
        read_scan(tmp_path / f"w{suffix}")
    assert "1000000000" in str(info.value) or "corrupt" in str(info.value)


def test_las_garbage(tmp_path):
    (tmp_path / "g.las").write_bytes(b"LASF" + bytes(range(256)) * 2)
    with pytest.raises(FinderNetError, match="g.las"):
        read_scan(tmp_path / "g.las")


def test_writers_reject_unknown_layouts(tmp_path, cloud):
    with pytest.raises(ConfigError, match="binary_compressed"):
        write_pcd(tmp_path / "c.pcd", cloud, "zip")
    with pytest.raises(ConfigError, match="binary_big_endian"):
        write_ply(tmp_path / "c.ply", cloud, "binary")


def _laz_bytes(tmp_path, cloud) -> bytearray:
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.x, las.y, las.z = cloud[:, 0], cloud[:, 1], cloud[:, 2]
    las.write(tmp_path / "seed.laz")
    return bytearray((tmp_path / "seed.laz").read_bytes())


def test_laz_without_items_is_an_error_not_a_rust_panic(tmp_path, cloud):
    raw = _laz_bytes(tmp_path, cloud)
    record_data = raw.index(b"laszip encoded") - 2 + 54
    struct.pack_into("<H", raw, record_data + 32, 0)  # LASzip VLR: number of items
    (tmp_path / "p.laz").write_bytes(bytes(raw))
    with pytest.raises(ScanReadError, match="p.laz: corrupt LAZ"):
        read_scan(tmp_path / "p.laz")


def test_laz_corrupt_chunk_count_is_refused_before_allocation(tmp_path, cloud):
    raw = _laz_bytes(tmp_path, cloud)
    point_offset = struct.unpack_from("<I", raw, 96)[0]
    table_offset = struct.unpack_from("<q", raw, point_offset)[0]
    struct.pack_into("<I", raw, table_offset + 4, 3_000_000_000)
    (tmp_path / "c.laz").write_bytes(bytes(raw))
    with pytest.raises(ScanReadError, match="chunk table lists 3000000000 chunks"):
        read_scan(tmp_path / "c.laz")


def test_las_far_from_origin_warns_about_float32(tmp_path, cloud, caplog):
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets = np.array([500000.0, 4000000.0, 0.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud[:, 0] + 500000.0, cloud[:, 1] + 4000000.0, cloud[:, 2]
    las.write(tmp_path / "utm.las")
    with caplog.at_level(logging.WARNING, logger="findernet.io"):
        assert len(read_scan(tmp_path / "utm.las")) == len(cloud)
    assert "lose precision as float32" in caplog.text
