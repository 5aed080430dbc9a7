"""The LiDAR simulator: determinism, geometry, trajectories with revisits, KITTI paths, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from findernet.errors import ConfigError
from findernet.geometry import revisit_pairs
from findernet.io import Sequence
from findernet.sim import (
    Raycaster,
    Terrain,
    WorldConfig,
    build_world,
    car_loop,
    car_on_path,
    drone_flight,
    get_sensor,
    read_kitti_path,
    simulate_sequence,
)
from findernet.sim.worlds import StreetGrid

TINY = {"blocks": 2, "block_size": (30.0, 30.0), "margin": 15.0, "terrain_cell": 2.0}


def _heading_differences(poses: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    return np.degrees(np.abs((yaw[pairs[:, 0]] - yaw[pairs[:, 1]] + np.pi) % (2 * np.pi) - np.pi))


def test_same_seed_gives_byte_identical_sequences_whatever_the_workers(tmp_path):
    a = simulate_sequence(tmp_path / "a", frames=3, seed=5, workers=1, world_options=TINY)
    b = simulate_sequence(tmp_path / "b", frames=3, seed=5, workers=2, world_options=TINY)
    c = simulate_sequence(tmp_path / "c", frames=3, seed=6, workers=1, world_options=TINY)
    for k in range(3):
        name = f"velodyne/{k:06d}.bin"
        assert (a / name).read_bytes() == (b / name).read_bytes()
        assert (a / name).read_bytes() != (c / name).read_bytes()
    assert (a / "poses.txt").read_text() == (b / "poses.txt").read_text()


def test_sequence_folder_follows_the_kitti_layout(tmp_path):
    out = simulate_sequence(tmp_path / "seq", frames=4, seed=2, workers=1, world_options=TINY)
    seq = Sequence.open(out)
    assert len(seq) == 4 and np.allclose(seq.tr, np.eye(4))
    assert seq.poses.shape == (4, 4, 4) and np.allclose(np.diff(seq.times), 0.1)
    scan = seq.scan(0)
    assert scan.dtype == np.float32 and scan.shape[1] == 4 and len(scan) > 10000
    assert 0.0 <= scan[:, 3].min() and scan[:, 3].max() <= 0.99
    # a sensor 1.73 m above the ground sees the ground about 1.73 m below it
    assert np.median(scan[np.linalg.norm(scan[:, :2], axis=1) < 8, 2]) == pytest.approx(-1.73, abs=0.25)
    info = json.loads((out / "world.json").read_text())
    assert info["seed"] == 2 and info["world"]["config"]["blocks"] == 2
    assert info["sensor"]["name"] == "hdl64" and info["sensor"]["beams"] == 64
    assert info["trajectory"]["kind"] == "loop" and info["frames"] == 4


def test_a_single_box_returns_points_at_the_analytic_distance():
    box = trimesh.creation.box(extents=(2.0, 6.0, 6.0))
    box.apply_translation((10.0, 0.0, 0.0))  # front face at x = 9
    caster = Raycaster(box.vertices, box.faces, np.full(len(box.faces), 3, np.int8))
    sensor = get_sensor("hdl64", range_noise=0.0, dropout=0.0, beam_bias=0.0, power_range=1e6, ego_box=None)
    points = caster.scan(sensor, np.eye(4), np.random.default_rng(0))
    assert len(points) > 100
    np.testing.assert_allclose(points[:, 0], 9.0, atol=1e-3)
    assert np.abs(points[:, 1]).max() <= 3.0 + 1e-3 and np.abs(points[:, 2]).max() <= 3.0 + 1e-3
    # the ray straight ahead (azimuth 0, elevation ~0) hits the face centre
    assert np.min(np.linalg.norm(points[:, 1:3], axis=1)) < 0.05


def test_range_noise_and_dropout_follow_the_sensor_model():
    box = trimesh.creation.box(extents=(2.0, 30.0, 30.0))
    box.apply_translation((21.0, 0.0, 0.0))
    caster = Raycaster(box.vertices, box.faces, np.full(len(box.faces), 3, np.int8))
    clean = get_sensor("hdl64", range_noise=0.0, dropout=0.0, beam_bias=0.0, power_range=1e6, ego_box=None)
    noisy = clean.with_options(range_noise=0.05, dropout=0.3)
    a = caster.scan(clean, np.eye(4), np.random.default_rng(0))
    b = caster.scan(noisy, np.eye(4), np.random.default_rng(0))
    assert len(b) == pytest.approx(0.7 * len(a), rel=0.05)
    measured = np.linalg.norm(b[:, :3], axis=1)
    true = 20.0 * measured / b[:, 0]  # the direction is exact: only the range is noisy
    assert np.std(measured - true) == pytest.approx(0.05, rel=0.1)
    assert abs(np.mean(measured - true)) < 0.005


def test_far_dark_surfaces_return_sparsely():
    sensor = get_sensor("hdl64")
    caster_near, caster_far = [
        Raycaster(
            *(lambda m: (m.vertices, m.faces, np.full(len(m.faces), 0, np.int8)))(
                trimesh.creation.box(extents=(1.0, 200.0, 200.0)).apply_translation((d, 0.0, 0.0))
            )
        )
        for d in (15.0, 100.0)
    ]
    near = caster_near.scan(sensor, np.eye(4), np.random.default_rng(0))
    far = caster_far.scan(sensor, np.eye(4), np.random.default_rng(0))
    assert len(far) < 0.5 * len(near)


def test_ego_vehicle_hides_the_ground_right_in_front_and_behind():
    sensor = get_sensor("hdl64")
    d = sensor.directions[~sensor.ego_blocked]
    low = np.degrees(np.arcsin(d[:, 2])) < -22.0
    azimuth = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    assert not np.any(low & (np.abs(azimuth) < 10.0))
    assert np.any(low & (np.abs(azimuth - 90.0) < 10.0))


def test_loop_trajectory_revisits_in_same_and_opposite_direction_and_at_right_angles():
    grid = StreetGrid(np.array([-90.0, -20.0, 50.0, 120.0]), np.array([-80.0, -15.0, 60.0, 130.0]))
    traj = car_loop(grid, Terrain.random(np.random.default_rng(0)), 900, np.random.default_rng(3))
    pairs = revisit_pairs(traj.positions, 4.0, exclusion=50)
    assert len(pairs) > 100
    turn = _heading_differences(traj.poses, pairs)
    assert np.sum(turn < 20) > 20, "same-direction revisits"
    assert np.sum(turn > 160) > 20, "opposite-direction revisits"
    assert np.sum((turn > 70) & (turn < 110)) > 0, "90-degree crossings"
    lateral = np.linalg.norm(traj.positions[pairs[:, 0]] - traj.positions[pairs[:, 1]], axis=1)
    assert lateral.max() > 2.5  # other-lane revisits as well as same-lane ones
    steps = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)
    assert np.allclose(steps, 0.9, atol=0.05)


def test_car_stands_on_the_terrain_with_its_slope():
    terrain = Terrain((0.05, 0.0), np.zeros((0, 2)), np.zeros(0), np.zeros(0))  # 5 % uphill along x
    xy = np.stack([np.linspace(0, 50, 20), np.zeros(20)], axis=1)
    traj = car_on_path(xy, np.zeros(20), terrain, sensor_height=1.73)
    pitch = np.degrees(np.arcsin(-traj.poses[:, 2, 0]))
    np.testing.assert_allclose(pitch, -np.degrees(np.arctan(0.05)), atol=1e-6)  # nose up = negative pitch
    np.testing.assert_allclose(traj.positions[:, 2] - 0.05 * xy[:, 0], 1.73 / np.cos(np.arctan(0.05)) * 1.0, atol=0.01)


def test_kitti_00_path_keeps_the_pose_files_revisits(kitti_head):
    xy, yaw = read_kitti_path(kitti_head / "poses" / "00.txt", stride=2)
    traj = car_on_path(xy, yaw, Terrain.random(np.random.default_rng(1)))
    rows = np.loadtxt(kitti_head / "poses" / "00.txt")[::2]
    truth = revisit_pairs(rows.reshape(-1, 3, 4)[:, :, 3], 4.0, exclusion=50)
    simulated = revisit_pairs(traj.positions, 4.0, exclusion=50)
    assert len(truth) > 1000
    kept = {tuple(p) for p in simulated.tolist()}
    assert np.mean([tuple(p) in kept for p in truth.tolist()]) > 0.99
    # KITTI's first frames face +x (forward) in the z-up frame and move forward
    assert abs(yaw[0]) < np.radians(5) and xy[20, 0] > xy[0, 0] + 5


def test_world_along_a_kitti_path_keeps_the_road_clear(kitti_head, tmp_path):
    out = simulate_sequence(
        tmp_path / "k",
        trajectory="kitti:00",
        frames=3,
        stride=10,
        seed=0,
        workers=1,
        kitti_poses=kitti_head / "poses",
        world_options={"margin": 25.0, "terrain_cell": 2.0},
    )
    seq = Sequence.open(out)
    assert len(seq) == 3
    scan = seq.scan(1)
    ahead = (scan[:, 0] > 2) & (scan[:, 0] < 12) & (np.abs(scan[:, 1]) < 1.0)
    assert np.all(scan[ahead, 2] < -1.2), "nothing stands on the driven road"


def test_drone_flight_is_six_dof_within_its_limits():
    grid = StreetGrid(np.array([-60.0, 0.0, 60.0]), np.array([-60.0, 0.0, 60.0]))
    terrain = Terrain.flat()
    traj = drone_flight(grid, terrain, 600, np.random.default_rng(0), altitude=(2.0, 30.0), max_tilt_deg=60.0)
    height = traj.positions[:, 2]
    assert 2.0 - 1e-6 <= height.min() and height.max() <= 30.0 + 1e-6 and np.ptp(height) > 5.0
    tilt = np.degrees(np.arccos(np.clip(traj.poses[:, 2, 2], -1, 1)))
    assert 15.0 < tilt.max() <= 85.0


@pytest.mark.parametrize(
    "platform, height, tilt, sensor", [("legged", 0.5, 15.0, "vlp16"), ("handheld", 1.4, 30.0, "os0-128")]
)
def test_walkers_carry_their_sensor_at_their_height_tilted_by_their_gait(tmp_path, platform, height, tilt, sensor):
    from findernet.sim.trajectories import walk

    grid = StreetGrid(np.array([-60.0, 0.0, 60.0]), np.array([-60.0, 0.0, 60.0]))
    traj = walk(grid, Terrain.flat(), 400, np.random.default_rng(0), platform)
    assert traj.params["kind"] == platform and traj.params["sensor_height"] == height
    assert np.abs(traj.positions[:, 2] - height).max() < 0.15 and np.ptp(traj.positions[:, 2]) > 0.02
    angles = np.degrees(np.arccos(np.clip(traj.poses[:, 2, 2], -1, 1)))
    assert tilt / 3 < np.percentile(angles, 95) and angles.max() <= tilt * np.sqrt(2)  # the gait tilts, within limits
    steps = np.linalg.norm(np.diff(traj.positions[:, :2], axis=0), axis=1)
    assert np.median(steps) == pytest.approx(1.0, abs=0.05)
    assert len(revisit_pairs(traj.positions, 4.0, 50)) > 0  # the route comes back
    with pytest.raises(ConfigError, match="sensor_height must be 0.2-5 m"):
        walk(grid, Terrain.flat(), 4, np.random.default_rng(0), platform, sensor_height=9.0)
    with pytest.raises(ConfigError, match="unknown walking platform 'boat'"):
        walk(grid, Terrain.flat(), 4, np.random.default_rng(0), "boat")
    out = simulate_sequence(tmp_path / platform, trajectory=platform, frames=2, workers=1, world_options={"blocks": 2})
    info = json.loads((out / "world.json").read_text())
    assert info["sensor"]["name"] == sensor and info["parameters"]["trajectory"] == platform
    assert len(Sequence.open(out)) == 2


def test_scene_change_moves_parked_cars_between_epochs():
    world = build_world(WorldConfig(seed=3, scene_change=0.5, **TINY))
    assert world.epochs == 2
    cars0, cars1 = world.cars
    assert len(cars0[1]) > 0 and not (len(cars0[0]) == len(cars1[0]) and np.allclose(cars0[0], cars1[0]))
    np.testing.assert_array_equal(world.mesh(0)[0][: len(world.static[0])], world.static[0])


def test_multi_robot_writes_one_folder_per_robot(tmp_path):
    out = simulate_sequence(
        tmp_path / "m", trajectory="multi", frames=2, seed=1, workers=1, robots=2, world_options=TINY
    )
    info = json.loads((out / "world.json").read_text())
    assert [r["folder"] for r in info["robots"]] == ["robot_a", "robot_b"]
    a, b = Sequence.open(out / "robot_a"), Sequence.open(out / "robot_b")
    assert len(a) == len(b) == 2 and not np.allclose(a.poses, b.poses)


def test_hard_preset_uses_sparse_lidar_and_changing_look_alike_world(tmp_path):
    out = simulate_sequence(tmp_path / "h", frames=2, seed=1, workers=1, preset="hard", world_options=TINY)
    info = json.loads((out / "world.json").read_text())
    assert info["sensor"]["name"] == "vlp16"
    assert info["world"]["config"]["repeat_types"] > 0 and info["world"]["config"]["scene_change"] > 0
    assert info["scene_change_frame"] == 1  # the second half of the drive sees the changed parked cars


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"world": "moon"}, "unknown world 'moon'"),
        ({"sensor": "hdl16"}, "unknown sensor 'hdl16'"),
        ({"terrain": "alpine"}, "unknown terrain 'alpine'"),
        ({"voxel": -1.0}, "voxel must be >= 0"),
        ({"trajectory_options": {"opening": "spiral"}}, "unknown route opening 'spiral'"),
        ({"trajectory": "spiral"}, "unknown trajectory 'spiral'"),
        ({"frames": 0}, "frames must be a positive integer"),
        ({"preset": "extreme"}, "unknown preset 'extreme'"),
        ({"world_options": {"blocks": 0}}, "blocks must be >= 1"),
        ({"world_options": {"colour": 1}}, "unknown keys ['colour']"),
        ({"trajectory": "kitti:/no/such/poses.txt"}, "does not exist"),
        ({"trajectory_options": {"speed": 2}}, "unknown trajectory options ['speed']"),
        ({"trajectory_options": {"step": 0}, "world_options": TINY}, "step must be positive"),
        ({"trajectory_options": {"sensor_height": 0.1}, "world_options": TINY}, "sensor_height must be 0.2-5 m"),
        ({"trajectory": "multi", "robots": 4}, "multi needs 2 or 3 robots"),
        ({"trajectory": "multi", "robots": 2, "platforms": ("drone", "boat")}, "one platform per robot"),
        ({"trajectory": "multi", "robots": 2, "platforms": ("drone",)}, "one platform per robot"),
        ({"imu_noise_deg": -0.5}, "imu_noise_deg must be in [0, 10]"),
    ],
)
def test_bad_parameters_raise_clear_config_errors(tmp_path, kwargs, message):
    with pytest.raises(ConfigError) as info:
        simulate_sequence(tmp_path / "x", **{"frames": 2, "workers": 1, **kwargs})
    assert message in str(info.value)


def test_car_sensor_height_sets_the_mount_above_the_ground():
    from findernet.sim.plan import plan_trajectories

    low, high = (
        plan_trajectories(world="town", frames=20, seed=2, world_options=TINY, trajectory_options={"sensor_height": h})[
            0
        ]
        for h in (0.8, 2.2)
    )
    np.testing.assert_allclose(high.poses[:, 2, 3] - low.poses[:, 2, 3], 1.4 * high.poses[:, 2, 2], atol=1e-9)
    assert low.params["sensor_height"] == 0.8


def test_unwritable_output_is_a_config_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ConfigError, match="not writable"):
        simulate_sequence(blocker / "seq", frames=2, workers=1, world_options=TINY)


def test_cli_simulate_reports_bad_parameters(tmp_path, capsys):
    from findernet.cli import main

    assert main(["simulate", "--world", "moon", "--frames", "2", "--out", str(tmp_path / "s")]) == 2
    assert "unknown world 'moon'" in capsys.readouterr().err


def test_motion_distortion_shifts_early_columns_by_the_motion_during_the_sweep():
    box = trimesh.creation.box(extents=(2.0, 8.0, 8.0))
    box.apply_translation((10.0, 0.0, 0.0))  # front face at x = 9
    caster = Raycaster(box.vertices, box.faces, np.full(len(box.faces), 3, np.int8))
    sensor = get_sensor(
        "hdl64", range_noise=0.0, dropout=0.0, beam_bias=0.0, power_range=1e6, ego_box=None, motion_distortion=True
    )
    previous = np.eye(4)
    previous[0, 3] = -1.0  # 1 m behind: the sensor drove 1 m forward during the sweep
    points = caster.scan(sensor, np.eye(4), np.random.default_rng(0), previous)
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0])) % 360
    early, late = points[azimuth < 10], points[azimuth > 350]
    assert np.median(early[:, 0]) > 9.9  # fired from ~1 m behind, reported as if from the end pose
    np.testing.assert_allclose(late[:, 0], 9.0, atol=0.05)
    undistorted = caster.scan(sensor.with_options(motion_distortion=False), np.eye(4), np.random.default_rng(0))
    np.testing.assert_allclose(undistorted[:, 0], 9.0, atol=1e-3)


def test_cli_simulate_writes_a_sequence(tmp_path, capsys):
    from findernet.cli import main

    out = tmp_path / "seq"
    assert (
        main(
            [
                "simulate",
                "--world",
                "town",
                "--trajectory",
                "drone",
                "--sensor",
                "os0-128",
                "--frames",
                "2",
                "--seed",
                "4",
                "--workers",
                "1",
                "--blocks",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    info = json.loads((out / "world.json").read_text())
    assert info["trajectory"]["kind"] == "drone" and info["sensor"]["name"] == "os0-128"
    assert len(Sequence.open(out)) == 2


def test_second_robot_shares_part_of_the_first_robots_streets():
    from scipy.spatial import cKDTree

    grid = StreetGrid(np.array([-90.0, -20.0, 50.0, 120.0]), np.array([-80.0, -15.0, 60.0, 130.0]))
    terrain = Terrain.flat()
    rng = np.random.default_rng(0)
    first = car_loop(grid, terrain, 600, rng)
    middle = [tuple(n) for n in first.params["route"][3:7]]
    second = car_loop(grid, terrain, 600, rng, prefix=middle[::-1])
    assert [tuple(n) for n in second.params["route"][:4]] == middle[::-1]
    near = cKDTree(first.positions).query(second.positions)[0] < 4.0
    assert 0.2 < near.mean() < 1.0 and near[:100].all()


def test_two_drones_share_streets_and_fly_each_place_at_its_height(tmp_path):
    from scipy.spatial import cKDTree

    out = simulate_sequence(
        tmp_path / "dd",
        trajectory="multi",
        frames=300,
        seed=4,
        workers=1,
        robots=2,
        platforms=("drone", "drone"),
        trajectory_options={"altitude": (4.0, 12.0)},
        world_options={"blocks": 2},
        sensor="vlp16",
    )
    info = json.loads((out / "world.json").read_text())
    assert [r["trajectory"] for r in info["robots"]] == ["drone", "drone"]
    a, b = Sequence.open(out / "robot_a").positions, Sequence.open(out / "robot_b").positions
    gaps, nearest = cKDTree(a[:, :2]).query(b[:, :2])
    shared = gaps < 3.0
    assert shared.mean() > 0.1  # robot_b opens with part of robot_a's route
    assert np.abs(a[nearest[shared], 2] - b[shared, 2]).mean() < 2.5  # same place, about the same height
    assert 3.0 < b[:, 2].min() and b[:, 2].max() < 15.0


def test_drones_default_to_the_wide_field_of_view_sensor(tmp_path):
    drone = simulate_sequence(tmp_path / "d", trajectory="drone", frames=2, workers=1, world_options={"blocks": 2})
    car = simulate_sequence(tmp_path / "c", frames=1, workers=1, world_options=TINY)
    assert json.loads((drone / "world.json").read_text())["sensor"]["name"] == "os0-128"
    assert json.loads((car / "world.json").read_text())["sensor"]["name"] == "hdl64"


def test_an_imu_gives_each_scan_its_up_direction_within_the_noise_asked(tmp_path):
    flight = dict(trajectory="drone", frames=40, workers=1, world_options={"blocks": 2})
    noisy = Sequence.open(simulate_sequence(tmp_path / "imu", imu_noise_deg=1.0, **flight))
    exact = Sequence.open(simulate_sequence(tmp_path / "exact", imu_noise_deg=0.0, **flight))
    assert Sequence.open(simulate_sequence(tmp_path / "none", **{**flight, "frames": 2})).gravity is None
    true_up = noisy.poses[:, :3, :3].transpose(0, 2, 1) @ np.array([0.0, 0.0, 1.0])  # R^T e_z, sensor frame
    np.testing.assert_allclose(exact.gravity, true_up, atol=1e-8)
    assert np.degrees(np.arccos(true_up[:, 2])).max() > 20  # the drone tilts: up is far from the sensor's z
    error = np.degrees(np.arccos(np.clip((noisy.gravity * true_up).sum(axis=1), -1, 1)))
    assert 0.8 < error.mean() < 1.8 and error.max() < 5  # two N(0, 1 deg) tilts: mean 1.25 deg (Rayleigh)
    assert json.loads((noisy.root / "world.json").read_text())["parameters"]["imu_noise_deg"] == 1.0


def test_a_drone_sees_the_ground_below_it_and_its_body_hides_the_sky_above():
    from findernet.sim.sensors import PLATFORM_BOXES, on_platform

    sensor = get_sensor("os0-128")
    drone, car = on_platform(sensor, "drone"), on_platform(sensor, "car")
    elevation = np.degrees(np.arcsin(sensor.directions[:, 2]))
    assert not drone.ego_blocked[elevation < -10].any() and drone.ego_blocked[elevation > 15].all()
    assert car.ego_blocked[elevation < -40].any() and not car.ego_blocked[elevation > 0].any()
    assert drone.ego_box == PLATFORM_BOXES["drone"]
    with pytest.raises(ConfigError, match="unknown platform 'boat'"):
        on_platform(sensor, "boat")


def _enclosing_sphere(radius: float = 25.0):
    """A closed sphere round the origin: every ray of any sensor hits it."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return Raycaster(sphere.vertices, sphere.faces, np.full(len(sphere.faces), 3, np.int8))


