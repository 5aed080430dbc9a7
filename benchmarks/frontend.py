"""Front-end benchmark: median ms per scan to read, canonicalize and rasterize real KITTI frames.

Beside it, in the same run, a naive per-point Python loop DEM (the baseline the vectorised DEM is
compared with). Usage: python benchmarks/frontend.py [SEQUENCE] [--repeats N]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from findernet.canonical import canonicalize
from findernet.config import DEMConfig
from findernet.dem import rasterize
from findernet.io import Sequence, read_scan, sample_sequence_path
from findernet.runtime import limit_threads

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_head"


def naive_dem(points: np.ndarray, config: DEMConfig) -> np.ndarray:
    grid = np.zeros((config.size, config.size), np.float32)
    for x, y, z in points[:, :3].tolist():
        row = int((x + config.radius) // config.resolution)
        col = int((y + config.radius) // config.resolution)
        if 0 <= row < config.size and 0 <= col < config.size and z > grid[row, col]:
            grid[row, col] = z
    return grid


def timed(fn, *args, repeats: int):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn(*args)
        times.append((time.perf_counter() - start) * 1000)
    return result, float(np.median(times))


def main() -> None:
    limit_threads()  # single-threaded BLAS/OpenMP: numpy was imported before findernet
    parser = argparse.ArgumentParser(description=__doc__)
    default = DEFAULT if DEFAULT.is_dir() else sample_sequence_path()
    parser.add_argument("sequence", nargs="?", type=Path, default=default)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    sequence = Sequence.open(args.sequence)
    rows = []
    for k, path in enumerate(sequence.scan_paths):
        points, read_ms = timed(read_scan, path, repeats=args.repeats)
        canonical, canon_ms = timed(canonicalize, points, repeats=args.repeats)
        _, plane_ms = timed(rasterize, canonical, DEMConfig(height_reference="plane"), repeats=args.repeats)
        _, local_ms = timed(rasterize, canonical, DEMConfig(height_reference="local"), repeats=args.repeats)
        naive_ms = timed(naive_dem, canonical.points, DEMConfig(), repeats=1)[1] if k < 3 else float("nan")
        rows.append((len(points), read_ms, canon_ms, plane_ms, local_ms, naive_ms))
    table = np.array(rows)
    median = np.nanmedian(table, axis=0)
    print(f"{args.sequence}: {len(rows)} scans, median {median[0]:.0f} points, {args.repeats} repeats each")
    print(f"{'stage':<32}{'median ms':>10}")
    for name, value in zip(
        [
            "read (.bin)",
            "canonicalise",
            "DEM, plane reference",
            "DEM, local ground reference",
            "DEM, naive per-point loop (3 scans)",
        ],
        median[1:],
        strict=True,
    ):
        print(f"{name:<32}{value:>10.2f}")
    print(
        f"vectorised DEM speed-up over the naive loop: plane {median[5] / median[3]:.0f}x, "
        f"local {median[5] / median[4]:.0f}x"
    )


if __name__ == "__main__":
    main()
