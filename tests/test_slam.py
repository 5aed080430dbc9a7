"""SLAM back-end: drift removal with loop factors, false-loop rejection, outputs, odometry front-ends, CLI."""

import csv
import json

import numpy as np
import pytest
import torch

from findernet.apps.slam import run_slam
from findernet.apps.slam_outputs import write_slam_outputs
from findernet.errors import ConfigError
from findernet.eval.trajectory import align_trajectory, ate_rmse, umeyama_alignment, write_g2o
from findernet.geometry import pose_error, relative_pose, rpy_matrix, se3, se3_inverse, transform_points
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import write_poses
from findernet.models import FinderNet, ModelConfig
from findernet.odometry import DriftedOdometry, KissOdometry, KissOdometryConfig
from findernet.slam import (
    Closure,
    FinderNetLoops,
    GraphKeyframe,
    GroundTruthCloser,
    GroundTruthProposer,
    SlamConfig,
    SlamPipeline,
    make_odometry,
    open_source,
)
from scenes import synthetic_scene


def rectangle_drive(laps: float = 1.3, step: float = 1.0, width: float = 50.0, height: float = 30.0) -> np.ndarray:
    """Sensor poses driving a width x height rectangle counter-clockwise, ``laps`` times (revisits the start)."""
    perimeter = 2 * (width + height)
    poses = []
    for travelled in np.arange(0.0, laps * perimeter, step):
        d = travelled % perimeter
        if d < width:
            xy, yaw = (d, 0.0), 0.0
        elif d < width + height:
            xy, yaw = (width, d - width), np.pi / 2
        elif d < 2 * width + height:
            xy, yaw = (width - (d - width - height), height), np.pi
        else:
            xy, yaw = (0.0, height - (d - 2 * width - height)), -np.pi / 2
        poses.append(se3(rpy_matrix(0.0, 0.0, yaw), [xy[0], xy[1], 1.7]))
    return np.stack(poses)


def empty_scans(n: int):
    """Drifted-ground-truth odometry and oracle loops never look at the points."""
    return ((0.1 * k, np.zeros((16, 4), np.float32)) for k in range(n))


def oracle_pipeline(truth: np.ndarray, drift: float = 0.01, config: SlamConfig = SlamConfig()) -> SlamPipeline:
    return SlamPipeline(
        DriftedOdometry(truth, drift, seed=3), GroundTruthProposer(truth), GroundTruthCloser(truth), config
    )


@pytest.fixture(scope="module")
def drive():
    return rectangle_drive()


@pytest.fixture(scope="module")
def oracle_run(drive):
    pipeline = oracle_pipeline(drive)
    return run_slam(empty_scans(len(drive)), pipeline, drive, len(drive), progress=False)


# ---------------------------------------------------------------------- trajectory metrics
def test_umeyama_recovers_a_rigid_motion_and_ate_is_zero_after_it(drive):
    motion = se3(rpy_matrix(0.1, -0.05, 1.2), [5.0, -3.0, 2.0])
    moved = motion @ drive
    rotation, translation, scale = umeyama_alignment(moved[:, :3, 3], drive[:, :3, 3])
    np.testing.assert_allclose(rotation, motion[:3, :3].T, atol=1e-9)
    assert scale == 1.0
    assert ate_rmse(moved, drive) < 1e-9
    np.testing.assert_allclose(align_trajectory(moved, drive), drive, atol=1e-9)
    np.testing.assert_allclose(translation, -motion[:3, :3].T @ motion[:3, 3], atol=1e-9)


def test_ate_of_noisy_positions_is_the_noise_rms(drive):
    noise = np.random.default_rng(0).normal(0.0, 0.1, (len(drive), 3))
    noisy = drive[:, :3, 3] + noise
    rms = np.sqrt(np.mean(np.sum(noise**2, axis=1)))
    assert 0.95 * rms < ate_rmse(noisy, drive) <= rms  # alignment absorbs only noise's tiny mean / rotation