@pytest.mark.parametrize(
    ("name", "beams", "columns", "top", "bottom", "max_range"),
    [
        ("hdl32", 32, 2250, 10.67, -30.67, 100.0),
        ("os1-64", 64, 1024, 22.5, -22.5, 120.0),
    ],
)
def test_new_spinning_sensors_follow_their_datasheets(name, beams, columns, top, bottom, max_range):
    sensor = get_sensor(name, range_noise=0.0, dropout=0.0, beam_bias=0.0, power_range=1e6, ego_box=None)
    assert (sensor.beams, sensor.columns, sensor.max_range) == (beams, columns, max_range)
    gaps = -np.diff(sorted(sensor.elevations_deg, reverse=True))
    assert np.allclose(gaps, (top - bottom) / (beams - 1))
    if name == "hdl32":
        assert np.allclose(gaps, 1.333, atol=0.001) and sensor.azimuth_step_deg == 0.16
    points = _enclosing_sphere().scan(sensor, np.eye(4), np.random.default_rng(0))
    elevation = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points[:, :3], axis=1)))
    assert len(points) == beams * columns  # every ray hits the sphere
    assert elevation.max() == pytest.approx(top, abs=0.01) and elevation.min() == pytest.approx(bottom, abs=0.01)
    assert get_sensor(name.split("-")[0]).name == name  # os1 -> os1-64


