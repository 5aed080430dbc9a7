"""Helpers of the multi-robot tests: box worlds seen by several robots, and a deterministic model.

No trained weights are needed: the test model's autoencoder is set by hand to an exact max-pool /
nearest-upsample pair (latent = 4 x 4 max-pooled DEM, decoded DEM = that, upsampled), so closure on
the decoded DEMs is meaningful, while the rest of the network keeps its seeded initialization.
"""

from __future__ import annotations

import socket

import numpy as np
import torch

from findernet.geometry import rpy_matrix, se3, se3_inverse, transform_points
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import write_poses
from findernet.models import FinderNet, ModelConfig

SENSOR_HEIGHT = 1.7


def box_world(seed: int, extent: float = 140.0, boxes: int = 260) -> np.ndarray:
    """World points (N x 3) on the walls and roofs of random boxes standing on flat ground z = 0."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(boxes):
        cx, cy = rng.uniform(-extent / 2, extent / 2, 2)
        sx, sy, height = rng.uniform(1.0, 7.0), rng.uniform(1.0, 7.0), rng.uniform(0.8, 7.0)
        n = int(60 * (sx + sy) * height) + 40
        u, side = rng.uniform(-0.5, 0.5, n), rng.integers(0, 4, n)
        x = np.where(side < 2, u * sx, np.where(side == 2, -0.5, 0.5) * sx)
        y = np.where(side < 2, np.where(side == 0, -0.5, 0.5) * sy, u * sy)
        walls = np.column_stack([x, y, rng.uniform(0, height, n)])
        roof = np.column_stack([rng.uniform(-0.5, 0.5, (n // 3, 2)) * [sx, sy], np.full(n // 3, height)])
        parts.append(np.concatenate([walls, roof]) + [cx, cy, 0.0])
    return np.concatenate(parts)


def sensor_pose(x: float, y: float, yaw_deg: float = 0.0) -> np.ndarray:
    return se3(rpy_matrix(0.0, 0.0, np.radians(yaw_deg)), [x, y, SENSOR_HEIGHT])


def scan_at(world: np.ndarray, pose: np.ndarray, seed: int, radius: float = 30.0) -> np.ndarray:
    """What a sensor at ``pose`` sees: the world's structure within ``radius`` plus ground, sensor frame."""
    rng = np.random.default_rng(seed)
    near = world[np.hypot(*(world[:, :2] - pose[:2, 3]).T) < radius]
    ground_xy = rng.uniform(-radius, radius, (15000, 2))
    ground = np.column_stack([ground_xy + pose[:2, 3], np.zeros(len(ground_xy))])
    points = transform_points(se3_inverse(pose), np.concatenate([near, ground]))[:, :3]
    points += rng.normal(0, 0.01, points.shape)
    return np.column_stack([points, rng.uniform(0, 1, len(points))]).astype(np.float32)


def write_sequence(folder, world: np.ndarray, poses: list[np.ndarray], seed: int):
    """A KITTI-layout folder (velodyne/*.bin, poses.txt, times.txt; calib absent = identity)."""
    (folder / "velodyne").mkdir(parents=True)
    for k, pose in enumerate(poses):
        write_kitti_bin(folder / "velodyne" / f"{k:06d}.bin", scan_at(world, pose, seed * 1000 + k))
    write_poses(folder / "poses.txt", np.stack(poses))
    (folder / "times.txt").write_text("".join(f"{0.1 * k:.1f}\n" for k in range(len(poses))))
    return folder


def pooling_model(seed: int = 0) -> FinderNet:
    """cpu-config FinderNet whose autoencoder is an exact 4 x 4 max-pool / upsample pair."""
    torch.manual_seed(seed)
    model = FinderNet(ModelConfig.cpu()).eval()
    conv1, conv2 = model.autoencoder.encoder[0], model.autoencoder.encoder[3]
    up1, up2 = model.autoencoder.decoder[0], model.autoencoder.decoder[2]
    with torch.no_grad():
        for layer in (conv1, conv2, up1, up2):
            layer.weight.zero_()
            layer.bias.zero_()
        conv1.weight[0, 0, 1, 1] = 1.0
        conv2.weight[:, 0, 1, 1] = 1.0
        up1.weight[0, 0] = 1.0
        up2.weight[0, 0] = 1.0
    return model


def free_ports(n: int) -> list[int]:
    """n distinct free TCP ports on the loopback interface."""
    sockets = []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        sockets.append(s)
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports
