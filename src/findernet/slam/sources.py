"""What SLAM runs on: a ``SlamSource`` of scans (a KITTI-layout folder or a ROS bag topic, with ground truth when
known), and the odometry front-ends for it: KISS-ICP, drifted ground truth, or the user's own trajectory (a KITTI
or TUM file, or the bag's Odometry / PoseStamped topic)."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import numpy as np

from findernet.errors import ConfigError, ScanReadError, SequenceError
from findernet.geometry import Trajectory, interpolate_poses
from findernet.io.imu import StampedGravity
from findernet.io.trajectory import read_trajectory
from findernet.odometry import (
    DriftedOdometry,
    KissOdometry,
    KissOdometryConfig,
    StampedOdometry,
    TrajectoryOdometry,
)


@dataclass
class SlamSource:
    """Scans to run SLAM on: a KITTI-layout folder or a ROS bag topic, with ground truth when known."""

    name: str
    scans: object  # callable returning an iterator of (timestamp s, N x 4 points, or the ScanReadError reading it)
    total: int
    ground_truth: np.ndarray | None = None
    times: np.ndarray | None = None  # the scans' recorded times (s), when the source has them (times.txt)
    scans_in_source: int | None = None  # scans before max_frames: an odometry file has one pose for each
    bag: str | None = None  # the ROS bag the scans come from: their stamps are known only as they are read
    # the IMU's up direction in the sensor frame: one per scan (gravity.txt), or over time (a bag's Imu topic)
    gravity: np.ndarray | StampedGravity | None = None
    imu: dict | None = None  # where a bag's gravity comes from (topic, source, messages, imu_to_lidar)


def open_source(
    sequence=None,
    bag=None,
    topic: str = "/points",
    max_frames: int | None = None,
    imu_topic: str | None = None,
    imu_source: str = "auto",
    imu_to_lidar=None,
) -> SlamSource:
    """A SlamSource from a sequence folder (docs/sequence-format.md) or a ROS1/ROS2 bag's PointCloud2 topic.

    ``imu_topic``: a bag's sensor_msgs/Imu topic, its up direction (``imu_source``: auto, orientation or
    acceleration; ``imu_to_lidar`` the 3 x 3 rotation of IMU-frame vectors into the LiDAR frame) looked up at
    each scan's stamp (``io.rosbag.read_bag_gravity``)."""
    if (sequence is None) == (bag is None):
        raise ConfigError("give exactly one of a sequence folder or a bag")
    if imu_topic is not None and bag is None:
        raise ConfigError("an IMU topic is read from the scans' bag; give a bag")
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"max_frames must be >= 1, got {max_frames}")
    if bag is not None:
        from findernet.io.rosbag import count_bag_scans, read_bag_gravity, read_bag_scans

        total = count_bag_scans(bag, topic)
        scans_in_source, total = total, total if max_frames is None else min(total, max_frames)
        gravity = imu = None
        if imu_topic is not None:
            gravity, imu = read_bag_gravity(bag, imu_topic, imu_source, imu_to_lidar)
        return SlamSource(
            f"{Path(bag).name}:{topic}",
            lambda: islice(read_bag_scans(bag, topic, yield_errors=True), total),
            total,
            scans_in_source=scans_in_source,
            bag=str(bag),
            gravity=gravity,
            imu=imu,
        )
    from findernet.io import Sequence

    seq = Sequence.open(sequence)
    total = len(seq) if max_frames is None else min(len(seq), max_frames)
    times = seq.times if seq.times is not None else np.arange(len(seq), dtype=np.float64) * 0.1
    truth = None if seq.poses is None else seq.poses[:total]
    return SlamSource(
        str(sequence),
        lambda: ((float(times[k]), _read_or_error(seq, k)) for k in range(total)),
        total,
        truth,
        seq.times,
        len(seq),
        gravity=seq.gravity,
    )