def test_livox_fires_a_different_seeded_rosette_each_frame_inside_its_forward_cone():
    sensor = get_sensor("livox")
    half = sensor.fov_deg / 2
    assert sensor.pattern == "rosette" and half == pytest.approx(35.2) and sensor.rays_per_frame == 24000
    d0, d1 = sensor.ray_directions(0), sensor.ray_directions(1)
    assert d0.shape == (24000, 3) and np.allclose(np.linalg.norm(d0, axis=1), 1.0, atol=1e-5)
    assert np.degrees(np.arccos(np.clip(np.concatenate([d0, d1])[:, 0], -1, 1))).max() <= half + 1e-3
    for later in (1, 300, 3000):
        assert np.abs(sensor.ray_directions(later) - d0).max() > 0.01, "non-repetitive: other directions each frame"
    np.testing.assert_array_equal(d1, sensor.ray_directions(1))  # deterministic
    # the rosette covers the cone: most 5 x 5 deg cells inside it are hit within 5 frames
    dirs = np.concatenate([sensor.ray_directions(k) for k in range(5)])
    u, v = np.degrees(np.arctan2(dirs[:, 1], dirs[:, 0])), np.degrees(np.arcsin(dirs[:, 2]))
    cells = {(int(a // 5), int(b // 5)) for a, b in zip(u, v, strict=True)}
    inside = {(i, j) for i in range(-7, 7) for j in range(-7, 7) if np.hypot(i * 5 + 2.5, j * 5 + 2.5) < half - 5}
    assert len(inside & cells) > 0.9 * len(inside)
    rays = sensor.rays(3)
    assert 0.0 <= rays.fraction.min() and rays.fraction.max() < 1.0 and len(rays.directions) < 24000  # bonnet
    clean = sensor.with_options(range_noise=0.0, dropout=0.0, beam_bias=0.0, power_range=1e6, ego_box=None)
    points = _enclosing_sphere().scan(clean, np.eye(4), np.random.default_rng(0), frame=7)
    off_axis = np.degrees(np.arccos(points[:, 0] / np.linalg.norm(points[:, :3], axis=1)))
    assert len(points) == 24000 and off_axis.max() <= half + 1e-3
    noisy = _enclosing_sphere().scan(get_sensor("livox"), np.eye(4), np.random.default_rng(0), frame=7)
    assert 15000 < len(noisy) <= 24000 and np.all(noisy[:, 0] > 0)


def test_rosette_sensors_reject_a_cone_they_cannot_fill():
    with pytest.raises(ConfigError, match="fov_deg"):
        get_sensor("livox", fov_deg=200.0)
    with pytest.raises(ConfigError, match="unknown pattern"):
        get_sensor("hdl64", pattern="flash")


def test_voxel_downsampling_keeps_one_point_per_voxel():
    from findernet.sim import voxel_downsample

    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-10, 10, (50000, 3)), np.round(rng.uniform(0, 0.99, 50000), 2)])
    points = points.astype(np.float32)
    for keep in ("centroid", "first"):
        out = voxel_downsample(points, 2.0, keep=keep)
        cells = np.floor(out[:, :3] / 2.0).astype(int)
        assert out.dtype == np.float32 and out.shape[1] == 4
        assert len(out) <= 10**3 and len(np.unique(cells, axis=0)) == len(out)  # one point per voxel
        assert len(out) == len(np.unique(np.floor(points[:, :3] / 2.0).astype(int), axis=0))
    first = voxel_downsample(points, 2.0, keep="first")
    np.testing.assert_array_equal(first[0], points[0])  # scan order: the first point's voxel comes first
    assert len(voxel_downsample(points, 5.0)) <= 4**3 < len(voxel_downsample(points, 1.0))
    with pytest.raises(ConfigError, match="voxel size must be positive"):
        voxel_downsample(points, 0.0)


