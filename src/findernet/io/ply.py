"""Stanford ``.ply`` point clouds: ascii, binary_little_endian and binary_big_endian.

Points come from the ``vertex`` element, properties in any order and of any scalar type; the
intensity is the first property named intensity / i / reflectance / scalar_intensity / remission
(0 when there is none), passed through as stored.  Elements before ``vertex`` are skipped, including
binary ones with list properties (faces written first), which need a row-by-row walk.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from findernet.errors import ConfigError, ScanReadError
from findernet.io import register_reader

INTENSITY_NAMES = ("intensity", "i", "reflectance", "scalar_intensity", "remission")
_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
          "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER_BYTES = 1 << 16


@dataclass
class PlyProperty:
    name: str
    dtype: str  # numpy scalar code without byte order, e.g. "f4"
    count_dtype: str | None = None  # set for list properties: the type of the length prefix


@dataclass
class PlyElement:
    name: str
    count: int
    properties: list[PlyProperty] = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype for p in self.properties)


@dataclass
class PlyHeader:
    format: str
    elements: list[PlyElement]
    data_offset: int


def _type(path, name: str) -> str:
    if name not in _TYPES:
        raise ScanReadError(path, f"malformed PLY header: unknown property type {name!r}")
    return _TYPES[name]


def _count(path, text: str) -> int:
    if not text.isdigit():
        raise ScanReadError(path, f"malformed PLY header: element count {text!r} is not a non-negative integer")
    return int(text)


def parse_ply_header(path, raw: bytes) -> PlyHeader:
    """Parse from ``ply`` to ``end_header``; raise ScanReadError on anything malformed."""
    if not raw.startswith(b"ply"):
        raise ScanReadError(path, "not a PLY file: it does not start with 'ply'")
    fmt, elements, offset = None, [], 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0 or end > _MAX_HEADER_BYTES:
            raise ScanReadError(path, "malformed PLY header: no 'end_header' line")
        words = raw[offset:end].decode("ascii", errors="replace").split()
        offset = end + 1
        if not words or words[0] in ("ply", "comment", "obj_info"):
            continue
        keyword = words[0]
        if keyword == "end_header":
            break
        if keyword == "format":
            if len(words) != 3 or words[1] not in _FORMATS:
                raise ScanReadError(path, f"malformed PLY header: bad format line {' '.join(words)!r}")
            fmt = words[1]
        elif keyword == "element":
            if len(words) != 3:
                raise ScanReadError(path, f"malformed PLY header: bad element line {' '.join(words)!r}")
            elements.append(PlyElement(words[1], _count(path, words[2])))
        elif keyword == "property":
            if not elements:
                raise ScanReadError(path, "malformed PLY header: property before any element")
            if len(words) == 5 and words[1] == "list":
                prop = PlyProperty(words[4], _type(path, words[3]), _type(path, words[2]))
                if prop.count_dtype[0] == "f":
                    raise ScanReadError(path, f"malformed PLY header: list {prop.name!r} has a float length type")
            elif len(words) == 3:
                prop = PlyProperty(words[2], _type(path, words[1]))
            else:
                raise ScanReadError(path, f"malformed PLY header: bad property line {' '.join(words)!r}")
            elements[-1].properties.append(prop)
        else:
            raise ScanReadError(path, f"malformed PLY header: unknown keyword {keyword[:20]!r} "
                                      "(binary data before 'end_header'?)")
    if fmt is None:
        raise ScanReadError(path, "malformed PLY header: no format line")
    return PlyHeader(fmt, elements, offset)


def _vertex_columns(path, vertex: PlyElement) -> list[int]:
    names = [p.name.lower() for p in vertex.properties]
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise ScanReadError(path, f"PLY vertex element has no property {', '.join(missing)}")
    if vertex.has_lists:
        raise ScanReadError(path, "PLY vertex element has list properties; only scalar vertex properties are read")
    wanted = [names.index(axis) for axis in "xyz"]
    intensity = next((names.index(n) for n in INTENSITY_NAMES if n in names), None)
    return wanted + ([intensity] if intensity is not None else [])


def _skip_binary_element(path, body: bytes, offset: int, element: PlyElement, order: str) -> int:
    """Byte offset after ``element``'s rows; fixed-size rows are skipped at once, list rows walked."""
    if not element.has_lists:
        size = sum(np.dtype(p.dtype).itemsize for p in element.properties) * element.count
        if offset + size > len(body):
            raise ScanReadError(path, f"truncated PLY data inside element {element.name!r}")
        return offset + size
    for _ in range(element.count):
        for prop in element.properties:
            if prop.count_dtype is None:
                offset += np.dtype(prop.dtype).itemsize
                continue
            width = np.dtype(prop.count_dtype).itemsize
            if offset + width > len(body):
                raise ScanReadError(path, f"truncated PLY data inside element {element.name!r}")
            length = int(np.frombuffer(body, order + prop.count_dtype, 1, offset)[0])
            if length < 0:
                raise ScanReadError(path, f"negative list length in PLY element {element.name!r}")
            offset += width + length * np.dtype(prop.dtype).itemsize
        if offset > len(body):
            raise ScanReadError(path, f"truncated PLY data inside element {element.name!r}")
    return offset


