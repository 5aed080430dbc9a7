"""Bring-your-own odometry: KITTI / TUM trajectory files (read, matched to scans, interpolated), loops closed on
top of them from the CLI and frame by frame with ``LoopCloser``, outputs that GTSAM and evo read."""

import json
from pathlib import Path

import numpy as np
import pytest

from findernet.errors import SequenceError, SlamError
from findernet.eval.trajectory import write_kitti_trajectory, write_tum_trajectory
from findernet.geometry import interpolate_poses, pose_error, relative_pose, rpy_matrix, se3
from findernet.io.trajectory import read_trajectory
from findernet.slam import make_odometry, open_source
from test_slam import rectangle_drive, sequence_folder

NCLT = Path(__file__).resolve().parents[2] / "shared" / "data" / "nclt_keyframes"


def lio_drift(truth: np.ndarray, scale: float = 0.01, yaw_deg_per_m: float = 0.02) -> np.ndarray:
    """A LIO-like odometry of the ground truth: every increment ``scale`` too long and turned by a yaw bias."""
    poses = [truth[0]]
    for previous, pose in zip(truth, truth[1:], strict=False):
        step = relative_pose(previous, pose)
        yaw = np.radians(yaw_deg_per_m * np.linalg.norm(step[:3, 3]))
        poses.append(poses[-1] @ se3(step[:3, :3] @ rpy_matrix(0.0, 0.0, yaw), (1.0 + scale) * step[:3, 3]))
    return np.stack(poses)


# ---------------------------------------------------------------------- reading and matching trajectory files
def test_kitti_and_tum_files_are_told_apart_and_read_back(tmp_path):
    poses = rectangle_drive(0.2)
    times = 5.0 + 0.1 * np.arange(len(poses))
    write_kitti_trajectory(tmp_path / "k.txt", poses)
    write_tum_trajectory(tmp_path / "t.txt", poses, times)
    kitti, tum = read_trajectory(tmp_path / "k.txt"), read_trajectory(tmp_path / "t.txt")
    assert (kitti.format, kitti.times) == ("kitti", None)
    assert tum.format == "tum"
    np.testing.assert_allclose(tum.times, times)
    for trajectory in (kitti, tum):
        np.testing.assert_allclose(trajectory.poses, poses, atol=1e-6)


@pytest.mark.parametrize(
    "text, message",
    [
        ("1 2 3 4 5 6\n", "6 numbers per line"),
        ("0 0 0 0 0 0 0 2\n", "quaternion norm 2"),
        ("0 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", "line 2: t = 0.0 s is not later"),
        ("1 0 0 0 0 1 0 0 0 0 2 0\n", "line 1: rotation is not orthonormal"),
        ("0 0 0 0 nan 0 0 1\n", "line 1: contains NaN"),
    ],
)
def test_bad_trajectory_files_name_the_problem(tmp_path, text, message):
    (tmp_path / "bad.txt").write_text(text)
    with pytest.raises(SequenceError, match=message):
        read_trajectory(tmp_path / "bad.txt")


def test_tum_poses_are_interpolated_at_scan_times_and_never_extrapolated(tmp_path):
    a, b = np.eye(4), se3(rpy_matrix(0.0, 0.0, np.radians(40.0)), [2.0, 4.0, 0.0])
    write_tum_trajectory(tmp_path / "t.txt", np.stack([a, b]), np.array([1.0, 2.0]))
    trajectory = read_trajectory(tmp_path / "t.txt")
    middle = interpolate_poses(trajectory, np.array([1.0, 1.5, 2.0]))
    metres, degrees = pose_error(middle[1], se3(rpy_matrix(0.0, 0.0, np.radians(20.0)), [1.0, 2.0, 0.0]))
    assert metres < 1e-9 and degrees < 1e-6
    np.testing.assert_allclose(middle[[0, 2]], [a, b], atol=1e-12)
    with pytest.raises(SequenceError, match="1 scan.* outside it .first: scan 0 at t = 0.5"):
        interpolate_poses(trajectory, np.array([0.5, 1.5]))


def test_odometry_file_one_pose_per_scan_or_by_timestamp(tmp_path):
    truth = rectangle_drive(0.3)
    source = open_source(sequence=sequence_folder(tmp_path / "seq", truth, times=True))
    odometry = lio_drift(truth)
    write_kitti_trajectory(tmp_path / "k.txt", odometry)
    per_scan = make_odometry(tmp_path / "k.txt", source)
    assert per_scan.file["matching"] == "per-scan" and per_scan.file["format"] == "kitti"
    np.testing.assert_allclose(np.stack([per_scan.step(None, 0.0) for _ in truth]), odometry, atol=1e-7)
    with pytest.raises(SlamError, match="only 48 poses"):
        per_scan.step(None, 0.0)
    # A TUM file at half the scan rate, spanning every scan: interpolated at times.txt.
    kept = np.r_[0 : len(truth) : 2, len(truth) - 1]
    write_tum_trajectory(tmp_path / "t.txt", odometry[kept], source.times[kept])
    by_time = make_odometry(str(tmp_path / "t.txt"), source)
    assert by_time.file["matching"] == "by-timestamp" and by_time.file["poses_in_file"] == 25
    estimate = np.stack([by_time.step(None, 0.0) for _ in truth])
    np.testing.assert_allclose(estimate[kept], odometry[kept], atol=1e-6)
    assert max(pose_error(e, o)[0] for e, o in zip(estimate, odometry, strict=True)) < 0.05  # 1 m steps
    # Another count without stamps (KITTI), or stamps without scan times: a clear error.
    write_kitti_trajectory(tmp_path / "short.txt", odometry[:-1])
    with pytest.raises(SequenceError, match="47 poses for 48 scans .* or a TUM file"):
        make_odometry(tmp_path / "short.txt", source)
    no_times = open_source(sequence=sequence_folder(tmp_path / "no_times", truth, times=False))
    with pytest.raises(SequenceError, match="times.txt beside the scans"):
        make_odometry(tmp_path / "t.txt", no_times)


