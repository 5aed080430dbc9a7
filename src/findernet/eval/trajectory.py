"""Trajectory accuracy and the field's trajectory / pose-graph file formats.

ATE is the RMSE of position errors after the SE(3) (no scale) Umeyama alignment of the estimate onto
the ground truth, as in the TUM RGB-D benchmark and evo's ``evo_ape --align``; computed here so the
project does not depend on GPL code. Trajectories are read and written as KITTI (12 numbers per line,
3 x 4 row-major [R|t]) or TUM (``t x y z qx qy qz qw``), the two formats evo reads (``evo_traj kitti`` /
``evo_traj tum``); the pose graph is written as g2o, which GTSAM's ``readG2o`` loads.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from findernet.errors import ConfigError, SequenceError
from findernet.geometry import Trajectory, poses_from_quaternions

TRAJECTORY_FORMATS = {12: "kitti", 8: "tum"}  # numbers per line -> format
QUATERNION_TOLERANCE = 1e-3  # max | |q| - 1 | of a TUM quaternion, the rotation tolerance of io.sequence


def read_trajectory(path) -> Trajectory:
    """A KITTI or TUM trajectory file, told apart by its numbers per line; '#' lines are comments.

    Poses are checked as a sequence's are (finite, rotation orthonormal within io.sequence's tolerance,
    determinant +1; TUM: unit quaternions, strictly increasing times) and their rotations are then
    re-orthonormalised, so 6-digit files give exact rotations. A bad line is a SequenceError naming it.
    """
    from findernet.io.sequence import _read_matrices, _read_numbers

    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: no such trajectory file")
    rows = _read_numbers(path, ndmin=2, what="a KITTI (12 numbers per line) or TUM (8 numbers per line) trajectory")
    kind = TRAJECTORY_FORMATS.get(rows.shape[1])
    if kind is None:
        raise SequenceError(f"{path}: {rows.shape[1]} numbers per line; a trajectory is KITTI (12: a 3 x 4 [R|t]) "
                            "or TUM (8: t x y z qx qy qz qw)")
    if kind == "kitti":
        poses, times = _read_matrices(path), None
    else:
        finite = np.isfinite(rows).all(axis=1)
        if not finite.all():
            raise SequenceError(f"{path} line {np.argmin(finite) + 1}: contains NaN or Inf")
        norms = np.linalg.norm(rows[:, 4:], axis=1)
        bad = np.flatnonzero(np.abs(norms - 1.0) > QUATERNION_TOLERANCE)
        if bad.size:
            raise SequenceError(f"{path} line {bad[0] + 1}: quaternion norm {norms[bad[0]]:.6g} is not 1 "
                                f"(tolerance {QUATERNION_TOLERANCE:g})")
        times = rows[:, 0]
        late = np.flatnonzero(np.diff(times) <= 0)
        if late.size:
            raise SequenceError(f"{path} line {late[0] + 2}: t = {float(times[late[0] + 1])!r} s is not later "
                                f"than line {late[0] + 1}; times must increase strictly")
        poses = poses_from_quaternions(rows[:, 1:])
    poses[:, :3, :3] = Rotation.from_matrix(poses[:, :3, :3]).as_matrix()
    return Trajectory(path, kind, poses, times)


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
