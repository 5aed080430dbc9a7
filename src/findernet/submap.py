"""Submap keyframes: a scan merged with the robot's preceding scans (or those around it), moved by its own poses.

One scan from a drone at altitude sees no ground near its foot (a level OS0-128's lowest beam meets the
ground as far out as the drone is high) and, tilted, little on one side; the scans taken along the last
metres of flight fill the DEM in. The merged cloud, in the newest scan's sensor frame, then goes through
the usual front-end, so a keyframe still costs one latent on the wire. The poses only need to be right
relative to each other over the few seconds a submap spans, as a robot's odometry is;
``findernet.odometry.merge_poses`` gives ground-truth poses an odometry's drift for experiments. A centred
submap takes the scans after the keyframe's as well: where the robot crosses its earlier path at an angle, the
earlier pass's trailing scans saw the crossing from elsewhere than the later pass's did, the scans on both
sides of it cover it alike.
"""

from __future__ import annotations

import numpy as np

from findernet.config import SubmapConfig
from findernet.errors import ConfigError, SequenceError
from findernet.geometry import relative_pose, transform_points


def submap_indices(index: int, config: SubmapConfig, count: int | None = None) -> list[int]:
    """The scans merged into keyframe ``index``, its own first: the ``scans - 1`` before it, or, ``centred``, half
    before and half after (``scans // 2`` before); fewer at the ends of a sequence of ``count`` scans."""
    if not config.centred:
        return [index - j * config.step for j in range(config.scans) if index - j * config.step >= 0]
    if count is None:
        raise ConfigError("submap_indices: a centred submap needs the sequence's length")
    half = config.scans // 2
    around = [index + j * config.step for j in range(-half, config.scans - half) if j]
    return [index] + [k for k in around if 0 <= k < count]


def scans_after(config: SubmapConfig) -> int:
    """How many scans after its own a keyframe's submap reaches, hence how late it can be made online: ``(scans - 1
    - scans // 2) x step`` for a centred one (``submap_indices``), 0 for one of the preceding scans."""
    return (config.scans - 1 - config.scans // 2) * config.step if config.centred else 0


def own_poses(sequence, config: SubmapConfig) -> np.ndarray:
    """The sequence's poses, which its submaps of ``config.scans`` scans are merged by; SequenceError without them."""
    if sequence.poses is None:
        raise SequenceError(f"{sequence.root}: submap keyframes ({config.scans} scans) need the robot's poses")
    return sequence.poses


def submap_scan(sequence, index: int, config: SubmapConfig = SubmapConfig(), poses=None) -> np.ndarray:
    """Scan ``index`` of a Sequence, with its submap's earlier scans moved into its sensor frame by ``poses``
    (default: the sequence's own; ``findernet.odometry.merge_poses`` gives them ``config``'s drift)."""
    scan = sequence.scan(index)
    if config.scans == 1:
        return scan
    if poses is None and config.drifted:
        raise ConfigError("submap_scan: a drifted merge needs the poses of findernet.odometry.merge_poses")
    poses = own_poses(sequence, config) if poses is None else poses
    parts = [scan] + [
        transform_points(relative_pose(poses[index], poses[k]), sequence.scan(k))
        for k in submap_indices(index, config, len(sequence))[1:]
    ]
    return np.concatenate(parts)
