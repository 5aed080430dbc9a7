"""Sequence folders: the real kitti00_head layout and synthetic ones with gaps, mixed formats and errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from findernet.errors import SequenceError
from findernet.geometry import rpy_matrix
from findernet.io import Sequence
from findernet.io.kitti import write_kitti_bin
from findernet.io.pcd import write_pcd
from findernet.io.sequence import write_poses


def test_kitti00_head_scans_poses_and_times(kitti_head):
    seq = Sequence.open(kitti_head)
    assert len(seq) == 12
    np.testing.assert_array_equal(seq.frame_ids, [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 15])
    cam = np.loadtxt(kitti_head / "poses" / "00.txt").reshape(-1, 3, 4)
    tr_text = (kitti_head / "calib.txt").read_text().split("Tr:")[1].split()[:12]
    tr = np.vstack([np.array(tr_text, float).reshape(3, 4), [0, 0, 0, 1]])
    for k, frame in enumerate(seq.frame_ids):
        expected = np.vstack([cam[frame], [0, 0, 0, 1]]) @ tr
        np.testing.assert_allclose(seq.poses[k], expected, atol=1e-12)
    np.testing.assert_allclose(seq.times, np.loadtxt(kitti_head / "times.txt")[seq.frame_ids])
    assert seq.scan(0).shape == (124668, 4)
    assert seq.scan(11).shape == (121023, 4)  # frame 15, after the gap
    steps = np.linalg.norm(np.diff(seq.positions[:11], axis=0), axis=1)
    assert np.all((steps > 0.5) & (steps < 1.2))  # about 0.86 m per frame at the start of sequence 00


def test_kitti00_sensor_frame_is_level_at_start(kitti_head):
    seq = Sequence.open(kitti_head)
    # P.Tr maps Velodyne axes into the cam0 frame: Velodyne z (up) is camera -y.
    np.testing.assert_allclose(seq.poses[0][:3, 2], [0, -1, 0], atol=0.02)


def _synthetic(root: Path, frames: list[int], n_poses: int, tr: np.ndarray | None = None) -> np.ndarray:
    (root / "velodyne").mkdir(parents=True)
    rng = np.random.default_rng(3)
    for frame in frames:
        pts = rng.normal(size=(50, 4)).astype(np.float32)
        pts[:, 0] = frame  # the scan names its own frame number
        if frame % 2:
            write_pcd(root / "velodyne" / f"{frame:06d}.pcd", pts)
        else:
            write_kitti_bin(root / "velodyne" / f"{frame:06d}.bin", pts)
    (root / "velodyne" / "README.txt").write_text("not a scan")
    poses = np.tile(np.eye(4), (n_poses, 1, 1))
    for k in range(n_poses):
        poses[k, :3, :3] = rpy_matrix(0.0, 0.0, 0.1 * k)
        poses[k, :3, 3] = [2.0 * k, k, 0.0]
    write_poses(root / "poses.txt", poses)
    np.savetxt(root / "times.txt", 0.1 * np.arange(n_poses))
    if tr is not None:
        (root / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " +
                                        " ".join(f"{v:.12e}" for v in tr[:3].ravel()) + "\n")
    return poses


def test_synthetic_sequence_with_gaps_and_mixed_formats(tmp_path):
    frames = [0, 1, 4, 7, 8]
    poses = _synthetic(tmp_path, frames, n_poses=10)
    seq = Sequence.open(tmp_path)
    assert len(seq) == 5
    np.testing.assert_array_equal(seq.frame_ids, frames)
    np.testing.assert_allclose(seq.poses, poses[frames])
    np.testing.assert_allclose(seq.times, 0.1 * np.array(frames))
    for k, frame in enumerate(frames):
        assert np.all(seq.scan(k)[:, 0] == frame)
    assert [len(s) for s in seq] == [50] * 5


def test_synthetic_sequence_applies_calibration(tmp_path):
    tr = np.eye(4)
    tr[:3, :3] = rpy_matrix(0.0, 0.2, 0.3)
    tr[:3, 3] = [0.5, -0.1, 1.7]
    poses = _synthetic(tmp_path, [0, 3], n_poses=4, tr=tr)
    seq = Sequence.open(tmp_path)
    np.testing.assert_allclose(seq.poses, poses[[0, 3]] @ tr, atol=1e-9)


def test_sequence_without_poses(tmp_path):
    _synthetic(tmp_path, [0, 1], n_poses=2)
    (tmp_path / "poses.txt").unlink()
    seq = Sequence.open(tmp_path)
    assert seq.poses is None
    with pytest.raises(SequenceError, match="no poses.txt"):
        seq.require_poses()


@pytest.mark.parametrize(("setup", "message"), [
    (lambda root: (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n"), "needs line 5"),
    (lambda root: (root / "poses.txt").write_text("1 2 3\n" * 6), "12 numbers per line"),
    (lambda root: (root / "poses.txt").write_text(""), "empty"),
    (lambda root: (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 nan 0\n" * 6), "NaN"),
    (lambda root: (root / "times.txt").write_text("0.1\nabc\n"), "times.txt: not one time"),
    (lambda root: (root / "times.txt").write_text("0.1\n"), "too few lines"),
    (lambda root: (root / "calib.txt").write_text("Tr: 1 2 3\n"), "Tr line has 3 numbers"),
    (lambda root: (root / "calib.txt").write_text("P0: 1\n"), "no 'Tr:' line"),
    (lambda root: write_kitti_bin(root / "velodyne" / "5.bin", np.zeros((1, 4))), "share a frame number"),
])
def test_bad_sequence_folders(tmp_path, setup, message):
    _synthetic(tmp_path, [0, 5], n_poses=6)
    setup(tmp_path)
    with pytest.raises(SequenceError, match=message):
        Sequence.open(tmp_path)


def test_not_a_sequence_folder(tmp_path):
    with pytest.raises(SequenceError, match="not a folder"):
        Sequence.open(tmp_path / "absent")
    with pytest.raises(SequenceError, match="no velodyne/"):
        Sequence.open(tmp_path)
    (tmp_path / "velodyne").mkdir()
    (tmp_path / "velodyne" / "scan.bin").write_bytes(b"")
    with pytest.raises(SequenceError, match="no scans with numeric names"):
        Sequence.open(tmp_path)
