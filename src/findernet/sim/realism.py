"""Realism statistics of a scan, to compare simulated sequences with real ones (docs/realism.md).

Per scan: point count, range histogram, ground-point fraction (points within 0.25 m of the
canonical ground plane), DEM occupancy and the DEM's compressed size (500 x 500, heights quantized
to 0.1 m as uint8, zstd level 19) - a measure of how much structure the DEM holds: a world of plain
boxes compresses far better than a real street.
"""

from __future__ import annotations

import numpy as np
import zstandard

from findernet.config import DEMConfig
from findernet.dem import dem_from_points

RANGE_BINS = (0.0, 5.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0, 120.0)


def dem_compressed_bytes(heights: np.ndarray, step: float = 0.1, level: int = 19) -> int:
    """Size of a DEM quantized to ``step`` metres as uint8 and compressed with zstd."""
    quantized = np.clip(np.round(heights / step), 0, 255).astype(np.uint8)
    return len(zstandard.ZstdCompressor(level=level).compress(quantized.tobytes()))


def scan_statistics(points: np.ndarray, dem_config: DEMConfig = DEMConfig()) -> dict:
    """Statistics of one N x 4 scan (sensor frame); see the module docstring."""
    ranges = np.linalg.norm(points[:, :3], axis=1)
    histogram, _ = np.histogram(ranges, bins=RANGE_BINS)
    canonical, dem = dem_from_points(points, dem_config)
    ground = np.abs(canonical.points[:, 2]) < 0.25
    return {
        "points": int(len(points)),
        "range_median_m": float(np.median(ranges)),
        "range_histogram": (histogram / max(len(points), 1)).tolist(),
        "ground_fraction": float(ground.mean()),
        "dem_occupancy": dem.occupancy,
        "dem_zstd_bytes": dem_compressed_bytes(dem.heights),
        "intensity_median": float(np.median(points[:, 3])),
        "heights": dem.heights,
    }


def summarize(stats: list[dict]) -> dict:
    """Medians over scans (histogram: mean per bin)."""
    keys = ("points", "range_median_m", "ground_fraction", "dem_occupancy", "dem_zstd_bytes", "intensity_median")
    out = {k: float(np.median([s[k] for s in stats])) for k in keys}
    out["range_histogram"] = np.mean([s["range_histogram"] for s in stats], axis=0).tolist()
    out["range_bins_m"] = list(RANGE_BINS)
    out["scans"] = len(stats)
    return out
