"""A tiny synthetic KITTI-layout sequence with revisits: ground + boxes, a circuit driven twice."""

from pathlib import Path

import numpy as np
import pytest

from findernet.geometry import rpy_matrix, se3, se3_inverse, transform_points
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import write_poses

SENSOR_HEIGHT = 1.7


def world_boxes(rng: np.random.Generator, n_boxes: int = 60, extent: float = 70.0) -> np.ndarray:
    """Rows (cx, cy, half_x, half_y, height) of boxes scattered over the town."""
    centres = rng.uniform(-extent, extent, size=(n_boxes, 2))
    halves = rng.uniform(0.8, 4.0, size=(n_boxes, 2))
    heights = rng.uniform(1.0, 9.0, size=(n_boxes, 1))
    return np.hstack([centres, halves, heights])


def sample_scan(boxes: np.ndarray, pose: np.ndarray, rng: np.random.Generator, radius: float = 45.0) -> np.ndarray:
    """Points within ``radius`` of the sensor (ground + box surfaces), in the sensor frame, N x 4."""
    sensor = pose[:3, 3]
    ground_xy = sensor[:2] + rng.uniform(-radius, radius, size=(4000, 2))
    ground = np.column_stack([ground_xy, rng.normal(0.0, 0.01, len(ground_xy))])
    near = boxes[np.linalg.norm(boxes[:, :2] - sensor[:2], axis=1) < radius]
    parts = [ground]
    for cx, cy, hx, hy, h in near:
        surface = rng.uniform(-1, 1, size=(300, 3)) * [hx, hy, 1.0]
        surface[:, 2] = rng.uniform(0.0, h, 300)
        top = rng.random(300) < 0.3
        surface[top, 2] = h
        parts.append(surface + [cx, cy, 0.0])
    world = np.concatenate(parts)
    local = transform_points(se3_inverse(pose), world)
    return np.column_stack([local, rng.uniform(0, 1, len(local))]).astype(np.float32)


def circuit_poses(frames_per_lap: int, laps: int, radius: float = 40.0, lateral: float = 1.0) -> np.ndarray:
    """Sensor poses on a circle driven ``laps`` times; each later lap is ``lateral`` m further out."""
    poses = []
    for lap in range(laps):
        for k in range(frames_per_lap):
            angle = 2 * np.pi * k / frames_per_lap
            r = radius + lap * lateral
            position = [r * np.cos(angle), r * np.sin(angle), SENSOR_HEIGHT]
            poses.append(se3(rpy_matrix(0.0, 0.0, angle + np.pi / 2), position))
    return np.stack(poses)


def write_sequence(root: Path, frames_per_lap: int = 16, laps: int = 2, seed: int = 0) -> Path:
    """Write velodyne/*.bin, poses.txt and times.txt (10 Hz) of the circuit drive under ``root``."""
    rng = np.random.default_rng(seed)
    boxes = world_boxes(rng)
    poses = circuit_poses(frames_per_lap, laps)
    (root / "velodyne").mkdir(parents=True)
    for k, pose in enumerate(poses):
        write_kitti_bin(root / "velodyne" / f"{k:06d}.bin", sample_scan(boxes, pose, rng))
    write_poses(root / "poses.txt", poses)
    np.savetxt(root / "times.txt", np.arange(len(poses)) * 0.1)
    return root


@pytest.fixture(scope="session")
def circuit_sequence(tmp_path_factory) -> Path:
    """32 scans: two laps of 16 frames, the second lap 1 m beside the first (revisits at k and k + 16)."""
    return write_sequence(tmp_path_factory.mktemp("circuit") / "seq")
