"""Rigid-body helpers shared by every stage: rotations, SE(3) algebra, pose errors, revisit pairs, and
timestamped trajectories interpolated at other times."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

from findernet.errors import SequenceError


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) . Ry(pitch) . Rx(roll), angles in radians."""
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def matrix_rpy(rotation: np.ndarray) -> tuple[float, float, float]:
    """Inverse of rpy_matrix: (roll, pitch, yaw) in radians."""
    yaw, pitch, roll = Rotation.from_matrix(rotation).as_euler("ZYX")
    return float(roll), float(pitch), float(yaw)


def se3(rotation: np.ndarray | None = None, translation=None) -> np.ndarray:
    """A 4 x 4 homogeneous transform from a 3 x 3 rotation and a 3-vector."""
    t = np.eye(4)
    if rotation is not None:
        t[:3, :3] = rotation
    if translation is not None:
        t[:3, 3] = translation
    return t


def poses_from_quaternions(rows: np.ndarray) -> np.ndarray:
    """K x 4 x 4 poses from K rows ``x y z qx qy qz qw`` (TUM's and ROS's order; quaternions normalized)."""
    rows = np.asarray(rows, dtype=np.float64)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, 3] = rows[:, :3]
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 3:7]).as_matrix()
    return poses


def se3_inverse(t: np.ndarray) -> np.ndarray:
    inv = np.eye(4)
    inv[:3, :3] = t[:3, :3].T
    inv[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return inv


def transform_points(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 transform to the xyz columns of N x 3 / N x 4 points (other columns kept)."""
    out = np.array(points, dtype=np.float32, copy=True)
    out[:, :3] = points[:, :3] @ t[:3, :3].T.astype(np.float32) + t[:3, 3].astype(np.float32)
    return out


def relative_pose(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """T_ab mapping points of frame b into frame a: inv(pose_a) . pose_b."""
    return se3_inverse(pose_a) @ pose_b


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Geodesic angle of a rotation matrix in degrees."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) between two 4 x 4 transforms."""
    delta = se3_inverse(truth) @ estimate
    return float(np.linalg.norm(delta[:3, 3])), rotation_angle_deg(delta[:3, :3])


def wrap_angle(angle):
    """Wrap radians to (-pi, pi]."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def revisit_pairs(positions: np.ndarray, max_distance: float = 4.0, exclusion: int = 50) -> np.ndarray:
    """All (i, j), i > j + exclusion, whose positions are closer than max_distance: M x 2 int array."""
    tree = cKDTree(positions)
    pairs = tree.query_pairs(max_distance, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = np.sort(pairs, axis=1)[:, ::-1]
    return pairs[pairs[:, 0] - pairs[:, 1] > exclusion].astype(np.int64)


@dataclass(frozen=True)
class Trajectory:
    """Poses read from a trajectory file: K x 4 x 4 rigid motions, with TUM's timestamps (None for KITTI)."""

    path: Path
    format: str  # kitti | tum
    poses: np.ndarray
    times: np.ndarray | None


def interpolate_poses(trajectory: Trajectory, times: np.ndarray) -> np.ndarray:
    """The trajectory's poses at ``times``: SLERP of rotation, linear translation between the two stamps
    around each; a time outside the trajectory's span is a SequenceError (extrapolation would invent motion)."""
    if trajectory.times is None:
        raise SequenceError(
            f"{trajectory.path}: a {trajectory.format.upper()} trajectory has no timestamps to interpolate at"
        )
    stamps, times = trajectory.times, np.asarray(times, dtype=np.float64)
    outside = np.flatnonzero((times < stamps[0]) | (times > stamps[-1]))
    if outside.size:
        raise SequenceError(
            f"{trajectory.path}: covers t = {float(stamps[0])!r} .. {float(stamps[-1])!r} s, but "
            f"{outside.size} scan(s) lie outside it (first: scan {outside[0]} at "
            f"t = {float(times[outside[0]])!r} s)"
        )
    poses = np.tile(np.eye(4), (len(times), 1, 1))
    if len(stamps) == 1:
        poses[:] = trajectory.poses[0]
        return poses
    poses[:, :3, :3] = Slerp(stamps, Rotation.from_matrix(trajectory.poses[:, :3, :3]))(times).as_matrix()
    for axis in range(3):
        poses[:, axis, 3] = np.interp(times, stamps, trajectory.poses[:, axis, 3])
    return poses
