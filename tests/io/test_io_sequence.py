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
        (root / "calib.txt").write_text(
            "P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(f"{v:.12e}" for v in tr[:3].ravel()) + "\n"
        )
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


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (
            lambda root: (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n"),
            r"poses.txt: 1 line but scan 000005.pcd is frame 5, which needs line 6$",
        ),
        (lambda root: (root / "poses.txt").write_text("1 2 3\n" * 6), "12 numbers per line"),
        (lambda root: (root / "poses.txt").write_text(""), "empty"),
        (lambda root: (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 nan 0\n" * 6), "NaN"),
        (lambda root: (root / "times.txt").write_text("0.1\nabc\n"), "times.txt: not one time"),
        (lambda root: (root / "times.txt").write_text("0.1\n"), "times.txt: 1 line but scan 000005.pcd is frame 5"),
        (lambda root: (root / "calib.txt").write_text("Tr: 1 2 3\n"), "Tr line has 3 numbers"),
        (lambda root: (root / "calib.txt").write_text("P0: 1\n"), "no 'Tr:' line"),
        (lambda root: write_kitti_bin(root / "velodyne" / "5.bin", np.zeros((1, 4))), "share a frame number"),
    ],
)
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
    (tmp_path / "velodyne" / "notes.txt").write_text("not a scan")
    with pytest.raises(SequenceError, match=r"velodyne: no scans \(\.bin, \.las"):
        Sequence.open(tmp_path)


SHARED_DATA = Path(__file__).resolve().parents[3] / "shared" / "data"


def _named(root: Path, names: list[str], n_poses: int | None = None) -> None:
    """Scans under the given file names, each holding its frame number in x; identity-rotation poses."""
    (root / "velodyne").mkdir(parents=True, exist_ok=True)
    for name in names:
        write_kitti_bin(root / "velodyne" / name, np.full((3, 4), int(Path(name).stem), np.float32))
    if n_poses is not None:
        poses = np.tile(np.eye(4), (n_poses, 1, 1))
        poses[:, 0, 3] = np.arange(n_poses)
        write_poses(root / "poses.txt", poses)
        np.savetxt(root / "times.txt", 0.1 * np.arange(n_poses))


def test_unpadded_names_load_in_frame_number_order(tmp_path):
    _named(tmp_path / "unpadded", [f"{k}.bin" for k in range(120)], n_poses=120)
    _named(tmp_path / "kitti", [f"{k:06d}.bin" for k in range(120)], n_poses=120)
    unpadded, kitti = Sequence.open(tmp_path / "unpadded"), Sequence.open(tmp_path / "kitti")
    np.testing.assert_array_equal(unpadded.frame_ids, np.arange(120))
    assert [p.name for p in unpadded.scan_paths[9:12]] == ["9.bin", "10.bin", "11.bin"]
    np.testing.assert_array_equal(unpadded.poses, kitti.poses)
    np.testing.assert_array_equal(unpadded.times, kitti.times)
    np.testing.assert_array_equal(unpadded.positions[:, 0], np.arange(120))
    assert all(unpadded.scan(k)[0, 0] == k for k in (0, 9, 10, 99, 100, 119))


def test_numbers_longer_than_the_padding_and_hidden_files(tmp_path):
    _named(tmp_path, ["098.bin", "099.bin", "100.bin", "1000.bin"], n_poses=1001)
    (tmp_path / "velodyne" / "._000098.bin").write_bytes(b"\0" * 4096)  # macOS resource fork: not a scan
    seq = Sequence.open(tmp_path)
    np.testing.assert_array_equal(seq.frame_ids, [98, 99, 100, 1000])
    np.testing.assert_array_equal(seq.positions[:, 0], [98, 99, 100, 1000])


@pytest.mark.parametrize(
    ("names", "message"),
    [
        (
            ["9.bin", "10.bin", "011.bin"],
            r"mix zero-padding widths: 9\.bin, 10\.bin not padded to 3 digits like 011\.bin",
        ),
        (["000000.bin", "000001.bin", "2.bin"], r"2\.bin not padded to 6 digits like 000000\.bin"),
        (["0007.bin", "008.bin"], r"008\.bin not padded to 4 digits like 0007\.bin"),
        (["7.bin", "007.bin", "8.bin"], r"share a frame number: 007\.bin, 7\.bin$"),
        (["000001.bin", "000001.npy"], r"share a frame number: 000001\.bin, 000001\.npy$"),
        (
            ["000000.bin", "scan.bin", "000001_old.bin", "-1.bin", "1e3.bin", "\u0663.bin"],
            r"scan names must be frame numbers \(000123\.bin\); not numbers: -1\.bin, 000001_old\.bin, 1e3\.bin, "
            r"scan\.bin,",
        ),
        (
            [f"x{k}.bin" for k in range(9)],
            r"not numbers: x0\.bin, x1\.bin, x2\.bin, x3\.bin, x4\.bin, x5\.bin and 3 more$",
        ),
    ],
)
def test_ambiguous_scan_names_are_errors_naming_the_files(tmp_path, names, message):
    _named(tmp_path, [], n_poses=10)
    for name in names:
        (tmp_path / "velodyne" / name).write_bytes(np.zeros(4, np.float32).tobytes())
    with pytest.raises(SequenceError, match=message):
        Sequence.open(tmp_path)


def test_pose_and_time_lines_go_by_frame_number_not_by_file(tmp_path):
    _named(tmp_path, [f"{k:06d}.bin" for k in range(1, 6)], n_poses=5)  # numbered from 1, one line per file
    with pytest.raises(
        SequenceError,
        match=r"poses.txt: 5 lines but scan 000005.bin is frame 5, which needs "
        r"line 6; 5 is the number of scans, but lines go by frame number",
    ):
        Sequence.open(tmp_path)


def _pose_line(rotation, translation=(1.0, 2.0, 3.0)) -> str:
    pose = np.column_stack([np.asarray(rotation, float), translation])
    return " ".join(f"{v:.9e}" for v in pose.ravel())


NEAR_ROTATION = rpy_matrix(0.1, 0.2, 0.3) + 4e-4 * np.triu(np.ones((3, 3)))  # |R^T R - I| about 9e-4


@pytest.mark.parametrize(
    ("bad_line", "message"),
    [
        (
            _pose_line(np.zeros((3, 3))),
            r"poses.txt line 4: rotation is not orthonormal \(max \|R\^T R - I\| = 1, "
            r"tolerance 0.001\)",
        ),
        (_pose_line(1.01 * np.eye(3)), r"line 4: rotation is not orthonormal \(max \|R\^T R - I\| = 0.0201"),
        (_pose_line(np.diag([1.0, 1.0, -1.0])), r"line 4: rotation is a reflection \(determinant -1.000\)"),
        (_pose_line(np.eye(3), (0.0, np.inf, 0.0)), "line 4: contains NaN or Inf"),
        (_pose_line(np.eye(3)).replace("1.000000000e+00", "nan", 1), "line 4: contains NaN or Inf"),
    ],
)
def test_poses_must_be_rigid_motions(tmp_path, bad_line, message):
    _named(tmp_path, ["000000.bin", "000001.bin"])
    good = _pose_line(rpy_matrix(0.1, 0.2, 0.3))
    (tmp_path / "poses.txt").write_text("\n".join([good, good, _pose_line(NEAR_ROTATION), bad_line, good]) + "\n")
    with pytest.raises(SequenceError, match=message):
        Sequence.open(tmp_path)


def test_rotations_within_the_tolerance_are_kept_as_given(tmp_path):
    _named(tmp_path, ["000000.bin", "000001.bin"])
    (tmp_path / "poses.txt").write_text(_pose_line(np.eye(3)) + "\n" + _pose_line(NEAR_ROTATION) + "\n")
    np.testing.assert_allclose(Sequence.open(tmp_path).poses[1, :3, :3], NEAR_ROTATION, atol=1e-9)


@pytest.mark.parametrize(
    ("tr_line", "message"),
    [
        ("Tr: " + _pose_line(2 * np.eye(3)), r"calib.txt: Tr line: rotation is not orthonormal"),
        ("Tr: " + _pose_line(-np.eye(3)), r"calib.txt: Tr line: rotation is a reflection"),
        ("Tr: " + _pose_line(np.eye(3), (0, 0, np.nan)), r"calib.txt: Tr line contains NaN or Inf"),
    ],
)
def test_calibration_must_be_a_rigid_motion(tmp_path, tr_line, message):
    _named(tmp_path, ["000000.bin"], n_poses=1)
    (tmp_path / "calib.txt").write_text(tr_line + "\n")
    with pytest.raises(SequenceError, match=message):
        Sequence.open(tmp_path)


@pytest.mark.parametrize(
    ("times", "message"),
    [
        (
            "0.0\n0.1\n0.3\n0.2\n0.4\n",
            r"times.txt line 4: 0.2 s is not later than line 3 \(0.3 s\); times must increase",
        ),
        ("0.0\n0.1\n0.1\n0.2\n", r"times.txt line 3: 0.1 s is not later than line 2 \(0.1 s\)"),
        ("0.0\n0.1\nnan\n0.3\n", r"times.txt line 3: not a finite time \(nan\)"),
        ("0.0\n-inf\n", r"times.txt line 2: not a finite time \(-inf\)"),
        ("0.0 1\n0.1 2\n", r"times.txt: expected one number per line, got 2"),
    ],
)
def test_times_must_be_finite_and_strictly_increasing(tmp_path, times, message):
    _named(tmp_path, ["000000.bin", "000001.bin"], n_poses=5)
    (tmp_path / "times.txt").write_text(times)
    with pytest.raises(SequenceError, match=message):
        Sequence.open(tmp_path)


def test_gravity_lines_go_by_frame_number_and_are_unit_up_directions(tmp_path):
    _synthetic(tmp_path, [0, 1, 4], n_poses=5)
    assert Sequence.open(tmp_path).gravity is None
    (tmp_path / "gravity.txt").write_text("0 0 9.81\n0 1 1\n1 0 0\n0 0 1\n-3 0 4\n")
    expected = [[0, 0, 1], [0, 2**-0.5, 2**-0.5], [-0.6, 0, 0.8]]  # lines 1, 2 and 5: frames 0, 1 and 4
    np.testing.assert_allclose(Sequence.open(tmp_path).gravity, expected)


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        ("0 0 1\n0 0 0\n", r"gravity.txt line 2: not a finite, non-zero vector"),
        ("0 0 1\nnan 0 1\n", r"gravity.txt line 2: not a finite, non-zero vector"),
        ("0 0 1 0\n0 0 1 0\n", r"gravity.txt: expected 3 numbers per line \(gx gy gz\), got 4"),
        ("0 0 1\n", r"gravity.txt: 1 line but scan 000001.bin is frame 1"),
        ("up\n", r"gravity.txt: not 3 numbers per line"),
    ],
)
def test_a_bad_gravity_file_is_an_error_naming_its_line(tmp_path, lines, message):
    _named(tmp_path, ["000000.bin", "000001.bin"], n_poses=2)
    (tmp_path / "gravity.txt").write_text(lines)
    with pytest.raises(SequenceError, match=message):
        Sequence.open(tmp_path)


@pytest.mark.parametrize("poses_file", ["poses.txt", "poses_odom.txt"])
def test_nclt_keyframes_load_with_either_pose_file(poses_file):
    root = SHARED_DATA / "nclt_keyframes"
    if not (root / "velodyne" / "000000.bin").is_file():
        pytest.skip("real NCLT keyframes (../shared/data/nclt_keyframes) not available")
    seq = Sequence.open(root, poses_file=root / poses_file)
    np.testing.assert_array_equal(seq.frame_ids, np.arange(400))
    assert seq.poses.shape == (400, 4, 4) and np.all(np.diff(seq.times) > 0)


def test_bundled_kitti_sample_loads():
    from findernet.io import sample_sequence_path

    seq = Sequence.open(sample_sequence_path())
    assert len(seq) == 2 and seq.poses.shape == (2, 4, 4) and seq.times.shape == (2,)
