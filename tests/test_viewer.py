"""3D recordings (--rerun): each writer's .rrd read back with the Rerun SDK's own reader."""

import sys
from collections import Counter

import numpy as np
import pytest

from findernet.closure import ClosureConfig, close_inputs, prepare_scan
from findernet.io import Sequence
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import write_poses
from findernet.viewer import MAX_SCAN_POINTS, log_closure, log_detection, log_slam
from test_closure import POSE_A, observe, sensor_pose, synthetic_world
from test_slam import oracle_pipeline, rectangle_drive, sequence_folder

pytest.importorskip("rerun")


def read_back(path) -> dict[str, int]:
    """Rows per entity path of a recording (the SDK's reader), after checking it is one findernet recording."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert [r.application_id for r in reader.recordings()] == ["findernet"]
    rows = Counter()
    for chunk in reader.stream().to_chunks():
        rows[chunk.entity_path] += chunk.num_rows
    return dict(rows)


def test_slam_recording_has_trajectories_loops_and_bounded_scans(tmp_path):
    from findernet.apps.slam import run_slam

    truth = rectangle_drive(1.3, step=2.0)
    scans = [
        (0.1 * k, np.random.default_rng(k).normal(size=(MAX_SCAN_POINTS + 500, 4)).astype(np.float32))
        for k in range(len(truth))
    ]
    result = run_slam(iter(scans), oracle_pipeline(truth), truth, len(truth), progress=False)
    rows = read_back(log_slam(result, tmp_path / "slam.rrd", iter(scans)))
    for entity in (
        "/world/ground_truth",
        "/world/odometry",
        "/world/optimized",
        "/world/keyframes",
        "/world/loops/accepted",
    ):
        assert rows[entity] == 1, entity
    assert rows["/world/sensor"] == len(truth)
    logged = sorted(e for e in rows if e.startswith("/world/scans/"))
    assert len(logged) == 8 and logged[0] == f"/world/scans/{result.keyframe_frames[0]:06d}"
    assert (tmp_path / "slam.rrd").stat().st_size < 8 * MAX_SCAN_POINTS * 12 + 200_000  # the scans are downsampled


@pytest.fixture(scope="module")
def world():
    return synthetic_world(0)


def test_detection_recording_colours_loops_by_ground_truth(tmp_path, world):
    poses = [sensor_pose(0, 0, 0, 3.0 * k, 0.0) for k in range(4)]
    (tmp_path / "seq" / "velodyne").mkdir(parents=True)
    for k, pose in enumerate(poses):
        write_kitti_bin(tmp_path / "seq" / "velodyne" / f"{k:06d}.bin", observe(world, pose, k))
    write_poses(tmp_path / "seq" / "poses.txt", np.stack(poses))
    rows = read_back(log_detection(Sequence.open(tmp_path / "seq"), [(3, 2), (3, 0)], tmp_path / "detect.rrd"))
    assert rows["/world/loops/correct"] == 1 and rows["/world/loops/incorrect"] == 1  # 3 m apart vs 9 m
    assert rows["/world/keyframes"] == 1 and rows["/dem/query_000003"] == 1 and rows["/dem/match_000002"] == 1


def test_closure_recording_has_both_clouds_and_dems(tmp_path, world):
    points_a, points_b = observe(world, POSE_A, 1), observe(world, sensor_pose(0, 0, 30, 2.0, 1.0), 2)
    config = ClosureConfig(icp=False)
    a, b = prepare_scan(points_a, config=config), prepare_scan(points_b, config=config)
    closure = close_inputs(a, b, config=config)
    rows = read_back(log_closure(points_a, points_b, closure, tmp_path / "close.rrd", a.heights, b.heights))
    for entity in ("/scan_a/query", "/scan_a/retrieved", "/closure", "/dem/a", "/dem/b"):
        assert rows[entity] == 1, entity


def test_cli_slam_writes_a_recording_and_without_the_sdk_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    from findernet.cli import main

    seq = sequence_folder(tmp_path / "seq", rectangle_drive(1.0, step=4.0))
    args = [
        "slam",
        "--sequence",
        str(seq),
        "--out",
        str(tmp_path / "out"),
        "--odometry",
        "poses",
        "--loops",
        "ground-truth",
        "--quiet",
        "--rerun",
        str(tmp_path / "slam.rrd"),
    ]
    assert main(args) == 0
    assert read_back(tmp_path / "slam.rrd")["/world/optimized"] == 1
    assert main(args[:-1] + [str(tmp_path)]) == 2 and "--rerun" in capsys.readouterr().err  # a folder
    monkeypatch.setitem(sys.modules, "rerun", None)
    assert main(args) == 2
    assert "pip install findernet[viewer]" in capsys.readouterr().err
