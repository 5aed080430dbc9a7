"""Odometry health in SLAM: divergence flagged on keyframe-spaced input, not on a normal drive; GTSAM
failures recovered or stopped with a typed error and partial outputs; invalid poses rejected."""

import json

import numpy as np
import pytest

from findernet.apps.slam import run_slam
from findernet.errors import ConfigError, SlamError
from findernet.odometry import DriftedOdometry, KissOdometry, OdometryHealthConfig
from findernet.slam import GroundTruthCloser, GroundTruthProposer, OdometryHealth, SlamPipeline, open_source
from test_slam import empty_scans, oracle_pipeline, rectangle_drive, sequence_folder


def test_health_config_validates():
    for bad in ({"max_speed_mps": 0.0}, {"max_residual_m": float("nan")}, {"merge_gap": 0}):
        with pytest.raises(ConfigError, match="OdometryHealthConfig"):
            OdometryHealthConfig(**bad)


def test_health_segments_merge_steps_and_ignore_a_lone_residual():
    health = OdometryHealth(OdometryHealthConfig())
    still, jump = np.eye(4), np.eye(4)
    jump[0, 3] = 50.0  # 50 m in 0.1 s: 500 m/s
    health.check(5, still, still, 0.1, 3.0)  # one large residual: a view change, not a segment
    health.check(20, still, jump, 0.1, None)
    health.check(21, still, still, 0.1, 2.0)
    health.check(23, still, still, 0.1, 2.5)
    health.check(40, still, still, 0.0, 0.1)  # no time difference: no speed check, small residual
    segments = health.segments()
    assert [(s["first_frame"], s["last_frame"], s["reasons"], s["n_steps"]) for s in segments] == [
        (20, 23, ["residual", "speed"], 3)
    ]
    assert segments[0]["max_step_m"] == pytest.approx(50.0) and segments[0]["max_speed_mps"] == pytest.approx(500.0)
    assert segments[0]["max_residual_m"] == 2.5
    report = health.report()
    assert report["status"] == "degraded" and report["n_suspect_steps"] == 3


@pytest.fixture(scope="module")
def sparse_town(tmp_path_factory):
    """A simulated town drive, HDL-32 voxelised at 0.5 m (keyframe-like clouds), 0.9 m and 0.1 s per scan."""
    from findernet.sim import simulate_sequence

    return open_source(
        sequence=simulate_sequence(
            tmp_path_factory.mktemp("town") / "seq",
            world="town",
            sensor="hdl32",
            trajectory="loop",
            frames=100,
            seed=2,
            voxel=0.5,
        )
    )


def _kiss_run(source, frames):
    scans = list(source.scans())
    pipeline = SlamPipeline(KissOdometry())
    return run_slam((scans[k] for k in frames), pipeline, source.ground_truth[frames], progress=False)


def test_kiss_on_a_normal_drive_is_healthy(sparse_town):
    result = _kiss_run(sparse_town, list(range(60)))
    assert result.ate()[0] < 0.3
    assert result.pipeline.health.report()["status"] == "ok"


def test_kiss_divergence_on_keyframe_spaced_scans_is_flagged(sparse_town, tmp_path):
    """Every 4th scan (3.6 m, 0.4 s apart): KISS-ICP's constant-velocity guess fails and it slides."""
    from findernet.apps.slam import write_slam_outputs

    result = _kiss_run(sparse_town, list(range(0, 100, 4)))
    assert result.ate()[0] > 2.0  # it really diverged
    report = write_slam_outputs(result, tmp_path, "sparse town / 4", {})
    health = json.loads((tmp_path / "report.json").read_text())["odometry_health"]
    assert health == json.loads(json.dumps(report["odometry_health"]))
    assert health["status"] == "degraded" and health["n_suspect_steps"] >= 2
    assert all(s["max_residual_m"] > 1.5 and "residual" in s["reasons"] for s in health["suspect_segments"])


class _FailingISAM:
    """Wraps an iSAM2: its next ``fail`` update calls raise as GTSAM's IndeterminateLinearSystem does."""

    def __init__(self, isam, fail: int = 1):
        self.isam, self.fail = isam, fail

    def update(self, *args):
        if self.fail:
            self.fail -= 1
            raise RuntimeError("Indeterminant linear system detected while working near variable x")
        return self.isam.update(*args)

    def __getattr__(self, name):
        return getattr(self.isam, name)