# ---------------------------------------------------------------------- the back-end
def test_loop_factors_remove_drift(oracle_run):
    ate_odometry, ate_optimized = oracle_run.ate()
    accepted = [r for r in oracle_run.loops if r.status == "accepted"]
    assert ate_odometry > 0.1
    assert ate_optimized < 0.3 * ate_odometry
    assert len(accepted) > 10
    assert all(oracle_run.loop_correct)
    assert len(oracle_run.backend_ms) == len(oracle_run.keyframe_frames)


def test_keyframes_every_few_metres_and_candidates_exclude_recent(oracle_run, drive):
    frames = oracle_run.keyframe_frames
    gaps = np.linalg.norm(np.diff(drive[frames, :3, 3], axis=0), axis=1)
    assert np.all(gaps > 0.9) and np.all(gaps < 3.1) and 2.0 <= gaps.mean() <= 3.0  # corners: the yaw rule
    pipeline = oracle_run.pipeline
    for record in pipeline.loops:
        a, b = pipeline.keyframes[record.a], pipeline.keyframes[record.b]
        assert b.path_length - a.path_length >= pipeline.config.loop_exclusion_m
    first_query = min(r.b for r in pipeline.loops)
    assert pipeline.keyframes[first_query].path_length > 150  # only the revisit finds candidates


@pytest.mark.parametrize("gate", [SlamConfig().gate_chi2, 1e12], ids=["gate", "kernel-only"])
def test_planted_false_loop_is_rejected(drive, gate):
    pipeline = oracle_pipeline(drive, config=SlamConfig(gate_chi2=gate))
    result = run_slam(empty_scans(len(drive)), pipeline, drive, len(drive), progress=False)
    before = ate_rmse(pipeline.trajectory(), drive)
    frames = result.keyframe_frames
    a, b = int(np.searchsorted(frames, 30)), int(np.searchsorted(frames, 60))  # 20 m apart, said to be 1 m
    record = pipeline.add_loop(a, b, se3(translation=[1.0, 0.0, 0.0]), fitness=0.9)
    assert record.status == ("rejected_gate" if gate < 1e6 else "rejected_residual")
    assert record not in pipeline.accepted_loops()
    assert ate_rmse(pipeline.trajectory(), drive) == pytest.approx(before, abs=0.02)


def test_false_loop_without_any_protection_corrupts_the_map(drive):
    """The control of the test above: with the gate, kernel and residual check off the false loop wins."""
    config = SlamConfig(gate_chi2=1e12, inlier_chi2=1e12, kernel="none")
    pipeline = oracle_pipeline(drive, config=config)
    result = run_slam(empty_scans(len(drive)), pipeline, drive, len(drive), progress=False)
    before = ate_rmse(pipeline.trajectory(), drive)
    frames = result.keyframe_frames
    a, b = int(np.searchsorted(frames, 30)), int(np.searchsorted(frames, 60))
    assert pipeline.add_loop(a, b, se3(translation=[1.0, 0.0, 0.0]), fitness=0.9).status == "accepted"
    assert ate_rmse(pipeline.trajectory(), drive) > before + 1.0


class _FailingCloser:
    """A closer whose verification always fails (as when two different places are 'registered')."""

    def __call__(self, a, b, guess):
        return Closure(np.eye(4), 0.05, "icp", accepted=False)


def test_closures_that_fail_verification_add_no_factor(drive):
    pipeline = SlamPipeline(DriftedOdometry(drive, 0.01, seed=3), GroundTruthProposer(drive), _FailingCloser())
    result = run_slam(empty_scans(len(drive)), pipeline, drive, len(drive), progress=False)
    assert result.loops and all(r.status == "rejected_closure" for r in result.loops)
    np.testing.assert_allclose(result.optimized, result.odometry, atol=1e-6)


def test_proposer_threshold_filters_candidates(drive):
    config = SlamConfig(distance_threshold=-1.0)  # no distance is negative
    pipeline = oracle_pipeline(drive, config=config)
    result = run_slam(empty_scans(len(drive)), pipeline, drive, len(drive), progress=False)
    assert result.loops == []


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="kernel"):
        SlamConfig(kernel="huber2")
    with pytest.raises(ConfigError, match="unknown keys"):
        SlamConfig.from_dict({"keyframe_distanse": 2.0})
    with pytest.raises(ConfigError, match="loop_radius_max"):
        SlamConfig(loop_radius_max=10.0)
    with pytest.raises(ConfigError, match="descriptor_candidates"):
        SlamConfig(descriptor_candidates=-1)
    with pytest.raises(ConfigError, match="both"):
        SlamPipeline(DriftedOdometry(rectangle_drive(0.1)), proposer=GroundTruthProposer(np.eye(4)[None]))