# ---------------------------------------------------------------------- the CLI and its outputs
def test_cli_slam_closes_loops_on_a_drifted_trajectory_file(tmp_path, capsys):
    """The issue's LIO-like drift (1 % scale, 0.02 deg/m yaw) from a TUM file, oracle loops: ATE halved, the
    corrected trajectory in the input's format and frame."""
    import gtsam

    from findernet.cli import main

    truth = rectangle_drive(1.3, step=2.0)
    seq = sequence_folder(tmp_path / "seq", truth, times=True)
    write_tum_trajectory(tmp_path / "lio.txt", lio_drift(truth), 100.0 + 0.1 * np.arange(len(truth)))
    out = tmp_path / "out"
    assert (
        main(
            [
                "slam",
                "--sequence",
                str(seq),
                "--out",
                str(out),
                "--odometry",
                str(tmp_path / "lio.txt"),
                "--loops",
                "ground-truth",
                "--quiet",
            ]
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["odometry_file"]["format"] == "tum"
    assert report["config"]["odometry_file"]["optimized"] == "optimized_tum.txt"
    assert report["loops_accepted"] > 0 and report["loops_false"] == 0
    assert report["ate_optimized_m"] < 0.5 * report["ate_odometry_m"]  # a scale error is only partly observable
    # Health checks run on the file's poses (the rectangle's corners turn too fast); no residual to check.
    assert {s["max_residual_m"] for s in report["odometry_health"]["suspect_segments"]} <= {None}
    corrected = read_trajectory(out / "optimized_tum.txt")
    np.testing.assert_allclose(corrected.times, 100.0 + 0.1 * np.arange(len(truth)))
    np.testing.assert_allclose(corrected.poses[0], truth[0], atol=1e-6)  # the input's frame
    assert "corrected trajectory in its format" in capsys.readouterr().out
    # The pose graph loads in GTSAM: one vertex per keyframe, odometry edges plus the accepted loops.
    graph, initial = gtsam.readG2o(str(out / "pose_graph.g2o"), True)
    assert initial.size() == report["keyframes"]
    assert graph.size() == report["keyframes"] - 1 + report["loops_accepted"]
    optimized = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    assert optimized.size() == initial.size()


def test_cli_odometry_must_be_a_kind_or_an_existing_file(tmp_path, capsys):
    from findernet.cli import main

    seq = sequence_folder(tmp_path / "seq", rectangle_drive(0.1), times=True)
    with pytest.raises(SystemExit):
        main(["slam", "--sequence", str(seq), "--odometry", str(tmp_path / "missing.txt")])
    assert "expected kiss, poses or an existing KITTI / TUM trajectory file" in capsys.readouterr().err
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    assert (
        main(
            [
                "slam",
                "--sequence",
                str(seq),
                "--odometry",
                str(tmp_path / "bad.txt"),
                "--out",
                str(tmp_path / "o"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "3 numbers per line" in capsys.readouterr().err


# ---------------------------------------------------------------------- frame by frame: LoopCloser
def test_loop_closer_over_kiss_icp_fed_frame_by_frame(tmp_path):
    """The docs/odometry.md example: KISS-ICP poses and scans fed one by one; loops close on the revisit."""
    import findernet
    from findernet.eval.trajectory import ate_rmse
    from findernet.io import Sequence
    from findernet.odometry import KissOdometry, KissOdometryConfig
    from findernet.sim import simulate_sequence

    sequence = Sequence.open(
        simulate_sequence(
            tmp_path / "town",
            world="town",
            sensor="hdl32",
            trajectory="loop",
            frames=110,
            seed=3,
            voxel=0.5,
            trajectory_options={"step": 2.5},
        )
    )
    odometry = KissOdometry(KissOdometryConfig(max_range=60.0, voxel_size=1.5, max_points_per_voxel=10))
    closer = findernet.LoopCloser(model="cpu")
    loops = []
    for k, stamp in enumerate(sequence.times):
        points = sequence.scan(k)
        loops += closer.add(points, odometry.step(points, stamp), stamp)
    truth = sequence.poses
    assert len(loops) >= 5 and min(loop.frame for loop in loops) >= 95  # the revisit of the first frames
    for loop in loops:
        relative = relative_pose(truth[loop.matched_frame], truth[loop.frame])
        metres, degrees = pose_error(loop.transform, relative)
        assert metres < 2.0 and degrees < 5.0 and np.linalg.norm(relative[:3, 3]) < 8.0  # views of one place
    assert {(loop.frame, loop.matched_frame) for loop in closer.loops()} <= {
        (lp.frame, lp.matched_frame) for lp in loops
    }
    optimized = closer.optimized_poses()
    assert optimized.shape == (len(sequence), 4, 4)
    assert ate_rmse(optimized, truth) < ate_rmse(np.stack(closer.pipeline.odometry_poses), truth)


@pytest.mark.skipif(not NCLT.is_dir(), reason="real NCLT keyframes (../shared) not present")
def test_nclt_trajectory_file_is_read_in_place():
    source = open_source(sequence=NCLT)
    odometry = make_odometry(NCLT / "poses_odom.txt", source)
    assert odometry.file["matching"] == "per-scan" and len(odometry.poses) == source.total