def _read_binary(path, header: PlyHeader, body: bytes, vertex_index: int) -> np.ndarray:
    order = _FORMATS[header.format]
    offset = 0
    for element in header.elements[:vertex_index]:
        offset = _skip_binary_element(path, body, offset, element, order)
    vertex = header.elements[vertex_index]
    columns = _vertex_columns(path, vertex)
    dtype = np.dtype([(f"p{k}", order + p.dtype) for k, p in enumerate(vertex.properties)])
    needed = dtype.itemsize * vertex.count
    if offset + needed > len(body):
        raise ScanReadError(path, f"truncated PLY binary data: {len(body) - offset} bytes for {vertex.count} "
                                  f"vertices x {dtype.itemsize} bytes = {needed}")
    rows = np.frombuffer(body, dtype=dtype, count=vertex.count, offset=offset)
    return np.stack([rows[f"p{k}"] for k in columns], axis=1)


def _read_ascii(path, header: PlyHeader, body: bytes, vertex_index: int) -> np.ndarray:
    skip = sum(e.count for e in header.elements[:vertex_index])
    vertex = header.elements[vertex_index]
    columns = _vertex_columns(path, vertex)
    lines = body.split(b"\n", min(skip + vertex.count, len(body) + 1))
    if len(lines) < skip + vertex.count:
        raise ScanReadError(path, f"truncated PLY ascii data: fewer than {skip + vertex.count} element lines")
    tokens = b" ".join(lines[skip:skip + vertex.count]).split()
    width = len(vertex.properties)
    if len(tokens) != vertex.count * width:
        raise ScanReadError(path, f"wrong counts: {vertex.count} PLY vertex lines hold {len(tokens)} values, "
                                  f"expected {width} per vertex")
    try:
        values = np.array(tokens, dtype=np.float64).reshape(vertex.count, width)
    except ValueError:
        raise ScanReadError(path, "PLY ascii vertex data contains a value that is not a number") from None
    return values[:, columns]


@register_reader(".ply")
def read_ply(path: Path) -> np.ndarray:
    raw = Path(path).read_bytes()
    header = parse_ply_header(path, raw)
    names = [e.name for e in header.elements]
    if "vertex" not in names:
        raise ScanReadError(path, f"PLY has no vertex element (elements: {', '.join(names) or 'none'})")
    vertex_index = names.index("vertex")
    body = raw[header.data_offset:]
    if header.format == "ascii":
        values = _read_ascii(path, header, body, vertex_index)
    else:
        values = _read_binary(path, header, body, vertex_index)
    with np.errstate(over="ignore", invalid="ignore"):
        return values.astype(np.float32)


def write_ply(path, points: np.ndarray, fmt: str = "binary_little_endian") -> None:
    """Write N x 3 / N x 4 points as a PLY vertex element (float x y z intensity)."""
    from findernet.io import as_xyzi

    if fmt not in _FORMATS:
        raise ConfigError(f"fmt must be one of {', '.join(_FORMATS)}, got {fmt!r}")
    pts = as_xyzi(points)
    header = (f"ply\nformat {fmt} 1.0\ncomment written by findernet\nelement vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n")
    if fmt == "ascii":
        body = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in pts.tolist()).encode("ascii")
    else:
        body = pts.astype(_FORMATS[fmt] + "f4").tobytes()
    Path(path).write_bytes(header.encode("ascii") + body)