# ---------------------------------------------------------------------- loops beyond the drift
BEYOND = dict(width=200.0, height=120.0, laps=1.15)  # 640 m around, then 96 m of revisit
NO_GROWTH = SlamConfig(loop_radius_growth=0.0, loop_rotation_growth_deg=0.0, descriptor_candidates=0)


@pytest.fixture(scope="module")
def long_drive():
    return rectangle_drive(**BEYOND)


def test_loop_beyond_the_drift_is_closed_by_the_grown_region(long_drive):
    """5 % drift puts the revisit tens of metres off: the seed's fixed 15 m region closes nothing, the grown
    one closes it, correctly, and records the radius it searched."""
    fixed = run_slam(
        empty_scans(len(long_drive)), oracle_pipeline(long_drive, 0.05, NO_GROWTH), long_drive, progress=False
    )
    assert not fixed.pipeline.accepted_loops()
    grown = run_slam(empty_scans(len(long_drive)), oracle_pipeline(long_drive, 0.05), long_drive, progress=False)
    accepted = [i for i, r in enumerate(grown.loops) if r.status == "accepted"]
    ate_odometry, ate_optimized = grown.ate()
    assert ate_odometry > 10.0 and ate_optimized < 0.3 * ate_odometry
    assert len(accepted) > 10 and all(grown.loop_correct[i] for i in accepted)
    first = grown.loops[accepted[0]]
    assert first.search_radius > 50.0 and first.source in ("radius", "descriptor", "fallback")
    assert max(r.search_radius for r in grown.loops) <= SlamConfig().loop_radius_max
    later = [grown.loops[i].search_radius for i in accepted[1:]]
    assert min(later) < 20.0  # each accepted loop resets the drift since the last one


def test_empty_region_falls_back_to_the_descriptor_search(long_drive):
    config = SlamConfig(loop_radius=1.0, loop_radius_growth=0.001, loop_radius_max=2.0, distance_threshold=-1.0)
    pipeline = oracle_pipeline(long_drive, 0.05, config)
    run_slam(empty_scans(len(long_drive)), pipeline, long_drive, progress=False)
    query = pipeline.keyframes[-1]
    search = pipeline.candidates(query)
    assert search.radius == pytest.approx(1.0 + 0.001 * query.path_length) and search.radius < 2.0
    assert search.sources == ["fallback"] * config.descriptor_candidates
    truth = long_drive[[k.frame for k in search.keyframes], :3, 3] - long_drive[query.frame, :3, 3]
    assert np.linalg.norm(truth, axis=1)[0] < 2.0  # the oracle's descriptor: the true place first


def test_grown_gate_still_rejects_a_loop_beyond_the_drift(long_drive):
    """The drift allowance is bounded: a loop claiming the opposite heading at the revisit is rejected."""
    pipeline = oracle_pipeline(long_drive, 0.05, SlamConfig(distance_threshold=-1.0))
    run_slam(empty_scans(len(long_drive)), pipeline, long_drive, progress=False)
    query = pipeline.keyframes[-1]
    place = min(
        pipeline.keyframes[:-30],
        key=lambda k: np.linalg.norm(long_drive[k.frame, :3, 3] - long_drive[query.frame, :3, 3]),
    )
    truth = relative_pose(long_drive[place.frame], long_drive[query.frame])
    assert pipeline.add_loop(place.id, query.id, truth @ se3(rpy_matrix(0, 0, np.pi))).status == "rejected_gate"
    assert pipeline.add_loop(place.id, query.id, truth).status == "accepted"


