"""Submap keyframes: which scans are merged, and that they land in the newest scan's frame."""

from __future__ import annotations

import numpy as np
import pytest

from findernet.config import SubmapConfig
from findernet.errors import ConfigError, SequenceError
from findernet.geometry import rpy_matrix, se3, transform_points
from findernet.io import Sequence
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import write_poses
from findernet.odometry import merge_poses
from findernet.submap import scans_after, submap_indices, submap_scan

LANDMARKS = np.array([[5.0, 2.0, 1.0], [-3.0, 4.0, 0.5], [8.0, -6.0, 2.0]])


def moving_sequence(root, with_poses: bool = True) -> list[np.ndarray]:
    """Five scans of three fixed world landmarks (one scan each), from a sensor that moves and turns."""
    (root / "velodyne").mkdir(parents=True)
    poses = [se3(rpy_matrix(0.05 * k, -0.03 * k, 0.2 * k), [1.5 * k, 0.4 * k, 0.1 * k]) for k in range(5)]
    for k, pose in enumerate(poses):
        world = LANDMARKS[k % 3][None]
        local = transform_points(np.linalg.inv(pose), np.c_[world, [[float(k)]]])
        write_kitti_bin(root / "velodyne" / f"{k:06d}.bin", local)
    if with_poses:
        write_poses(root / "poses.txt", np.array(poses))
    return poses


def test_submap_indices_walk_back_by_step_and_stop_at_the_start():
    assert submap_indices(9, SubmapConfig(scans=4, step=3)) == [9, 6, 3, 0]
    assert submap_indices(4, SubmapConfig(scans=4, step=3)) == [4, 1]
    assert submap_indices(2, SubmapConfig()) == [2]
    with pytest.raises(ConfigError, match="scans and step"):
        SubmapConfig(scans=0)


def test_centred_submap_indices_take_half_before_and_half_after_within_the_sequence():
    centred = SubmapConfig(scans=4, step=2, centred=True)
    assert submap_indices(10, centred, 20) == [10, 6, 8, 12]  # 2 before, its own, 1 after
    assert submap_indices(1, centred, 20) == [1, 3] and submap_indices(19, centred, 20) == [19, 15, 17]
    assert submap_indices(5, SubmapConfig(scans=5, centred=True), 8) == [5, 3, 4, 6, 7]
    with pytest.raises(ConfigError, match="needs the sequence's length"):
        submap_indices(5, centred)


@pytest.mark.parametrize("scans, step", [(2, 1), (3, 1), (4, 2), (20, 2), (21, 3)])
def test_scans_after_is_how_far_ahead_a_submap_reaches(scans, step):
    centred = SubmapConfig(scans=scans, step=step, centred=True)
    assert scans_after(centred) == max(submap_indices(100, centred, 1000)) - 100
    assert scans_after(SubmapConfig(scans=scans, step=step)) == 0


def test_a_centred_submap_brings_later_scans_into_the_keyframes_frame(tmp_path):
    poses = moving_sequence(tmp_path)
    sequence = Sequence.open(tmp_path)
    merged = submap_scan(sequence, 2, SubmapConfig(scans=3, centred=True))
    assert np.array_equal(merged[0], sequence.scan(2)[0]) and sorted(np.round(merged[:, 3])) == [1.0, 2.0, 3.0]
    for row in merged:  # scans 1 and 3, before and after, seen from pose 2
        k = int(round(row[3]))
        expected = transform_points(np.linalg.inv(poses[2]), LANDMARKS[k % 3][None])[0]
        np.testing.assert_allclose(row[:3], expected, atol=1e-4)


def test_submap_scan_moves_earlier_scans_into_the_newest_frame(tmp_path):
    poses = moving_sequence(tmp_path)
    sequence = Sequence.open(tmp_path)
    merged = submap_scan(sequence, 4, SubmapConfig(scans=3, step=1))
    assert len(merged) == 3 and merged.shape[1] == 4
    assert np.array_equal(merged[0], sequence.scan(4)[0])  # the newest scan first, untouched
    for row in merged:  # each merged point is its scan's landmark, seen from the newest pose
        k = int(round(row[3]))
        expected = transform_points(np.linalg.inv(poses[4]), LANDMARKS[k % 3][None])[0]
        np.testing.assert_allclose(row[:3], expected, atol=1e-4)
    assert np.array_equal(submap_scan(sequence, 4), sequence.scan(4))


def test_submap_without_poses_is_a_clear_error(tmp_path):
    moving_sequence(tmp_path, with_poses=False)
    sequence = Sequence.open(tmp_path)
    with pytest.raises(SequenceError, match="need the robot's poses"):
        submap_scan(sequence, 3, SubmapConfig(scans=2))
    assert len(submap_scan(sequence, 3)) == 1


def test_drifted_submaps_merge_by_a_seeded_odometry_not_by_the_exact_poses(tmp_path):
    poses = moving_sequence(tmp_path)
    sequence = Sequence.open(tmp_path)
    exact = SubmapConfig(scans=3)
    assert merge_poses(sequence, SubmapConfig()) is None  # single scans merge nothing
    assert merge_poses(sequence, exact) is sequence.poses
    drifted = SubmapConfig(scans=3, drift=0.05, yaw_drift_deg_per_m=0.5, drift_seed=3)
    odometry = merge_poses(sequence, drifted)
    np.testing.assert_allclose(odometry[0], poses[0])  # odometry starts at the first pose, then drifts
    assert np.abs(odometry[1:, :3, 3] - np.array(poses)[1:, :3, 3]).max() > 1e-3
    np.testing.assert_array_equal(odometry, merge_poses(sequence, drifted))  # seeded: the same twice
    assert not np.array_equal(odometry, merge_poses(sequence, SubmapConfig(scans=3, drift=0.05, drift_seed=4)))
    merged = submap_scan(sequence, 4, drifted, odometry)
    with pytest.raises(ConfigError, match="merge_poses"):
        submap_scan(sequence, 4, drifted)  # a drift in the config is never silently dropped
    assert np.abs(merged[1:, :3] - submap_scan(sequence, 4, exact)[1:, :3]).max() > 1e-3  # the drift shows
    scaled = merge_poses(sequence, SubmapConfig(scans=3, scale_drift=0.1))  # a 10 % scale error alone, no noise
    np.testing.assert_allclose(np.diff(scaled[:, :3, 3], axis=0), 1.1 * np.diff(np.array(poses)[:, :3, 3], axis=0))
    for bad in (dict(drift=1.0), dict(drift=-0.1), dict(yaw_drift_deg_per_m=-1.0), dict(scale_drift=-0.01)):
        with pytest.raises(ConfigError, match="drift"):
            SubmapConfig(**bad)
