"""Post-processing of simulated scans: voxel downsampling to sparse, keyframe-like clouds.

SLAM front ends keep voxel-filtered keyframes of a few thousand points rather than raw sweeps;
``voxel_downsample`` makes such clouds from any N x 4 scan (numpy only, deterministic).
"""

from __future__ import annotations

import numpy as np

from findernet.errors import ConfigError

VOXEL_KEEP = ("centroid", "first")


def voxel_downsample(points: np.ndarray, size: float, keep: str = "centroid") -> np.ndarray:
    """One point per occupied ``size``-metre voxel (axis-aligned, in the scan's frame).

    keep: ``centroid`` (the mean of the voxel's points, intensity averaged too, as PCL's VoxelGrid) or
    ``first`` (the voxel's first point, unchanged). Points come out in the order their voxels are first
    met in the input (scan order), same dtype and columns as ``points`` (N x 3 or N x 4+).
    """
    if not size > 0:
        raise ConfigError(f"voxel size must be positive (m), got {size}")
    if keep not in VOXEL_KEEP:
        raise ConfigError(f"unknown voxel keep {keep!r}; choose one of {', '.join(VOXEL_KEEP)}")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ConfigError(f"points must be N x 3 or N x 4, got shape {points.shape}")
    if len(points) == 0:
        return points.copy()
    cells = np.floor(points[:, :3].astype(np.float64) / size).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    key = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # voxels in the order the scan first reaches them
    if keep == "first":
        return points[first[order]].copy()
    counts = np.bincount(inverse, minlength=len(first)).astype(np.float64)
    out = np.empty((len(first), points.shape[1]), dtype=points.dtype)
    for c in range(points.shape[1]):
        out[:, c] = (np.bincount(inverse, weights=points[:, c].astype(np.float64), minlength=len(first)) / counts)[
            order
        ]
    if points.shape[1] >= 4:
        out[:, 3] = np.round(out[:, 3], 2)  # intensities stay on the 0.01 grid of the raw scans
    return out