def _read_or_error(sequence, k: int):
    """Scan ``k`` of a sequence, or the ScanReadError of reading it (the driver decides whether to skip it)."""
    try:
        return sequence.scan(k)
    except ScanReadError as exc:
        return exc


ODOMETRY_KINDS = ("kiss", "poses")  # besides these, --odometry takes a trajectory file


def make_odometry(
    kind,
    source: SlamSource,
    drift: float = 0.01,
    seed: int = 0,
    kiss_config: KissOdometryConfig | None = None,
    odometry_topic: str | None = None,
):
    """``kiss``: KISS-ICP on the scans; ``poses``: the ground truth with ``drift`` injected; any other value:
    a KITTI or TUM trajectory file of the user's odometry (``odometry_from_file``). ``odometry_topic``: the
    user's odometry from that Odometry / PoseStamped topic of the source's bag instead (``kind`` left at kiss),
    interpolated at each scan's stamp."""
    if odometry_topic is not None:
        if source.bag is None:
            raise ConfigError(f"{source.name}: an odometry topic is read from the scans' bag; give a bag")
        if kind != "kiss":
            raise ConfigError(f"odometry {str(kind)!r} and odometry topic {odometry_topic!r}: give one odometry")
        from findernet.io.rosbag import read_bag_poses

        msgtype, times, poses = read_bag_poses(source.bag, odometry_topic)
        return StampedOdometry(
            Trajectory(Path(source.bag), "tum", poses, times),
            f"{source.bag}: {odometry_topic}",
            {
                "path": source.bag,
                "topic": odometry_topic,
                "message_type": msgtype,
                "format": "bag",
                "matching": "by-timestamp",
                "poses_in_file": len(poses),
                "optimized": "optimized_tum.txt",
            },
        )
    if kind == "kiss":
        return KissOdometry(kiss_config or KissOdometryConfig())
    if kind == "poses":
        if source.ground_truth is None:
            raise ConfigError(f"{source.name}: --odometry poses needs ground-truth poses (poses.txt)")
        return DriftedOdometry(source.ground_truth, drift, seed=seed)
    if isinstance(kind, Path) or (isinstance(kind, str) and Path(kind).is_file()):
        return odometry_from_file(kind, source)
    raise ConfigError(f"odometry must be 'kiss', 'poses' or an existing trajectory file, got {kind!r}")


def odometry_from_file(path, source: SlamSource):
    """The user's odometry from a KITTI or TUM file, one pose per scan of the source (``matching`` per-scan),
    or, for a TUM file with another count, interpolated at the scans' stamps (``by-timestamp``): times.txt,
    or a bag's PointCloud2 stamps as each scan is read.

    Scans outside a TUM file's time span (a SequenceError before any work; from a bag a SlamError at that
    scan), a KITTI file with another count, or a TUM one for scans without recorded times are errors saying
    so. ``max_frames`` keeps the first poses of a per-scan file.
    """
    trajectory = read_trajectory(path)
    count = source.scans_in_source or source.total
    file = {
        "path": str(trajectory.path),
        "format": trajectory.format,
        "matching": "by-timestamp",
        "poses_in_file": len(trajectory.poses),
        "optimized": f"optimized_{trajectory.format}.txt",
    }
    if len(trajectory.poses) == count:
        poses, file["matching"] = trajectory.poses[: source.total], "per-scan"
    elif trajectory.times is not None and source.bag is not None:
        return StampedOdometry(trajectory, str(trajectory.path), file)
    elif trajectory.times is not None and source.times is not None:
        poses = interpolate_poses(trajectory, source.times[: source.total])
    else:
        need = (
            "times.txt beside the scans to match a TUM file's stamps"
            if trajectory.times is not None
            else "a TUM file (with timestamps) to interpolate at the scans' times"
        )
        raise SequenceError(
            f"{trajectory.path}: {len(trajectory.poses)} poses for {count} scans of {source.name}; "
            f"give one pose per scan, or {need}"
        )
    return TrajectoryOdometry(poses, name=str(trajectory.path), file=file)
