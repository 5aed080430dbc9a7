"""Synthetic DEMs for the model tests: a box 'town' seen from sensors at known SE(2) poses."""

from __future__ import annotations

import numpy as np

from findernet.geometry import relative_pose, rpy_matrix, se3


def box_town(seed: int = 0, boxes: int = 60, extent: float = 40.0, spacing: float = 0.125) -> np.ndarray:
    """World points (N x 3) sampled densely on the tops of random boxes: x, y, height."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(boxes):
        cx, cy = rng.uniform(-extent, extent, 2)
        sx, sy = rng.uniform(0.8, 6.0, 2)
        height = rng.uniform(0.5, 8.0)
        xs = np.arange(cx - sx / 2, cx + sx / 2, spacing)
        ys = np.arange(cy - sy / 2, cy + sy / 2, spacing)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        parts.append(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, height)], axis=1))
    return np.concatenate(parts)


def rasterize(points_sensor: np.ndarray, size: int, resolution: float) -> np.ndarray:
    """Max height per cell, findernet.dem's convention: row = floor((x + R) / res), col = floor((y + R) / res)."""
    half = size * resolution / 2
    rc = np.floor((points_sensor[:, :2] + half) / resolution).astype(np.int64)
    inside = (rc >= 0).all(1) & (rc < size).all(1)
    cells = rc[inside, 0] * size + rc[inside, 1]
    z = points_sensor[inside, 2].astype(np.float32)
    order = np.lexsort((z, cells))  # by cell, then height: the last of each cell is its maximum
    cells, z = cells[order], z[order]
    last = np.r_[cells[1:] != cells[:-1], True]
    heights = np.zeros(size * size, dtype=np.float32)
    heights[cells[last]] = z[last]
    return heights.reshape(size, size)


def sensor_pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    return se3(rpy_matrix(0.0, 0.0, np.radians(yaw_deg)), [x, y, 0.0])


def dem_at(world: np.ndarray, pose: np.ndarray, size: int, resolution: float) -> np.ndarray:
    """DEM seen by a sensor at ``pose`` (heights stay world heights: ground z = 0)."""
    local = (world - pose[:3, 3]) @ pose[:3, :3]
    local[:, 2] = world[:, 2]
    return rasterize(local, size, resolution)


def yaw_of(pose_a: np.ndarray, pose_b: np.ndarray) -> float:
    t_ab = relative_pose(pose_a, pose_b)
    return float(np.arctan2(t_ab[1, 0], t_ab[0, 0]))