# ---------------------------------------------------------------------- odometry front-ends
def test_drifted_odometry_drifts_by_the_requested_amount(drive):
    def run(drift, seed=1):
        odometry = DriftedOdometry(drive, drift, seed=seed)
        return np.stack([odometry.step(None, k) for k in range(101)])

    np.testing.assert_allclose(run(0.0), drive[:101], atol=1e-12)
    drifted = run(0.01)
    np.testing.assert_allclose(drifted[0], drive[0])
    error = np.linalg.norm(drifted[100, :3, 3] - drive[100, :3, 3])
    assert 0.2 < error < 3.0  # about 1 m after 100 m at 1%
    assert np.linalg.norm(run(0.03)[100, :3, 3] - drive[100, :3, 3]) > 2 * error
    np.testing.assert_array_equal(run(0.01), drifted)  # seeded
    with pytest.raises(ConfigError, match="drift"):
        DriftedOdometry(drive, -0.1)


def structured_world(seed: int = 0) -> np.ndarray:
    """Ground, walls and pillars sampled as points (metres, world frame)."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(-40, 70, 40000), rng.uniform(-40, 40, 40000), rng.normal(0, 0.01, 40000)])
    parts = [ground]
    for (x0, y0), (x1, y1) in [
        ((-30, -12), (60, -12)),
        ((-30, 14), (60, 14)),
        ((-30, -12), (-30, 14)),
        ((10, 14), (10, 30)),
        ((25, -30), (25, -12)),
        ((60, -12), (60, 14)),
    ]:
        t = rng.uniform(0, 1, 4000)
        parts.append(np.column_stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0), rng.uniform(0, 4, 4000)]))
    for cx, cy in rng.uniform([-25, -10], [55, 12], size=(25, 2)):
        angle = rng.uniform(0, 2 * np.pi, 300)
        parts.append(np.column_stack([cx + 0.4 * np.cos(angle), cy + 0.4 * np.sin(angle), rng.uniform(0, 3, 300)]))
    return np.concatenate(parts)


def scan_at(world: np.ndarray, pose: np.ndarray, rng, n: int = 6000) -> np.ndarray:
    """A scan: world points within 35 m of the sensor, in the sensor frame, randomly thinned, with noise."""
    near = world[np.linalg.norm(world[:, :2] - pose[:2, 3], axis=1) < 35.0]
    near = near[rng.choice(len(near), size=min(n, len(near)), replace=False)]
    local = (near - pose[:3, 3]) @ pose[:3, :3] + rng.normal(0, 0.01, near.shape)
    return np.column_stack([local, rng.uniform(0, 1, len(local))]).astype(np.float32)


def straight_drive(n: int = 25) -> np.ndarray:
    yaws = np.linspace(0.0, 0.4, n)
    xy = np.cumsum(np.column_stack([np.cos(yaws), np.sin(yaws)]), axis=0) - [1.0, 0.0]
    return np.stack([se3(rpy_matrix(0, 0, yaw), [x, y, 1.7]) for (x, y), yaw in zip(xy, yaws, strict=True)])


def test_kiss_icp_odometry_follows_the_ground_truth():
    truth = straight_drive()
    world, rng = structured_world(), np.random.default_rng(1)
    odometry = KissOdometry(KissOdometryConfig(max_range=40.0, voxel_size=0.4))
    estimate = np.stack([odometry.step(scan_at(world, pose, rng), 0.1 * k) for k, pose in enumerate(truth)])
    np.testing.assert_allclose(estimate[0], np.eye(4))
    relative_truth = np.stack([relative_pose(truth[0], p) for p in truth])
    assert ate_rmse(estimate, relative_truth) < 0.15
    assert np.linalg.norm(estimate[-1, :3, 3] - relative_truth[-1, :3, 3]) < 0.5


def test_kiss_config_validates():
    with pytest.raises(ConfigError, match="min_range"):
        KissOdometryConfig(min_range=50.0, max_range=10.0)


# ---------------------------------------------------------------------- outputs and CLI
def _read_numbers(path):
    return np.loadtxt(path, ndmin=2)


def test_outputs_are_in_the_field_formats(oracle_run, tmp_path):
    report = write_slam_outputs(oracle_run, tmp_path, "rectangle", {"note": "test"})
    n = len(oracle_run.odometry)
    assert _read_numbers(tmp_path / "optimized_kitti.txt").shape == (n, 12)
    assert _read_numbers(tmp_path / "odometry_kitti.txt").shape == (n, 12)
    tum = _read_numbers(tmp_path / "optimized_tum.txt")
    assert tum.shape == (n, 8)
    np.testing.assert_allclose(np.linalg.norm(tum[:, 4:], axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(tum[:, 1:4], oracle_run.optimized[:, :3, 3], atol=1e-6)
    g2o = (tmp_path / "pose_graph.g2o").read_text().splitlines()
    keyframes = len(oracle_run.keyframe_frames)
    assert sum(line.startswith("VERTEX_SE3:QUAT") for line in g2o) == keyframes
    edges = [line.split() for line in g2o if line.startswith("EDGE_SE3:QUAT")]
    assert len(edges) == keyframes - 1 + report["loops_accepted"]
    assert all(len(e) == 3 + 7 + 21 for e in edges)
    with open(tmp_path / "loops.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == len(oracle_run.loops)
    assert {r["status"] for r in rows} == {"accepted"}
    saved = json.loads((tmp_path / "report.json").read_text())
    for key in (
        "sequence",
        "config",
        "findernet_version",
        "ate_odometry_m",
        "ate_optimized_m",
        "loops_accepted",
        "loops_correct",
        "keyframes",
        "backend_ms",
    ):
        assert key in saved
    assert saved["loops_correct"] == saved["loops_accepted"] > 0
    assert saved["ate_optimized_m"] < saved["ate_odometry_m"]
    assert len(saved["backend_ms"]["per_keyframe"]) == keyframes
    assert (tmp_path / "trajectory.png").stat().st_size > 10_000


def test_g2o_writer_round_trips_through_gtsam(tmp_path):
    import gtsam

    poses = rectangle_drive(0.1)
    edges = [(i, i + 1, relative_pose(poses[i], poses[i + 1]), np.eye(6)) for i in range(len(poses) - 1)]
    write_g2o(tmp_path / "g.g2o", poses, edges)
    graph, initial = gtsam.readG2o(str(tmp_path / "g.g2o"), True)
    assert graph.size() == len(edges) and initial.size() == len(poses)
    np.testing.assert_allclose(initial.atPose3(3).matrix(), poses[3], atol=1e-6)


def sequence_folder(root, truth: np.ndarray, times: bool = False):
    """A KITTI-layout folder of empty scans with ground truth (and, with ``times``, times.txt 0.1 s apart)."""
    (root / "velodyne").mkdir(parents=True)
    for k in range(len(truth)):
        write_kitti_bin(root / "velodyne" / f"{k:06d}.bin", np.zeros((8, 4), np.float32))
    write_poses(root / "poses.txt", truth)
    if times:
        np.savetxt(root / "times.txt", 100.0 + 0.1 * np.arange(len(truth)))
    return root


def test_cli_slam_on_a_sequence_folder(tmp_path, capsys):
    from findernet.cli import main

    truth = rectangle_drive(1.3, step=2.0)
    seq = sequence_folder(tmp_path / "seq", truth)
    out = tmp_path / "out"
    code = main(
        [
            "slam",
            "--sequence",
            str(seq),
            "--out",
            str(out),
            "--odometry",
            "poses",
            "--drift",
            "1%",
            "--loops",
            "ground-truth",
            "--quiet",
        ]
    )
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["drift"] == pytest.approx(0.01)
    assert report["loops_accepted"] > 0 and report["loops_correct"] == report["loops_accepted"]
    assert report["ate_optimized_m"] < report["ate_odometry_m"]
    assert report["config"]["levelling"] == "ground plane"
    assert "ATE odometry" in capsys.readouterr().out
    np.savetxt(seq / "gravity.txt", np.tile([0.0, 0.0, 1.0], (len(truth), 1)))
    argv = ["slam", "--sequence", str(seq), "--odometry", "poses", "--loops", "ground-truth", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "imu")]) == 0
    assert json.loads((tmp_path / "imu" / "report.json").read_text())["config"]["levelling"].endswith("(gravity.txt)")


def test_cli_slam_errors_are_clear(tmp_path, capsys):
    from findernet.cli import main

    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    write_kitti_bin(seq / "velodyne" / "000000.bin", np.zeros((8, 4), np.float32))
    assert main(["slam", "--sequence", str(seq), "--odometry", "poses", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "needs ground-truth poses" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["slam", "--sequence", str(seq), "--drift", "lots"])


# ---------------------------------------------------------------------- FinderNet as loop source
def test_findernet_loops_close_a_known_motion_and_skip_scans_without_ground():
    torch.manual_seed(0)  # an untrained model: the distance is arbitrary, the closure is geometric
    loops = FinderNetLoops(FinderNet(ModelConfig.cpu()), dyt_yaw=False)
    truth = se3(rpy_matrix(0.0, 0.0, np.radians(10.0)), [1.5, -0.8, 0.0])
    scene = synthetic_scene(0)
    no_ground = np.random.default_rng(0).normal(0, 10, (5000, 4)).astype(np.float32)
    keyframes = [
        GraphKeyframe(i, i, 0.0, points, np.eye(4), 0.0)
        for i, points in enumerate([scene, transform_points(se3_inverse(truth), scene), no_ground])
    ]
    for keyframe in keyframes:
        loops.add(keyframe)
    distances = loops.distances(keyframes[1], [keyframes[0], keyframes[2]])
    assert np.isfinite(distances[0]) and distances[1] == np.inf
    assert list(loops.not_levelled) == [2] and loops.not_levelled[2].startswith("NoGroundPlaneError: ")
    closure = loops(keyframes[0], keyframes[1], np.eye(4))
    metres, degrees = pose_error(closure.transform, truth)
    assert closure.accepted and closure.stage == "icp"
    assert metres < 0.05 and degrees < 0.5


def test_keyframes_are_levelled_by_the_imu_gravity_the_driver_hands_them(drive):
    torch.manual_seed(0)
    loops = FinderNetLoops(FinderNet(ModelConfig.cpu()), dyt_yaw=False)
    scene = synthetic_scene(0)
    up, sideways = np.array([0.0, 0.0, 9.81]), np.array([0.0, 9.81, 0.0])
    keyframes = [GraphKeyframe(i, i, 0.0, scene, np.eye(4), 0.0, g) for i, g in enumerate([up, up, sideways])]
    for keyframe in keyframes:
        loops.add(keyframe)
    distances = loops.distances(keyframes[0], keyframes[1:])
    assert np.isfinite(distances[0]) and distances[1] == np.inf  # the IMU says the ground is a wall: refused
    gravity = np.random.default_rng(1).normal(size=(len(drive), 3))
    pipeline = oracle_pipeline(drive)
    run_slam(empty_scans(len(drive)), pipeline, drive, len(drive), progress=False, gravity=gravity)
    assert len(pipeline.keyframes) > 10
    for keyframe in pipeline.keyframes:  # each keyframe carries its own scan's up direction
        np.testing.assert_array_equal(keyframe.gravity, gravity[keyframe.frame])


@pytest.mark.slow
def test_simulated_town_loop_with_drift_is_closed_without_false_loops(tmp_path):
    """End to end on the simulator: 1% drift, FinderNet front-end and closure, >= 70% lower ATE, no false loop.

    The model is untrained (fixed seed) and its threshold open, so every candidate near the estimate is
    closed and only the geometric verification and the back-end's gate keep the map clean.
    """
    from findernet.sim import simulate_sequence

    seq = simulate_sequence(tmp_path / "town", world="town", sensor="hdl64", trajectory="loop", frames=500, seed=1)
    source = open_source(sequence=seq)
    torch.manual_seed(0)
    loops = FinderNetLoops(FinderNet(ModelConfig.cpu()), threshold=float("inf"), dyt_yaw=False)
    pipeline = SlamPipeline(make_odometry("poses", source, drift=0.01), loops, loops)
    result = run_slam(source.scans(), pipeline, source.ground_truth, source.total, progress=False)
    ate_odometry, ate_optimized = result.ate()
    accepted = [i for i, r in enumerate(result.loops) if r.status == "accepted"]
    assert len(accepted) > 20
    assert all(result.loop_correct[i] for i in accepted)
    assert ate_optimized < 0.3 * ate_odometry