def test_a_failed_isam2_update_is_recovered_by_rebuilding_the_graph():
    drive = rectangle_drive()
    pipeline = oracle_pipeline(drive)
    scans = list(empty_scans(len(drive)))
    for timestamp, points in scans[:40]:
        pipeline.step(points, timestamp)
    pipeline._isam = _FailingISAM(pipeline._isam)  # the next keyframe's update fails
    for timestamp, points in scans[40:]:
        pipeline.step(points, timestamp)
    assert len(pipeline.keyframe_poses()) == len(pipeline.keyframes)
    loops = pipeline.accepted_loops()
    assert len(loops) > 10
    a, b = loops[0], pipeline.add_loop(loops[0].a, loops[0].b, loops[0].transform, optimize=False)
    assert b.status == "accepted" and b.factor_index > a.factor_index
    pipeline._isam = _FailingISAM(pipeline._isam)  # a loop's update fails: that loop is dropped, nothing else
    record = pipeline.add_loop(a.a, a.b, a.transform)
    assert record.status == "rejected_solver" and len(pipeline.accepted_loops()) == len(loops) + 1
    from findernet.eval.trajectory import ate_rmse

    assert ate_rmse(pipeline.trajectory(), drive) < 0.3


class _BrokenOdometry(DriftedOdometry):
    """Drifted ground truth whose scan 30 has a NaN pose."""

    def step(self, points, timestamp):
        pose = super().step(points, timestamp)
        return pose * np.nan if self._index == 31 else pose


def test_an_invalid_odometry_pose_stops_slam_with_partial_outputs(tmp_path, monkeypatch):
    import findernet.apps.slam as slam_app

    drive = rectangle_drive(0.5)
    with pytest.raises(SlamError, match="orthonormal"):
        DriftedOdometry(np.concatenate([drive[:3], np.zeros((1, 4, 4))]))
    pipeline = SlamPipeline(_BrokenOdometry(drive), GroundTruthProposer(drive), GroundTruthCloser(drive))
    with pytest.raises(SlamError, match="frame 30"):
        run_slam(empty_scans(len(drive)), pipeline, drive, progress=False)

    seq = sequence_folder(tmp_path / "seq", drive)
    monkeypatch.setattr(slam_app, "make_odometry", lambda *args: _BrokenOdometry(drive))
    with pytest.raises(SlamError, match="outputs of the first 30 scans"):
        slam_app.run(
            source=open_source(sequence=seq), out=tmp_path / "out", odometry="poses", loops="none", progress=False
        )
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["frames"] == 30 and "frame 30" in report["stopped"]
    assert np.loadtxt(tmp_path / "out" / "optimized_kitti.txt").shape == (30, 12)


def test_unreadable_and_empty_scans_are_posed_by_odometry_alone(sparse_town):
    from findernet.errors import ScanReadError

    scans = list(sparse_town.scans())[:60]
    scans[30] = (scans[30][0], ScanReadError("000030.bin", "truncated"))
    scans[31] = (scans[31][0], np.zeros((0, 4), np.float32))
    result = run_slam(
        iter(scans), SlamPipeline(KissOdometry()), sparse_town.ground_truth[:60], progress=False, skip_invalid=True
    )
    assert [(s["frame"], s["error"]) for s in result.skipped] == [(30, "ScanReadError"), (31, "InvalidScanError")]
    assert len(result.odometry) == 60 and 30 not in result.keyframe_frames and 31 not in result.keyframe_frames
    assert result.ate()[0] < 0.3  # the constant-velocity prediction bridges the gap
    with pytest.raises(ScanReadError, match="truncated"):
        run_slam(iter(scans), SlamPipeline(KissOdometry()), sparse_town.ground_truth[:60], progress=False)


def test_slam_command_skips_a_corrupt_scan_or_stops_with_outputs(sparse_town, tmp_path, capsys):
    import shutil
    from pathlib import Path

    from findernet.cli import main

    sequence = tmp_path / "seq"
    shutil.copytree(Path(sparse_town.name), sequence)
    (sequence / "velodyne" / "000020.bin").write_bytes(b"\x00" * 17)
    common = ["slam", "--sequence", str(sequence), "--loops", "none", "--max-frames", "40", "--quiet"]
    assert main([*common, "--out", str(tmp_path / "skip")]) == 0
    report = json.loads((tmp_path / "skip" / "report.json").read_text())
    assert report["skipped"]["count"] == 1 and report["skipped"]["scans"][0]["frame"] == 20
    assert report["frames"] == 40 and "scan 20 skipped" in capsys.readouterr().err
    assert main([*common, "--no-skip-invalid", "--out", str(tmp_path / "stop")]) == 2
    report = json.loads((tmp_path / "stop" / "report.json").read_text())
    assert report["frames"] == 20 and "000020.bin" in report["stopped"]
    assert "SLAM stopped" in capsys.readouterr().err
