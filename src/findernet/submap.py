"""Submap keyframes: a scan merged with the robot's preceding scans, moved by the robot's own poses.

One scan from a drone at altitude sees no ground near its foot (a level OS0-128's lowest beam meets the
ground as far out as the drone is high) and, tilted, little on one side; the scans taken along the last
metres of flight fill the DEM in. The merged cloud, in the newest scan's sensor frame, then goes through
the usual front-end, so a keyframe still costs one latent on the wire. The poses only need to be right
relative to each other over the few seconds a submap spans, as a robot's odometry is; ``merge_poses``
gives ground-truth poses an odometry's drift for experiments.
"""

from __future__ import annotations

import numpy as np

from findernet.config import SubmapConfig
from findernet.errors import SequenceError
from findernet.geometry import relative_pose, transform_points
from findernet.odometry import DriftedOdometry


def submap_indices(index: int, config: SubmapConfig) -> list[int]:
    """The scans merged into keyframe ``index``, newest first (fewer at the start of a sequence)."""
    return [index - j * config.step for j in range(config.scans) if index - j * config.step >= 0]


def merge_poses(sequence, config: SubmapConfig) -> np.ndarray | None:
    """The poses ``sequence``'s submaps are merged by: its own, or with ``config``'s drift injected; None for
    single-scan keyframes. SequenceError when submaps need poses the sequence lacks."""
    if config.scans == 1:
        return None
    if sequence.poses is None:
        raise SequenceError(f"{sequence.root}: submap keyframes ({config.scans} scans) need the robot's poses")
    if not (config.drift or config.yaw_drift_deg_per_m or config.scale_drift):
        return sequence.poses
    yaw = None if config.yaw_drift_deg_per_m is None else np.radians(config.yaw_drift_deg_per_m)
    odometry = DriftedOdometry(sequence.poses, config.drift, yaw, seed=config.drift_seed, scale=config.scale_drift)
    return np.stack([odometry.step(None, float(k)) for k in range(len(sequence.poses))])


def submap_scan(sequence, index: int, config: SubmapConfig = SubmapConfig(), poses=None) -> np.ndarray:
    """Scan ``index`` of a Sequence, with its submap's earlier scans moved into its sensor frame by ``poses``
    (default ``merge_poses``; pass them to merge many keyframes without recomputing them)."""
    scan = sequence.scan(index)
    if config.scans == 1:
        return scan
    poses = merge_poses(sequence, config) if poses is None else poses
    parts = [scan] + [
        transform_points(relative_pose(poses[index], poses[k]), sequence.scan(k))
        for k in submap_indices(index, config)[1:]
    ]
    return np.concatenate(parts)
