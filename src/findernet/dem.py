"""Digital Elevation Map (docs/dem.md): the canonical scan seen from above, max height per cell.

Grid convention, fixed here once: row = floor((x + R) / res), col = floor((y + R) / res) with
R = size * res / 2. The sensor sits at the grid centre; +x runs down the rows, +y along the columns;
the centre of cell (row, col) is x = (row + 0.5) * res - R, y = (col + 0.5) * res - R.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from findernet.canonical import CanonicalScan, canonicalize
from findernet.config import CanonicalConfig, DEMConfig
from findernet.errors import InvalidScanError


@dataclass(frozen=True)
class DEM:
    """Heights above ground (m) on a size x size grid; 0 means empty or at/below ground."""

    heights: np.ndarray
    resolution: float

    @property
    def size(self) -> int:
        return self.heights.shape[0]

    @property
    def radius(self) -> float:
        return self.size * self.resolution / 2.0

    @property
    def occupancy(self) -> float:
        """Fraction of cells holding something above ground."""
        return float(np.count_nonzero(self.heights) / self.heights.size)


def cell_indices(xy: np.ndarray, size: int, resolution: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row, col, inside-mask) of x/y coordinates under the module's grid convention."""
    half = size * resolution / 2.0
    rows = np.floor((xy[:, 0] + half) / resolution).astype(np.int64)  # column by column: numpy's row-wise
    cols = np.floor((xy[:, 1] + half) / resolution).astype(np.int64)  # .all(axis=1) on N x 2 is ~10x slower
    inside = (rows >= 0) & (rows < size) & (cols >= 0) & (cols < size)
    return rows, cols, inside


def local_ground(minima: np.ndarray, cells: np.ndarray, config: DEMConfig) -> np.ndarray:
    """Ground height at the given (2 x K row, col) DEM cells from block minima of the lowest points.

    A block's minimum counts as ground when it lies near the plane z = 0 (tolerance growing with
    distance, so gentle slopes and undulation pass but roofs and car tops do not); blocks without
    ground take the value of the nearest ground block; the block grid is smoothed, then sampled
    bilinearly at the DEM cell centres.
    """
    factor = max(1, int(round(config.ground_cell / config.resolution)))
    blocks = -(-config.size // factor)
    padded = np.full((blocks * factor, blocks * factor), np.inf)
    padded[: config.size, : config.size] = minima
    block_min = padded.reshape(blocks, factor, blocks, factor).min(axis=(1, 3))
    block_size = factor * config.resolution
    centre = (np.arange(blocks) + 0.5) * block_size - config.radius
    distance = np.hypot(centre[:, None], centre[None, :])
    ground = np.isfinite(block_min) & (np.abs(block_min) < 0.3 + 0.12 * distance)
    if not ground.any():
        return np.zeros(cells.shape[1])
    _, (near_r, near_c) = ndimage.distance_transform_edt(~ground, return_indices=True)
    filled = ndimage.uniform_filter(block_min[near_r, near_c], size=3, mode="nearest")
    return ndimage.map_coordinates(filled, (cells + 0.5) / factor - 0.5, order=1, mode="nearest")


def rasterize(canonical: CanonicalScan, config: DEMConfig = DEMConfig()) -> DEM:
    """Max height above ground per cell within the grid around the sensor (vectorised)."""
    points = canonical.points
    rows, cols, inside = cell_indices(points[:, :2], config.size, config.resolution)
    flat = rows[inside] * config.size + cols[inside]
    z = points[inside, 2]
    highest = np.full(config.size * config.size, -np.inf, dtype=np.float32)
    np.maximum.at(highest, flat, z)
    highest = highest.reshape(config.size, config.size)
    occupied = np.nonzero(np.isfinite(highest))
    values = highest[occupied]
    if config.height_reference == "local":
        lowest = np.full(config.size * config.size, np.inf, dtype=np.float32)
        np.minimum.at(lowest, flat, z)
        values = values - local_ground(lowest.reshape(config.size, config.size), np.array(occupied), config)
    heights = np.zeros((config.size, config.size), dtype=np.float32)
    heights[occupied] = np.clip(values, 0.0, config.max_height)
    return DEM(heights, config.resolution)


def dem_from_points(
    points: np.ndarray,
    config: DEMConfig = DEMConfig(),
    canonical_config: CanonicalConfig = CanonicalConfig(),
    gravity=None,
) -> tuple[CanonicalScan, DEM]:
    """Canonicalize a raw scan (with an IMU's up direction, if given) and rasterize it: the whole front-end."""
    canonical = canonicalize(points, canonical_config, gravity)
    return canonical, rasterize(canonical, config)


def check_dem(heights: np.ndarray, size: int, source: str = "DEM") -> np.ndarray:
    """Reject a DEM of the wrong shape or with non-finite cells (never resample silently)."""
    heights = np.asarray(heights)
    if heights.shape != (size, size):
        raise InvalidScanError(f"{source}: expected a {size}x{size} DEM, got shape {heights.shape}")
    if not np.isfinite(heights).all():
        raise InvalidScanError(f"{source}: DEM holds NaN or Inf")
    return heights
