"""Stanford ``.ply`` point clouds through plyfile: ascii, binary_little_endian and binary_big_endian.

Points come from the ``vertex`` element, properties in any order and of any scalar type; the
intensity is the first property named intensity / i / reflectance / scalar_intensity / remission
(0 when there is none), passed through as stored.  plyfile parses the header and every element
(faces before or after the vertices included) and memory-maps binary vertex data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement, PlyListProperty, PlyParseError, PlyProperty

from findernet.errors import ConfigError, ScanReadError
from findernet.io.registry import as_xyzi, register_reader

INTENSITY_NAMES = ("intensity", "i", "reflectance", "scalar_intensity", "remission")
_FORMATS = {"ascii": "=", "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER_BYTES = 1 << 16


def _check_header(path, stream) -> None:
    """Refuse what plyfile would take too long or too much memory over: a header without an end, or an
    element declaring more rows than the file has bytes (plyfile allocates all rows before reading them)."""
    head = stream.read(_MAX_HEADER_BYTES)
    stream.seek(0)
    size = Path(path).stat().st_size
    for line in head.splitlines():  # LF, CRLF and CR, as plyfile
        words = line.split()
        if words == [b"end_header"]:
            return
        if len(words) == 3 and words[0] == b"element" and words[2].lstrip(b"-").isdigit():
            if not 0 <= int(words[2]) <= size:
                raise ScanReadError(
                    path,
                    f"malformed PLY header: element {words[1].decode(errors='replace')!r} "
                    f"declares {int(words[2])} rows, the file has {size} bytes",
                )
    raise ScanReadError(
        path,
        "malformed PLY header: no 'end_header' line"
        + (f" within the first {_MAX_HEADER_BYTES} bytes" if len(head) == _MAX_HEADER_BYTES else ""),
    )


@register_reader(".ply")
def read_ply(path: Path) -> np.ndarray:
    with open(path, "rb") as stream:
        _check_header(path, stream)
        try:
            ply = PlyData.read(stream)
        except PlyParseError as exc:
            raise ScanReadError(path, f"malformed PLY: {exc}") from None
    elements = [e.name for e in ply.elements]
    if "vertex" not in elements:
        raise ScanReadError(path, f"PLY has no vertex element (elements: {', '.join(elements) or 'none'})")
    vertex = ply["vertex"]
    by_name: dict[str, PlyProperty] = {}
    for prop in vertex.properties:
        by_name.setdefault(prop.name.lower(), prop)
    missing = [axis for axis in "xyz" if axis not in by_name]
    if missing:
        raise ScanReadError(path, f"PLY vertex element has no property {', '.join(missing)}")
    wanted = [by_name[axis] for axis in "xyz"] + [by_name[n] for n in INTENSITY_NAMES if n in by_name][:1]
    lists = [p.name for p in wanted if isinstance(p, PlyListProperty)]
    if lists:
        raise ScanReadError(
            path, f"PLY vertex property {', '.join(lists)} is a list; x, y, z and intensity must be scalars"
        )
    with np.errstate(over="ignore", invalid="ignore"):
        return np.stack([vertex.data[p.name].astype(np.float32) for p in wanted], axis=1)


def write_ply(path, points: np.ndarray, fmt: str = "binary_little_endian") -> None:
    """Write N x 3 / N x 4 points as a PLY vertex element (float x y z intensity)."""
    if fmt not in _FORMATS:
        raise ConfigError(f"fmt must be one of {', '.join(_FORMATS)}, got {fmt!r}")
    pts = as_xyzi(points)
    rows = np.rec.fromarrays(pts.T, names="x,y,z,intensity", formats="f4,f4,f4,f4")
    vertex = PlyElement.describe(rows, "vertex")
    PlyData([vertex], text=fmt == "ascii", byte_order=_FORMATS[fmt], comments=["written by findernet"]).write(path)
