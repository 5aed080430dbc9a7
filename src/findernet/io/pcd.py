"""PCL ``.pcd`` point clouds: DATA ascii, binary and binary_compressed (LZF), any field order.

Fields ``x y z`` are required; the intensity is the first field named ``intensity``, ``i`` or
``reflectance`` (0 when there is none), passed through as stored.  SIZE / TYPE / COUNT are honoured:
fields of COUNT > 1 contribute their first element, padding fields (``_``) are skipped.

The header parser and the numpy decoding are ours, LZF is liblzf's C code (python-lzf): pypcd4 was
measured and rejected because it refuses headers PCL accepts (no COUNT line, VERSION other than .7,
COLUMNS, more than ten lines), reads short or over-long data without complaint and allocates the
uncompressed size a file declares before checking it against the header.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import lzf
import numpy as np

from findernet.errors import ConfigError, ScanReadError
from findernet.io.registry import as_xyzi, register_reader

INTENSITY_NAMES = ("intensity", "i", "reflectance")
_MAX_HEADER_BYTES = 1 << 16
_MAX_RECORD_BYTES = 1 << 20  # far above any real point layout; keeps numpy dtypes within C int sizes
_DTYPES = {
    ("F", 4): "<f4",
    ("F", 8): "<f8",
    ("I", 1): "<i1",
    ("I", 2): "<i2",
    ("I", 4): "<i4",
    ("I", 8): "<i8",
    ("U", 1): "<u1",
    ("U", 2): "<u2",
    ("U", 4): "<u4",
    ("U", 8): "<u8",
}
# One 3-byte LZF back-reference expands to at most 264 bytes: no valid stream inflates by more, so a
# larger declared size is refused before liblzf allocates it.
_LZF_MAX_RATIO = 88


@dataclass
class PcdHeader:
    """The parsed header; ``data_offset`` is the byte where the point data starts."""

    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    width: int
    height: int
    points: int
    data: str
    data_offset: int

    def record_dtype(self) -> np.dtype:
        """One point as a packed structured dtype (field k is named ``f{k}``: names may repeat)."""
        return np.dtype(
            [
                (f"f{k}", _DTYPES[(t, s)], (c,))
                for k, (t, s, c) in enumerate(zip(self.types, self.sizes, self.counts, strict=True))
            ]
        )

    def column(self, names) -> int | None:
        lowered = [f.lower() for f in self.fields]
        for name in names:
            if name in lowered:
                return lowered.index(name)
        return None


def _ints(path, key: str, values: list[str], minimum: int) -> list[int]:
    try:
        numbers = [int(v) for v in values]
    except ValueError:
        raise ScanReadError(path, f"malformed PCD header: {key} must be integers, got {' '.join(values)!r}") from None
    if any(n < minimum for n in numbers):
        raise ScanReadError(path, f"malformed PCD header: {key} values must be >= {minimum}, got {numbers}")
    return numbers


def parse_pcd_header(path, raw: bytes) -> PcdHeader:
    """Parse the header lines up to and including ``DATA``; raise ScanReadError on anything malformed."""
    entries: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0 or end > _MAX_HEADER_BYTES:
            raise ScanReadError(
                path,
                "malformed PCD header: no 'DATA' line"
                + ("" if end < 0 else f" within the first {_MAX_HEADER_BYTES} bytes"),
            )
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.upper()
        if key == "COLUMNS":  # PCD v.5 name of FIELDS
            key = "FIELDS"
        if key in entries:
            raise ScanReadError(path, f"malformed PCD header: {key} appears twice")
        entries[key] = values
        if key == "DATA":
            break
    for required in ("FIELDS", "SIZE", "TYPE", "WIDTH"):
        if required not in entries:
            raise ScanReadError(path, f"malformed PCD header: no {required} line")
    fields = entries["FIELDS"]
    sizes = _ints(path, "SIZE", entries["SIZE"], 1)
    types = [t.upper() for t in entries["TYPE"]]
    counts = _ints(path, "COUNT", entries["COUNT"], 1) if "COUNT" in entries else [1] * len(fields)
    if not fields or not len(fields) == len(sizes) == len(types) == len(counts):
        raise ScanReadError(
            path,
            f"malformed PCD header: {len(fields)} FIELDS but {len(sizes)} SIZE, "
            f"{len(types)} TYPE and {len(counts)} COUNT values",
        )
    for name, t, s in zip(fields, types, sizes, strict=True):
        if (t, s) not in _DTYPES:
            raise ScanReadError(path, f"malformed PCD header: field {name!r} has unsupported TYPE {t} SIZE {s}")
    record_bytes = sum(s * c for s, c in zip(sizes, counts, strict=True))
    if record_bytes > _MAX_RECORD_BYTES:
        raise ScanReadError(path, f"malformed PCD header: SIZE x COUNT gives {record_bytes} bytes per point")
    for key in ("WIDTH", "HEIGHT", "POINTS"):
        if key in entries and len(entries[key]) != 1:
            raise ScanReadError(path, f"malformed PCD header: {key} needs one value, got {entries[key]}")
    width = _ints(path, "WIDTH", entries["WIDTH"], 0)[0]
    height = _ints(path, "HEIGHT", entries.get("HEIGHT", ["1"]), 0)[0]
    points = _ints(path, "POINTS", entries["POINTS"], 0)[0] if "POINTS" in entries else width * height
    if points != width * height:
        raise ScanReadError(
            path,
            f"wrong counts in PCD header: POINTS {points} but WIDTH x HEIGHT = {width} x {height} = {width * height}",
        )
    data = entries["DATA"][0].lower() if entries["DATA"] else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise ScanReadError(path, f"malformed PCD header: DATA {data!r} is not ascii, binary or binary_compressed")
    header = PcdHeader(fields, sizes, types, counts, width, height, points, data, offset)
    missing = [axis for axis in "xyz" if header.column([axis]) is None]
    if missing:
        raise ScanReadError(path, f"PCD has no field {', '.join(missing)} (FIELDS {' '.join(fields)})")
    return header


def _decode_ascii(path, header: PcdHeader, body: bytes) -> list[np.ndarray]:
    """Columns (first element of each field) of the ascii body, parsed in one vectorised pass."""
    per_point = sum(header.counts)
    tokens = body.split()
    if len(tokens) != header.points * per_point:
        raise ScanReadError(
            path,
            f"wrong counts: PCD ascii data has {len(tokens)} values, header declares "
            f"{header.points} points x {per_point} values = {header.points * per_point}",
        )
    try:
        values = np.array(tokens, dtype=np.float64).reshape(header.points, per_point)
    except ValueError:
        raise ScanReadError(path, "PCD ascii data contains a value that is not a number") from None
    starts = np.concatenate([[0], np.cumsum(header.counts)[:-1]])
    return [values[:, s] for s in starts]


def _decode_records(header: PcdHeader, buf: bytes) -> list[np.ndarray]:
    records = np.frombuffer(buf, dtype=header.record_dtype(), count=header.points)
    return [records[f"f{k}"][:, 0] for k in range(len(header.fields))]


def _decode_columns(header: PcdHeader, buf: bytes) -> list[np.ndarray]:
    """binary_compressed stores each field contiguously for all points (structure of arrays)."""
    columns, offset = [], 0
    for t, s, c in zip(header.types, header.sizes, header.counts, strict=True):
        block = np.frombuffer(buf, dtype=_DTYPES[(t, s)], count=header.points * c, offset=offset)
        columns.append(block.reshape(header.points, c)[:, 0])
        offset += header.points * s * c
    return columns


def _inflate(path, packed: bytes, size: int) -> bytes:
    """LZF-decompress the binary_compressed block, which the header says holds exactly ``size`` bytes."""
    if size == 0:
        return b""
    try:
        inflated = lzf.decompress(packed, size)
    except ValueError as exc:
        raise ScanReadError(path, f"corrupt PCD binary_compressed data: {exc}") from None
    if inflated is None:
        raise ScanReadError(
            path, f"corrupt PCD binary_compressed data: LZF stream inflates past the declared {size} bytes"
        )
    if len(inflated) != size:
        raise ScanReadError(
            path,
            f"corrupt PCD binary_compressed data: LZF stream inflates to {len(inflated)} bytes, header declares {size}",
        )
    return inflated


@register_reader(".pcd")
def read_pcd(path: Path) -> np.ndarray:
    raw = Path(path).read_bytes()
    header = parse_pcd_header(path, raw)
    body = raw[header.data_offset :]
    record_size = header.record_dtype().itemsize
    expected = header.points * record_size
    if header.data == "ascii":
        columns = _decode_ascii(path, header, body)
    elif header.data == "binary":
        if len(body) < expected:
            raise ScanReadError(
                path,
                f"truncated PCD binary data: {len(body)} bytes, header declares "
                f"{header.points} points x {record_size} bytes = {expected}",
            )
        if len(body) - expected >= record_size:
            raise ScanReadError(
                path,
                f"wrong counts: PCD binary data holds {len(body) // record_size} points, "
                f"header declares {header.points}",
            )
        columns = _decode_records(header, body)
    else:
        if len(body) < 8:
            raise ScanReadError(path, "truncated PCD binary_compressed data: no size words after DATA")
        compressed_size, uncompressed_size = struct.unpack_from("<II", body)
        if compressed_size > len(body) - 8:
            raise ScanReadError(
                path,
                f"truncated PCD binary_compressed data: {len(body) - 8} bytes, "
                f"header declares {compressed_size} compressed bytes",
            )
        if uncompressed_size != expected:
            raise ScanReadError(
                path,
                f"wrong counts: compressed block inflates to {uncompressed_size} bytes, "
                f"header declares {header.points} points x {record_size} bytes = {expected}",
            )
        if uncompressed_size > _LZF_MAX_RATIO * compressed_size + 264:
            raise ScanReadError(
                path,
                f"corrupt PCD binary_compressed data: {compressed_size} bytes cannot inflate to {uncompressed_size}",
            )
        inflated = _inflate(path, body[8 : 8 + compressed_size], uncompressed_size)
        columns = _decode_columns(header, inflated)
    intensity = header.column(INTENSITY_NAMES)
    picked = [columns[header.column([axis])] for axis in "xyz"]
    picked.append(columns[intensity] if intensity is not None else np.zeros(header.points))
    with np.errstate(over="ignore", invalid="ignore"):
        return np.stack([c.astype(np.float32) for c in picked], axis=1)


def lzf_pack(plain: bytes) -> bytes:
    """LZF-compress one block; incompressible data may grow by a byte per 32, which liblzf must be allowed."""
    return lzf.compress(plain, len(plain) + len(plain) // 32 + 16) if plain else b""


def write_pcd(path, points: np.ndarray, data: str = "binary") -> None:
    """Write N x 3 / N x 4 points as a PCD v0.7 file (fields x y z intensity, float32) readable by PCL."""
    pts = as_xyzi(points)
    if data not in ("ascii", "binary", "binary_compressed"):
        raise ConfigError(f"data must be ascii, binary or binary_compressed, got {data!r}")
    n = len(pts)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
        f"SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode("ascii")
    if data == "ascii":
        body = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in pts.tolist()).encode("ascii")
    elif data == "binary":
        body = pts.astype("<f4").tobytes()
    else:
        plain = np.ascontiguousarray(pts.T, dtype="<f4").tobytes()
        packed = lzf_pack(plain)
        body = struct.pack("<II", len(packed), len(plain)) + packed
    Path(path).write_bytes(header + body)
