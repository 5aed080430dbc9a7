"""LiDAR odometry front-ends for the SLAM pipeline: KISS-ICP, and ground truth with injected drift.

Both expose ``step(points, timestamp) -> 4 x 4 sensor pose`` in the odometry frame, so the pipeline
does not care which one runs. The drifted ground truth gives controlled experiments a known,
reproducible drift.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from findernet.config import _Config
from findernet.errors import ConfigError, InvalidScanError
from findernet.geometry import relative_pose, rpy_matrix, se3


@dataclass(frozen=True)
class KissOdometryConfig(_Config):
    """The KISS-ICP parameters this project exposes (the rest keep KISS-ICP's defaults)."""

    max_range: float = 100.0  # m
    min_range: float = 2.0  # m, drops the ego vehicle's returns
    voxel_size: float | None = None  # m; None: max_range / 100, KISS-ICP's own rule
    max_points_per_voxel: int = 20
    max_num_threads: int = 1  # 1 keeps the result bit-for-bit reproducible

    def __post_init__(self):
        if not 0 <= self.min_range < self.max_range:
            raise ConfigError(f"KissOdometryConfig: need 0 <= min_range < max_range, got "
                              f"{self.min_range}, {self.max_range}")
        if self.voxel_size is not None and self.voxel_size <= 0:
            raise ConfigError(f"KissOdometryConfig: voxel_size must be positive, got {self.voxel_size}")


class KissOdometry:
    """KISS-ICP (Vizzo et al. 2023) point-to-point ICP against a local voxel map, no deskewing.

    Scans without per-point timestamps cannot be deskewed, so deskewing is off.
    """

    def __init__(self, config: KissOdometryConfig = KissOdometryConfig()):
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        kiss = KISSConfig()
        kiss.data.max_range = config.max_range
        kiss.data.min_range = config.min_range
        kiss.data.deskew = False
        kiss.mapping.voxel_size = config.voxel_size or config.max_range / 100.0
        kiss.mapping.max_points_per_voxel = config.max_points_per_voxel
        kiss.registration.max_num_threads = config.max_num_threads
        self.config = config
        self._icp = KissICP(kiss)

    def step(self, points: np.ndarray, timestamp: float) -> np.ndarray:
        """Register one scan; returns its sensor pose (first scan = identity)."""
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        if len(xyz) < 10:
            raise InvalidScanError(f"KISS-ICP needs a scan with points, got {len(xyz)} at t={timestamp}")
        self._icp.register_frame(np.ascontiguousarray(xyz), np.empty(0))
        return np.array(self._icp.last_pose, dtype=np.float64)


class DriftedOdometry:
    """Ground-truth poses with a controlled, seeded drift, for experiments with a known error.

    Every increment between consecutive ground-truth poses of length d metres gets a heading bias of
    ``yaw_drift`` rad per metre (default ``2 * drift / 100``: a position error of about ``drift`` times
    the distance over a 100 m segment, the KITTI metric's shortest), Gaussian noise of std
    ``drift * d / 10`` on its translation and of std ``drift * d / 100`` rad on roll, pitch and yaw.
    ``drift = 0.01`` is "1% drift". There is no scale error: a loop closure cannot observe one.
    """

    def __init__(self, poses: np.ndarray, drift: float = 0.01, yaw_drift: float | None = None, seed: int = 0):
        if drift < 0 or not np.isfinite(drift):
            raise ConfigError(f"DriftedOdometry: drift must be a non-negative fraction, got {drift}")
        self.poses = np.asarray(poses, dtype=np.float64)
        self.drift = float(drift)
        self.yaw_drift = 2.0 * drift / 100.0 if yaw_drift is None else float(yaw_drift)
        self._rng = np.random.default_rng(seed)
        self._index = 0
        self._pose = self.poses[0].copy()

    def step(self, points: np.ndarray, timestamp: float) -> np.ndarray:
        """The next drifted pose; the scan itself is not used."""
        if self._index >= len(self.poses):
            raise InvalidScanError(f"DriftedOdometry: only {len(self.poses)} ground-truth poses, "
                                   f"scan {self._index} at t={timestamp} has none")
        if self._index > 0:
            truth = relative_pose(self.poses[self._index - 1], self.poses[self._index])
            self._pose = self._pose @ self._perturb(truth)
        self._index += 1
        return self._pose.copy()

    def _perturb(self, increment: np.ndarray) -> np.ndarray:
        length = float(np.linalg.norm(increment[:3, 3]))
        translation = increment[:3, 3] + self._rng.normal(0.0, self.drift * length / 10.0, 3)
        roll, pitch, yaw = self._rng.normal(0.0, self.drift * length / 100.0, 3)
        noise = rpy_matrix(roll, pitch, yaw + self.yaw_drift * length)
        return se3(increment[:3, :3] @ noise, translation)
