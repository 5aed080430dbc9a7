"""Submap keyframes: a scan merged with the robot's preceding scans, moved by the robot's own poses.

One scan from a drone at altitude sees no ground near its foot (a level OS0-128's lowest beam meets the
ground as far out as the drone is high) and, tilted, little on one side; the scans taken along the last
metres of flight fill the DEM in. The merged cloud, in the newest scan's sensor frame, then goes through
the usual front-end, so a keyframe still costs one latent on the wire. The poses only need to be right
relative to each other over the few seconds a submap spans, as a robot's odometry is;
``findernet.odometry.merge_poses`` gives ground-truth poses an odometry's drift for experiments.
"""

from __future__ import annotations

import numpy as np

from findernet.config import SubmapConfig
from findernet.errors import ConfigError, SequenceError
from findernet.geometry import relative_pose, transform_points


def submap_indices(index: int, config: SubmapConfig) -> list[int]:
    """The scans merged into keyframe ``index``, newest first (fewer at the start of a sequence)."""
    return [index - j * config.step for j in range(config.scans) if index - j * config.step >= 0]


def submap_scan(sequence, index: int, config: SubmapConfig = SubmapConfig(), poses=None) -> np.ndarray:
    """Scan ``index`` of a Sequence, with its submap's earlier scans moved into its sensor frame by ``poses``
    (default: the sequence's own; ``findernet.odometry.merge_poses`` gives them ``config``'s drift)."""
    scan = sequence.scan(index)
    if config.scans == 1:
        return scan
    if poses is None and config.drifted:
        raise ConfigError("submap_scan: a drifted merge needs the poses of findernet.odometry.merge_poses")
    if poses is None:
        poses = sequence.poses
    if poses is None:
        raise SequenceError(f"{sequence.root}: submap keyframes ({config.scans} scans) need the robot's poses")
    parts = [scan] + [
        transform_points(relative_pose(poses[index], poses[k]), sequence.scan(k))
        for k in submap_indices(index, config)[1:]
    ]
    return np.concatenate(parts)
