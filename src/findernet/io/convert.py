"""A ROS bag as a KITTI-layout sequence folder (docs/sequence-format.md), so that every command taking ``--sequence``
(detect, eval, dem, experiments) runs on a bag: its PointCloud2 scans as velodyne/*.bin, their stamps as times.txt,
poses.txt from its odometry topic and gravity.txt from its IMU topic, each interpolated at the scans' stamps.

Frames are numbered in the order they are written. A scan that cannot be decoded, is stamped no later than the frame
before it, or lies outside the odometry's time span or more than ``io.imu.MAX_GAP_S`` from any IMU sample, is left
out and listed in bag.json (with each frame's message index and stamp), so every line of the folder's files is a
measured one.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from findernet.errors import ConfigError, FinderNetError
from findernet.geometry import Trajectory, interpolate_poses
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import GRAVITY_FILE, write_poses

BAG_INFO = "bag.json"  # where the folder came from: topics, each frame's message and stamp, the scans left out


def bag_to_sequence(
    bag,
    topic: str,
    out,
    *,
    odometry_topic: str | None = None,
    imu_topic: str | None = None,
    imu_source: str = "auto",
    imu_to_lidar=None,
    max_frames: int | None = None,
    progress: bool = False,
) -> dict:
    """Write ``out`` (a new or empty folder) from ``topic`` of ``bag``; returns what bag.json holds.

    ``odometry_topic`` (nav_msgs/Odometry or geometry_msgs/PoseStamped) gives poses.txt: its poses interpolated
    at each scan's stamp, as ``slam --odometry-topic`` does. ``imu_topic`` (sensor_msgs/Imu) gives gravity.txt:
    the up direction over each scan's sweep (``io.rosbag.read_bag_gravity``, ``imu_source`` and ``imu_to_lidar``
    as there). ``max_frames``: stop after that many frames are written.
    """
    from tqdm import tqdm

    from findernet.io.rosbag import count_bag_scans, read_bag_gravity, read_bag_poses, read_bag_scans

    out = Path(out)
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"max_frames must be >= 1, got {max_frames}")
    if (out / "velodyne").is_dir() and any((out / "velodyne").iterdir()):
        raise ConfigError(
            f"{out}: already holds scans (velodyne/); convert into a new or empty folder (one a conversion left "
            "part-way can be deleted and converted again)"
        )
    messages = count_bag_scans(bag, topic)  # checks the topic before anything is read or written
    odometry = gravity = None
    info: dict = {"bag": str(bag), "topic": topic, "odometry_topic": odometry_topic, "imu": None}
    if odometry_topic is not None:
        msgtype, stamps, poses = read_bag_poses(bag, odometry_topic)
        odometry = Trajectory(Path(bag), "tum", poses, stamps)
        info["odometry_message_type"] = msgtype
    if imu_topic is not None:
        gravity, info["imu"] = read_bag_gravity(bag, imu_topic, imu_source, imu_to_lidar)
    (out / "velodyne").mkdir(parents=True, exist_ok=True)
    frames, skipped, ups = [], [], []
    bar = tqdm(total=messages, desc="convert", unit="scan", disable=not progress)
    for message, (stamp, points) in enumerate(read_bag_scans(bag, topic, yield_errors=True)):
        bar.update(1)
        reason, up = _reason_to_skip(points, stamp, odometry, frames[-1]["stamp"] if frames else None), None
        if reason is None and gravity is not None:
            up = gravity.at(stamp)
            reason = None if up is not None else f"no IMU sample within {gravity.max_gap_s} s"
        if reason is not None:
            skipped.append({"message": message, "stamp": stamp, "reason": reason})
            continue
        write_kitti_bin(out / "velodyne" / f"{len(frames):06d}.bin", points)
        frames.append({"message": message, "stamp": stamp, "points": len(points)})
        ups.append(up)
        if max_frames is not None and len(frames) == max_frames:
            break
    bar.close()
    if not frames:
        why = f"{len(skipped)} left out, the first: {skipped[0]['reason']}" if skipped else "the topic has no messages"
        raise ConfigError(f"{bag}: no scan of {topic} could be written ({why})")
    stamps = np.array([frame["stamp"] for frame in frames])
    np.savetxt(out / "times.txt", stamps - stamps[0], fmt="%.9f")
    if odometry is not None:
        write_poses(out / "poses.txt", interpolate_poses(odometry, stamps))
    if gravity is not None:
        np.savetxt(out / GRAVITY_FILE, np.stack(ups), fmt="%.9f")
    info.update(first_stamp=float(stamps[0]), frames=frames, skipped=skipped)
    (out / BAG_INFO).write_text(json.dumps(info, indent=1) + "\n")
    return info


def _reason_to_skip(points, stamp: float, odometry: Trajectory | None, previous: float | None) -> str | None:
    """Why a scan cannot be a frame: it did not decode, its stamp is not after the last frame's (times.txt must
    increase), or the odometry does not cover it."""
    if isinstance(points, FinderNetError):
        return str(points)
    if previous is not None and stamp <= previous:
        return f"stamp {stamp!r} s is not after the previous frame's ({previous!r} s)"
    if odometry is not None and not odometry.times[0] <= stamp <= odometry.times[-1]:
        return f"outside the odometry's time span ({odometry.times[0]!r} .. {odometry.times[-1]!r} s)"
    return None
