"""ASPRS ``.las`` / ``.laz`` clouds via laspy (LAZ decompressed by lazrs).

Coordinates are the scaled x, y, z in metres; the uint16 intensity is scaled to [0, 1].  The public
header's sizes and record counts are checked against the file size before laspy sees the file
(laspy loops over a declared VLR count however large it is), and points are read in bounded chunks,
so a header that declares more than the file holds fails with a ScanReadError, not a huge allocation.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path

import laspy
import numpy as np

from findernet.errors import ScanReadError
from findernet.io.registry import register_reader

logger = logging.getLogger(__name__)
_CHUNK_POINTS = 1_000_000
# Beyond 2**17 m a float32 coordinate is coarser than 1.6 cm: georeferenced tiles lose detail.
_FLOAT32_SAFE_METRES = 2.0**17


_VLR_HEADER_BYTES = 54
_EVLR_HEADER_BYTES = 60


def check_las_header(path, raw: bytes, file_size: int) -> None:
    """Raise ScanReadError unless the public header's offsets and counts fit inside the file."""
    if len(raw) < 227 or not raw.startswith(b"LASF"):
        raise ScanReadError(path, "not a LAS file: no 'LASF' signature and full public header")
    major, minor = raw[24], raw[25]
    header_size, point_offset, n_vlrs = struct.unpack_from("<HII", raw, 94)
    if major != 1 or minor > 4:
        raise ScanReadError(path, f"unsupported LAS version {major}.{minor}")
    if not 227 <= header_size <= point_offset <= file_size:
        raise ScanReadError(
            path,
            f"corrupt LAS header: header size {header_size} and point data offset "
            f"{point_offset} do not fit a {file_size}-byte file",
        )
    if n_vlrs * _VLR_HEADER_BYTES > point_offset - header_size:
        raise ScanReadError(
            path,
            f"corrupt LAS header: {n_vlrs} VLRs cannot fit in the "
            f"{point_offset - header_size} bytes before the point data",
        )
    if minor >= 4 and len(raw) >= 247:
        evlr_start, n_evlrs = struct.unpack_from("<QI", raw, 235)
        if n_evlrs and (evlr_start > file_size or n_evlrs * _EVLR_HEADER_BYTES > file_size - evlr_start):
            raise ScanReadError(
                path,
                f"corrupt LAS header: {n_evlrs} extended VLRs at byte {evlr_start} do not fit a {file_size}-byte file",
            )


def check_laz_chunk_table(path, stream, point_offset: int, record_length: int, file_size: int) -> None:
    """Raise ScanReadError unless the LAZ chunk table's chunk count fits the compressed data.

    lazrs allocates the whole chunk table up front, so a corrupt count would ask for many gigabytes.
    Every LASzip chunk starts with one raw point record, which bounds the number of chunks.
    """
    if point_offset + 8 > file_size:
        raise ScanReadError(path, "truncated LAZ: no chunk table offset after the header")
    stream.seek(point_offset)
    (table_offset,) = struct.unpack("<q", stream.read(8))
    if table_offset == -1:  # written by a writer that could not seek back: the offset is the last 8 bytes
        stream.seek(file_size - 8)
        (table_offset,) = struct.unpack("<q", stream.read(8))
    if not point_offset + 8 <= table_offset <= file_size - 8:
        raise ScanReadError(path, f"corrupt LAZ: chunk table offset {table_offset} is outside the point data")
    stream.seek(table_offset)
    _version, n_chunks = struct.unpack("<II", stream.read(8))
    most = (table_offset - point_offset - 8) // max(record_length, 1)
    if n_chunks > most:
        raise ScanReadError(
            path, f"corrupt LAZ: chunk table lists {n_chunks} chunks, the compressed data has room for at most {most}"
        )


def _errors():
    """Exception types laspy and lazrs raise on corrupt input (lazrs errors derive from RuntimeError)."""
    return (
        laspy.errors.LaspyException,
        RuntimeError,
        ValueError,
        OSError,
        EOFError,
        KeyError,
        IndexError,
        TypeError,
        OverflowError,
        ArithmeticError,
        AttributeError,
    )


@register_reader(".las", ".laz")
def read_las(path: Path) -> np.ndarray:
    path = Path(path)
    file_size = path.stat().st_size
    with open(path, "rb") as stream:
        raw = stream.read(375)
        check_las_header(path, raw, file_size)
        point_format_id, record_length = struct.unpack_from("<BH", raw, 104)
        if point_format_id & 0xC0:  # the LASzip compression bits
            check_laz_chunk_table(path, stream, struct.unpack_from("<I", raw, 96)[0], record_length, file_size)
    try:
        # Sequential lazrs: the parallel decompressor allocates per-chunk buffers sized by the header.
        with laspy.open(path, laz_backend=laspy.LazBackend.Lazrs) as reader:
            header = reader.header
            declared = int(header.point_count)
            record = header.point_format.size
            if not header.are_points_compressed and header.offset_to_point_data + declared * record > file_size:
                raise ScanReadError(
                    path,
                    f"truncated LAS: header declares {declared} points x {record} bytes "
                    f"after byte {header.offset_to_point_data}, file has {file_size} bytes",
                )
            chunks = []
            for chunk in reader.chunk_iterator(_CHUNK_POINTS):
                intensity = np.asarray(chunk.intensity, dtype=np.float64) / 65535.0
                with np.errstate(over="ignore", invalid="ignore"):  # absurd scales give Inf, dropped later
                    xyz = [np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)]
                chunks.append(np.stack([*xyz, intensity], axis=1))
    except ScanReadError:
        raise
    except _errors() as exc:
        raise ScanReadError(path, f"corrupt LAS/LAZ file ({type(exc).__name__}: {exc})") from None
    except BaseException as exc:
        # A Rust panic inside lazrs surfaces as pyo3's PanicException, which derives from BaseException.
        if type(exc).__name__ != "PanicException":
            raise
        raise ScanReadError(path, f"corrupt LAZ data (lazrs: {exc})") from None
    points = np.concatenate(chunks) if chunks else np.zeros((0, 4))
    if len(points) != declared:
        raise ScanReadError(path, f"wrong counts: header declares {declared} points, the file holds {len(points)}")
    coordinates = np.abs(points[:, :3])
    if np.any(coordinates[np.isfinite(coordinates)] > _FLOAT32_SAFE_METRES):
        logger.warning(
            "%s: coordinates beyond %.0f m lose precision as float32; shift the cloud to a local origin first",
            path,
            _FLOAT32_SAFE_METRES,
        )
    with np.errstate(over="ignore", invalid="ignore"):
        return points.astype(np.float32)
