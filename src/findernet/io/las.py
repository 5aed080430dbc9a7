"""ASPRS ``.las`` / ``.laz`` clouds via laspy (LAZ decompressed by lazrs).

Coordinates are the scaled x, y, z in metres; the uint16 intensity is scaled to [0, 1].  Points are
read in bounded chunks, so a header that declares more points than the file holds fails with a
ScanReadError instead of allocating for the declared count.
"""

from __future__ import annotations

import logging
from pathlib import Path

import laspy
import numpy as np

from findernet.errors import ScanReadError
from findernet.io import register_reader

logger = logging.getLogger(__name__)
_CHUNK_POINTS = 1_000_000
# Beyond 2**17 m a float32 coordinate is coarser than 1.6 cm: georeferenced tiles lose detail.
_FLOAT32_SAFE_METRES = 2.0**17


def _errors():
    """Exception types laspy and lazrs raise on corrupt input (lazrs errors derive from RuntimeError)."""
    return (laspy.errors.LaspyException, RuntimeError, ValueError, OSError, EOFError, KeyError, IndexError,
            TypeError, OverflowError, ArithmeticError, AttributeError)


@register_reader(".las", ".laz")
def read_las(path: Path) -> np.ndarray:
    path = Path(path)
    file_size = path.stat().st_size
    try:
        with laspy.open(path) as reader:
            header = reader.header
            declared = int(header.point_count)
            record = header.point_format.size
            if not header.are_points_compressed and header.offset_to_point_data + declared * record > file_size:
                raise ScanReadError(path, f"truncated LAS: header declares {declared} points x {record} bytes "
                                          f"after byte {header.offset_to_point_data}, file has {file_size} bytes")
            chunks = []
            for chunk in reader.chunk_iterator(_CHUNK_POINTS):
                intensity = np.asarray(chunk.intensity, dtype=np.float64) / 65535.0
                chunks.append(np.stack([np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z), intensity],
                                       axis=1))
    except ScanReadError:
        raise
    except _errors() as exc:
        raise ScanReadError(path, f"corrupt LAS/LAZ file ({type(exc).__name__}: {exc})") from None
    points = np.concatenate(chunks) if chunks else np.zeros((0, 4))
    if len(points) != declared:
        raise ScanReadError(path, f"wrong counts: header declares {declared} points, the file holds {len(points)}")
    with np.errstate(invalid="ignore"):
        if len(points) and np.nanmax(np.abs(points[:, :3])) > _FLOAT32_SAFE_METRES:
            logger.warning("%s: coordinates beyond %.0f m lose precision as float32; "
                           "shift the cloud to a local origin first", path, _FLOAT32_SAFE_METRES)
    with np.errstate(over="ignore", invalid="ignore"):
        return points.astype(np.float32)
