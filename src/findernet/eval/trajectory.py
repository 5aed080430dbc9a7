"""Trajectory accuracy and the field's trajectory / pose-graph file formats.

ATE is the RMSE of position errors after the SE(3) (no scale) Umeyama alignment of the estimate onto
the ground truth, as in the TUM RGB-D benchmark and evo's ``evo_ape --align``; computed here so the
project does not depend on GPL code. Trajectories are written as KITTI (12 numbers per line,
3 x 4 row-major [R|t]) or TUM (``t x y z qx qy qz qw``), the two formats evo reads (``evo_traj kitti`` /
``evo_traj tum``; ``io.trajectory`` reads them); the pose graph is written as g2o, which GTSAM's ``readG2o`` loads.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from findernet.errors import ConfigError


def umeyama_alignment(source: np.ndarray, target: np.ndarray, with_scale: bool = False):
    """Least-squares (R, t, s) with target ~ s R source + t for K x 3 point sets (Umeyama 1991)."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ConfigError(f"umeyama_alignment: expected two K x 3 arrays, got {source.shape} and {target.shape}")
    if len(source) < 3:
        raise ConfigError(f"umeyama_alignment: need at least 3 positions, got {len(source)}")
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    centred_s, centred_t = source - mean_s, target - mean_t
    covariance = centred_t.T @ centred_s / len(source)
    u, singular, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    scale = 1.0
    if with_scale:
        variance = (centred_s**2).sum() / len(source)
        scale = float(np.trace(np.diag(singular) @ sign) / variance)
    translation = mean_t - scale * rotation @ mean_s
    return rotation, translation, scale


def _positions(trajectory: np.ndarray) -> np.ndarray:
    trajectory = np.asarray(trajectory, dtype=np.float64)
    return trajectory[:, :3, 3] if trajectory.ndim == 3 else trajectory


def align_trajectory(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The estimate (K x 4 x 4 poses or K x 3 positions) moved rigidly onto the ground truth."""
    rotation, translation, _ = umeyama_alignment(_positions(estimate), _positions(truth))
    estimate = np.asarray(estimate, dtype=np.float64)
    if estimate.ndim == 2:
        return estimate @ rotation.T + translation
    alignment = np.eye(4)
    alignment[:3, :3], alignment[:3, 3] = rotation, translation
    return alignment @ estimate


def ate_rmse(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Absolute trajectory error (m): RMSE of positions after SE(3) alignment."""
    aligned = _positions(align_trajectory(estimate, truth))
    return float(np.sqrt(np.mean(np.sum((aligned - _positions(truth)) ** 2, axis=1))))


def write_kitti_trajectory(path, poses: np.ndarray) -> None:
    """KITTI odometry format: one line of 12 floats (3 x 4 row-major [R|t]) per pose."""
    np.savetxt(path, np.asarray(poses)[:, :3, :4].reshape(-1, 12), fmt="%.9e")


def write_tum_trajectory(path, poses: np.ndarray, times: np.ndarray) -> None:
    """TUM format: ``timestamp tx ty tz qx qy qz qw`` per pose (quaternion scalar last)."""
    poses = np.asarray(poses)
    quaternions = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    rows = np.column_stack([np.asarray(times, dtype=np.float64), poses[:, :3, 3], quaternions])
    np.savetxt(path, rows, fmt="%.9f")


def write_g2o(path, poses: np.ndarray, edges) -> None:
    """A 3-D pose graph in g2o format (VERTEX_SE3:QUAT / EDGE_SE3:QUAT).

    ``edges`` yields ``(i, j, T_ij, information)`` with T_ij mapping frame-j points into frame i and
    information a 6 x 6 matrix ordered (x, y, z, rx, ry, rz) as g2o expects.
    """
    lines = []
    for index, pose in enumerate(np.asarray(poses)):
        lines.append(f"VERTEX_SE3:QUAT {index} " + " ".join(f"{v:.9g}" for v in _pose_quat(pose)))
    upper = np.triu_indices(6)
    for i, j, relative, information in edges:
        values = " ".join(f"{v:.9g}" for v in _pose_quat(relative))
        info = " ".join(f"{v:.9g}" for v in np.asarray(information)[upper])
        lines.append(f"EDGE_SE3:QUAT {int(i)} {int(j)} {values} {info}")
    Path(path).write_text("\n".join(lines) + "\n")


def _pose_quat(pose: np.ndarray) -> np.ndarray:
    return np.concatenate([pose[:3, 3], Rotation.from_matrix(pose[:3, :3]).as_quat()])
