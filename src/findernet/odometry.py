"""Odometry front-ends for the SLAM pipeline: KISS-ICP, the user's own trajectory, and ground truth with
injected drift.

All expose ``step(points, timestamp) -> 4 x 4 sensor pose`` in the odometry frame, so the pipeline
does not care which one runs, and ``residual_m``: the last step's registration residual (None when
the front-end registers nothing). A user's trajectory (FAST-LIO2, LIO-SAM, a wheel/IMU filter) is
replayed pose by pose or interpolated at each scan's stamp; the drifted ground truth gives controlled
experiments a known, reproducible drift. ``OdometryHealthConfig`` bounds what a healthy step may look like.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from findernet.config import Config, SubmapConfig
from findernet.errors import ConfigError, InvalidScanError, SlamError
from findernet.geometry import interpolate_poses, relative_pose, rpy_matrix, se3
from findernet.submap import own_poses

ROTATION_TOLERANCE = 1e-4  # max |R^T R - I| and |det R - 1| of a pose accepted as a rotation


@dataclass(frozen=True)
class OdometryHealthConfig(Config):
    """Bounds of a healthy odometry step; a step beyond one is suspect (divergence, not ordinary drift).

    Motion bounds are physics: no road vehicle or walking robot exceeds ``max_speed_mps`` or
    ``max_turn_rate_dps`` (checked when the step's time difference is positive). The registration bound is
    KISS-ICP's: the median distance of the registered scan's points to the previous scan's points. On
    simulated drives (town, HDL-64 dense and HDL-32 at 0.5 m voxels, 0.9-3.5 m per step) correct steps stay
    below 0.8 m and diverged ones (off by > 0.5 m) above 1.6 m. Suspect steps at most ``merge_gap`` scans
    apart form one segment; a large residual alone can be a view change, so a segment of residuals only
    needs ``min_residual_steps`` steps, a motion bound counts at once.
    """

    max_speed_mps: float = 40.0  # 144 km/h
    max_turn_rate_dps: float = 180.0  # half a turn per second
    max_residual_m: float = 1.5  # median registration residual
    min_residual_steps: int = 2
    merge_gap: int = 2  # scans

    def __post_init__(self):
        bad = [
            name
            for name in ("max_speed_mps", "max_turn_rate_dps", "max_residual_m")
            if not (getattr(self, name) > 0 and np.isfinite(getattr(self, name)))
        ]
        if bad or self.min_residual_steps < 1 or self.merge_gap < 1:
            raise ConfigError(
                f"OdometryHealthConfig: {bad or ''} must be positive and finite, min_residual_steps and merge_gap >= 1"
            )


def check_pose(pose: np.ndarray, what: str) -> np.ndarray:
    """``pose`` as a float 4 x 4 rigid transform, or SlamError: a NaN or a non-rotation would break the graph."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise SlamError(f"{what}: pose is not a finite 4 x 4 matrix")
    rotation = pose[:3, :3]
    if (
        np.abs(rotation.T @ rotation - np.eye(3)).max() > ROTATION_TOLERANCE
        or abs(np.linalg.det(rotation) - 1.0) > ROTATION_TOLERANCE
        or np.any(pose[3] != (0, 0, 0, 1))
    ):
        raise SlamError(f"{what}: pose rotation is not orthonormal with determinant 1")
    return pose


@dataclass(frozen=True)
class KissOdometryConfig(Config):
    """The KISS-ICP parameters this project exposes (the rest keep KISS-ICP's defaults)."""

    max_range: float = 100.0  # m
    min_range: float = 2.0  # m, drops the ego vehicle's returns
    voxel_size: float | None = None  # m; None: max_range / 100, KISS-ICP's own rule
    max_points_per_voxel: int = 20
    max_num_threads: int = 1  # 1 keeps the result bit-for-bit reproducible

    def __post_init__(self):
        if not 0 <= self.min_range < self.max_range:
            raise ConfigError(
                f"KissOdometryConfig: need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}"
            )
        if self.voxel_size is not None and self.voxel_size <= 0:
            raise ConfigError(f"KissOdometryConfig: voxel_size must be positive, got {self.voxel_size}")


class KissOdometry:
    """KISS-ICP (Vizzo et al. 2023) point-to-point ICP against a local voxel map, no deskewing.

    Scans without per-point timestamps cannot be deskewed, so deskewing is off. ``residual_m``: median
    distance of the last registered scan (KISS-ICP's downsampled source) to the previous scan's points.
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
        self._previous = None  # cKDTree of the previous scan's points (downsampled at half a voxel)
        self.residual_m: float | None = None

    def step(self, points: np.ndarray | None, timestamp: float) -> np.ndarray:
        """Register one scan; returns its sensor pose (first scan = identity). ``points`` None (a scan that
        could not be read): the pose KISS-ICP's constant-velocity model predicts; its map is left as is and the
        next scan is registered from there."""
        from scipy.spatial import cKDTree

        if points is None:
            self._icp.last_pose = self._icp.last_pose @ self._icp.last_delta
            self.residual_m = self._previous = None
            return np.array(self._icp.last_pose, dtype=np.float64)
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        if len(xyz) < 10:
            raise InvalidScanError(f"KISS-ICP needs a scan with points, got {len(xyz)} at t={timestamp}")
        last_pose = self._icp.last_pose
        frame, source = self._icp.register_frame(np.ascontiguousarray(xyz), np.empty(0))
        pose = np.array(self._icp.last_pose, dtype=np.float64)
        if self._previous is not None and len(source):
            step = relative_pose(last_pose, pose)
            distances, _ = self._previous.query(source @ step[:3, :3].T + step[:3, 3])
            self.residual_m = float(np.median(distances))
        self._previous = cKDTree(self._icp.voxelize(frame)[1])
        return pose


class TrajectoryOdometry:
    """A trajectory the user's own odometry produced, replayed one pose per scan (the scans are not used).

    The poses may be in any frame: the pose graph uses only their relative motion and the first scan's pose.
    """

    residual_m = None  # registers nothing

    def __init__(self, poses: np.ndarray, name: str = "odometry trajectory", file: dict | None = None):
        self.poses = np.stack([check_pose(p, f"{name}: pose {k}") for k, p in enumerate(poses)])
        self.name = name
        self.file = file  # where the poses came from (report.json's odometry_file), None when given in memory
        self._index = 0

    def step(self, points: np.ndarray | None, timestamp: float) -> np.ndarray:
        """The next pose; SlamError once the trajectory has none left."""
        if self._index >= len(self.poses):
            raise SlamError(f"{self.name}: only {len(self.poses)} poses, scan {self._index} at t={timestamp} has none")
        self._index += 1
        return self.poses[self._index - 1].copy()


class StampedOdometry:
    """A timestamped trajectory of the user's odometry (a TUM file, a bag's odometry topic) interpolated at each
    scan's own stamp, as ``step`` receives it: SLERP of rotation, linear translation between the two poses
    around it (``geometry.interpolate_poses``). Scans whose stamps are known only while they are read (a
    bag) are matched without reading the source twice. A scan outside the trajectory's span is a SlamError
    naming ``name`` and the stamp: extrapolating would invent motion.
    """

    residual_m = None  # registers nothing

    def __init__(self, trajectory, name: str, file: dict | None = None):
        self.trajectory = trajectory  # geometry.Trajectory with times
        self.name = name
        self.file = file  # where the poses came from (report.json's odometry_file)
        self._index = 0

    def step(self, points: np.ndarray | None, timestamp: float) -> np.ndarray:
        """The pose at ``timestamp``; the scan itself is not used."""
        from dataclasses import replace

        times = self.trajectory.times
        if not times[0] <= timestamp <= times[-1]:
            raise SlamError(
                f"{self.name}: covers t = {float(times[0])!r} .. {float(times[-1])!r} s, but scan "
                f"{self._index} at t = {float(timestamp)!r} s lies outside it"
            )
        start = max(int(np.searchsorted(times, timestamp)) - 1, 0)  # the two poses around it: O(log n) a scan
        window = replace(
            self.trajectory, poses=self.trajectory.poses[start : start + 2], times=times[start : start + 2]
        )
        self._index += 1
        return interpolate_poses(window, np.array([timestamp], dtype=np.float64))[0]


class DriftedOdometry:
    """Ground-truth poses with a controlled, seeded drift, for experiments with a known error.

    Every increment between consecutive ground-truth poses of length d metres gets a heading bias of
    ``yaw_drift`` rad per metre (default ``2 * drift / 100``: a position error of about ``drift`` times
    the distance over a 100 m segment, the KITTI metric's shortest), Gaussian noise of std
    ``drift * d / 10`` on its translation and of std ``drift * d / 100`` rad on roll, pitch and yaw.
    ``drift = 0.01`` is "1% drift". No scale error by default (a loop closure cannot observe one); ``scale``
    lengthens every step's translation by that fraction, for experiments where it matters (submaps).
    """

    residual_m = None  # registers nothing

    def __init__(
        self,
        poses: np.ndarray,
        drift: float = 0.01,
        yaw_drift: float | None = None,
        seed: int = 0,
        scale: float = 0.0,
    ):
        if drift < 0 or not np.isfinite(drift) or not -1 < scale < 1:
            raise ConfigError(
                f"DriftedOdometry: drift must be a non-negative fraction and scale in (-1, 1), got {drift}, {scale}"
            )
        self.scale = float(scale)
        self.poses = np.stack([check_pose(p, f"DriftedOdometry: ground-truth pose {k}") for k, p in enumerate(poses)])
        self.drift = float(drift)
        self.yaw_drift = 2.0 * drift / 100.0 if yaw_drift is None else float(yaw_drift)
        self._rng = np.random.default_rng(seed)
        self._index = 0
        self._pose = self.poses[0].copy()

    def step(self, points: np.ndarray | None, timestamp: float) -> np.ndarray:
        """The next drifted pose; the scan itself is not used (None, a scan that could not be read, is fine)."""
        if self._index >= len(self.poses):
            raise InvalidScanError(
                f"DriftedOdometry: only {len(self.poses)} ground-truth poses, "
                f"scan {self._index} at t={timestamp} has none"
            )
        if self._index > 0:
            truth = relative_pose(self.poses[self._index - 1], self.poses[self._index])
            self._pose = self._pose @ self._perturb(truth)
        self._index += 1
        return self._pose.copy()

    def _perturb(self, increment: np.ndarray) -> np.ndarray:
        length = float(np.linalg.norm(increment[:3, 3]))
        translation = (1.0 + self.scale) * increment[:3, 3] + self._rng.normal(0.0, self.drift * length / 10.0, 3)
        roll, pitch, yaw = self._rng.normal(0.0, self.drift * length / 100.0, 3)
        noise = rpy_matrix(roll, pitch, yaw + self.yaw_drift * length)
        return se3(increment[:3, :3] @ noise, translation)


def merge_poses(sequence, config: SubmapConfig) -> np.ndarray | None:
    """The poses ``sequence``'s submaps are merged by: its own, or with ``config``'s drift injected; None for
    single-scan keyframes. SequenceError when submaps need poses the sequence lacks."""
    if config.scans == 1:
        return None
    poses = own_poses(sequence, config)
    if not config.drifted:
        return poses
    yaw = None if config.yaw_drift_deg_per_m is None else np.radians(config.yaw_drift_deg_per_m)
    odometry = DriftedOdometry(poses, config.drift, yaw, seed=config.drift_seed, scale=config.scale_drift)
    return np.stack([odometry.step(None, float(k)) for k in range(len(poses))])
