"""KITTI Velodyne ``.bin``: little-endian float32 N x 4 (x, y, z, reflectance)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from findernet.errors import ScanReadError
from findernet.io.registry import register_reader


@register_reader(".bin")
def read_kitti_bin(path: Path) -> np.ndarray:
    size = path.stat().st_size
    if size % 16:
        raise ScanReadError(path, f"truncated KITTI .bin: {size} bytes is not a multiple of 16 (4 x float32)")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def write_kitti_bin(path, points: np.ndarray) -> None:
    """Write N x 4 float32 in KITTI layout (the simulator and tests use it)."""
    np.ascontiguousarray(points[:, :4], dtype="<f4").tofile(path)