def test_simulated_keyframes_are_voxel_downsampled(tmp_path):
    raw = simulate_sequence(tmp_path / "raw", frames=1, seed=2, workers=1, world_options=TINY)
    sparse = simulate_sequence(tmp_path / "kf", frames=1, seed=2, workers=1, world_options=TINY, voxel=1.0)
    n_raw, n_sparse = len(Sequence.open(raw).scan(0)), len(Sequence.open(sparse).scan(0))
    assert n_raw > 50000 and 1500 < n_sparse < 6000
    info = json.loads((sparse / "world.json").read_text())
    assert info["voxel"] == 1.0 and info["parameters"]["voxel"] == 1.0


def test_hilly_terrain_is_steeper_than_the_default_rolling_ground():
    from findernet.sim import TERRAINS
    from findernet.sim.worlds import world_layout

    x, y = np.meshgrid(np.linspace(-100, 100, 101), np.linspace(-100, 100, 101))
    grades = {}
    for name in ("rolling", "hilly"):
        terrain, _ = world_layout(WorldConfig(seed=106, **TERRAINS[name]))
        grades[name] = np.percentile(np.hypot(*terrain.gradient(x, y)), 95)
    assert grades["rolling"] < 0.04 and 0.05 < grades["hilly"] < 0.2


def test_vegetation_change_cuts_and_regrows_plants_but_leaves_the_world_otherwise_alone():
    plain = build_world(WorldConfig(seed=3, **TINY))
    changed = build_world(WorldConfig(seed=3, vegetation_change=0.5, **TINY))
    assert plain.epochs == 1 and changed.epochs == 2 and not plain.plants
    before, after = changed.mesh(0), changed.mesh(1)
    assert len(before[1]) == len(plain.mesh(0)[1])  # the same world, its plants only kept apart
    np.testing.assert_allclose(np.sort(before[0], axis=0), np.sort(plain.mesh(0)[0], axis=0))
    assert len(after[1]) < len(before[1])  # some plants cut down


def test_reverse_opening_gives_lane_change_revisits():
    grid = StreetGrid(np.array([-90.0, -40.0, 10.0]), np.array([-80.0, -35.0, 10.0]))
    traj = car_loop(grid, Terrain.flat(), 300, np.random.default_rng(3), lane=(1.5, 1.9), opening="reverse")
    pairs = revisit_pairs(traj.positions, 4.0, exclusion=50)
    assert len(np.unique(pairs[:, 0])) > 20
    turn = _heading_differences(traj.poses, pairs)
    assert np.all(turn > 90) and np.mean(turn > 150) > 0.9  # opposite direction (corners: turning the other way)
    gaps = np.linalg.norm(traj.positions[pairs[:, 0]] - traj.positions[pairs[:, 1]], axis=1)
    nearest = [gaps[pairs[:, 0] == q].min() for q in np.unique(pairs[:, 0])]
    assert np.median(nearest) > 2.9  # the other lane, 3-3.8 m to the side
