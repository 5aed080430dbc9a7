import numpy as np
import pytest

from findernet.canonical import canonicalize
from findernet.config import CanonicalConfig
from findernet.errors import AmbiguousGroundError, ConfigError, InvalidScanError, NoGroundPlaneError
from findernet.geometry import matrix_rpy, rotation_angle_deg, rpy_matrix, se3, transform_points
from scenes import synthetic_scene


def _tilt_error_deg(estimated_rotation, truth_rotation):
    """Roll/pitch disagreement of two levelling rotations, ignoring yaw."""
    delta = estimated_rotation @ truth_rotation.T
    roll, pitch, _ = matrix_rpy(delta)
    return max(abs(np.degrees(roll)), abs(np.degrees(pitch)))


@pytest.mark.parametrize("roll,pitch,yaw", [(0, 0, 0), (20, -10, 45), (-35, 30, 180), (55, 5, -90)])
def test_synthetic_tilt_is_recovered(roll, pitch, yaw):
    scene = synthetic_scene()
    tilt = rpy_matrix(*np.radians([roll, pitch, yaw]))
    tilted = transform_points(se3(tilt.T), scene)  # the sensor is rotated by `tilt`
    canonical = canonicalize(tilted)
    # levelling must undo the sensor's roll and pitch: rotation . tilt^T is a pure yaw
    residual = canonical.rotation @ tilt.T
    assert abs(residual[2, 2] - 1.0) < 1e-4
    assert canonical.sensor_height == pytest.approx(1.7, abs=0.03)
    ground = canonical.points[:20000, 2]
    assert np.median(np.abs(ground)) < 0.03


def test_kitti_frame_rotated_by_known_rotation(kitti_scan):
    reference = canonicalize(kitti_scan)
    rotation = rpy_matrix(*np.radians([30.0, -25.0, 120.0]))
    rotated = transform_points(se3(rotation), kitti_scan)
    canonical = canonicalize(rotated)
    assert _tilt_error_deg(canonical.rotation @ rotation, reference.rotation) < 0.5
    assert canonical.sensor_height == pytest.approx(reference.sensor_height, abs=0.05)
    assert 1.5 < reference.sensor_height < 2.0  # KITTI's Velodyne is ~1.73 m above the road
    assert rotation_angle_deg(reference.rotation) < 3.0


def test_coarse_and_fine_estimates_are_both_reported(kitti_scan):
    canonical = canonicalize(kitti_scan)
    assert canonical.coarse.inliers > 0 and canonical.inliers > 0
    assert np.isfinite([canonical.coarse.roll_deg, canonical.coarse.pitch_deg]).all()


def test_same_seed_same_result(kitti_scan):
    a, b = canonicalize(kitti_scan), canonicalize(kitti_scan)
    np.testing.assert_array_equal(a.plane, b.plane)


def test_empty_and_tiny_clouds_are_rejected():
    with pytest.raises(InvalidScanError, match="0 finite points"):
        canonicalize(np.zeros((0, 4), np.float32))
    with pytest.raises(InvalidScanError, match="at least 100"):
        canonicalize(synthetic_scene()[:50])
    with pytest.raises(InvalidScanError, match="shape"):
        canonicalize(np.zeros((10,), np.float32))


def test_non_finite_rows_are_dropped_and_counted():
    scene = synthetic_scene()
    scene[:7, 0] = np.nan
    scene[7:10, 2] = np.inf
    canonical = canonicalize(scene)
    assert canonical.dropped == 10
    assert len(canonical.points) == len(scene) - 10
    assert np.isfinite(canonical.points).all()


def test_a_lone_wall_has_no_ground():
    rng = np.random.default_rng(1)
    wall = np.column_stack([np.full(5000, 6.0), rng.uniform(-10, 10, 5000), rng.uniform(-1.5, 3, 5000)])
    with pytest.raises(NoGroundPlaneError):
        canonicalize(wall.astype(np.float32))


def test_ground_above_the_sensor_is_not_ground():
    rng = np.random.default_rng(2)
    ceiling = np.column_stack([rng.uniform(-10, 10, (5000, 2)), np.full(5000, 2.5)])
    with pytest.raises(NoGroundPlaneError):
        canonicalize(ceiling.astype(np.float32), CanonicalConfig(min_height=0.2))


def test_a_dense_roof_beside_the_sensor_is_not_the_ground():
    """A parked van's roof 0.35 m below the sensor, right beside it, holds more returns than the ground."""
    rng = np.random.default_rng(3)
    roof = np.column_stack([rng.uniform(-3, 3, 30000), rng.uniform(1.2, 3.2, 30000), np.full(30000, -0.35)])
    roof = np.column_stack([roof, np.zeros(30000)]).astype(np.float32)
    canonical = canonicalize(np.concatenate([synthetic_scene(), roof]))
    assert canonical.sensor_height == pytest.approx(1.7, abs=0.05)


def test_drone_over_a_roof_levels_on_the_ground_not_the_roof():
    """A sensor 20 m up, tilted 40 deg, right above a wide roof: most returns are roof, the ground
    (sparser, all around and below it) is still the plane the scene stands on."""
    rng = np.random.default_rng(3)
    roof = np.column_stack([rng.uniform(-15, 15, (12000, 2)), np.full(12000, -8.0)])
    ring = rng.uniform(-45, 45, (20000, 2))
    ring = ring[np.abs(ring).max(axis=1) > 16][:5000]
    ground = np.column_stack([ring, np.full(len(ring), -20.0)])
    walls = np.column_stack([rng.uniform(-15, 15, 3000), np.full(3000, 15.0), rng.uniform(-20, -8, 3000)])
    scene = np.concatenate([roof, ground, walls]) + rng.normal(0, 0.02, (12000 + len(ring) + 3000, 3))
    tilt = rpy_matrix(*np.radians([25.0, -30.0, 60.0]))
    tilted = transform_points(se3(tilt.T), np.column_stack([scene, np.zeros(len(scene))]).astype(np.float32))
    canonical = canonicalize(tilted)
    assert canonical.sensor_height == pytest.approx(20.0, abs=0.2)
    assert abs(canonical.rotation @ tilt.T)[2, 2] == pytest.approx(1.0, abs=1e-3)


def _street_with_a_facade(seed: int = 5) -> np.ndarray:
    """A sparse keyframe-like street (uniform ground samples, the sensor 1 m up) beside a tall facade 12 m
    away that holds more returns than the ground, and a lower building across the street."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(-30, 30, (1500, 2)), np.full(1500, -1.0)])
    facade = np.column_stack([np.full(2500, 12.0), rng.uniform(-25, 25, 2500), rng.uniform(-1.0, 14.0, 2500)])
    across = np.column_stack([np.full(400, -12.0), rng.uniform(-25, 25, 400), rng.uniform(-1.0, 5.0, 400)])
    scene = np.concatenate([ground, facade, across]) + rng.normal(0, 0.02, (4400, 3))
    return np.column_stack([scene, np.zeros(len(scene))]).astype(np.float32)


@pytest.mark.parametrize("roll,pitch", [(0, 0), (-60, -20), (-40, 0), (-20, -60)])
def test_a_facade_with_more_returns_than_the_ground_is_not_levelled_as_ground(roll, pitch):
    """Sparse real keyframes (NCLT) hold as many returns on a facade beside the robot as on the ground (here
    more); tilted far enough, the facade passes as a plane below the sensor. Most of the scene stays within
    a few metres of its ground but spreads over the street and beyond from a wall, and that decides."""
    tilt = rpy_matrix(*np.radians([roll, pitch, 30.0]))
    canonical = canonicalize(transform_points(se3(tilt.T), _street_with_a_facade()))
    assert abs(canonical.rotation @ tilt.T)[2, 2] == pytest.approx(1.0, abs=2e-3)
    assert canonical.sensor_height == pytest.approx(1.0, abs=0.05)
    # the facade holds more returns, but the scene spreads from it: no rival, the scan is not refused
    assert canonical.rival_support == 0.0


def _drone_beside_a_facade(pitch_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """A drone 6 m up, 4 m from a tall facade that holds most returns, the street sparse below: the cloud in
    the sensor frame, pitched towards the facade, and the up direction there (what its IMU gives)."""
    rng = np.random.default_rng(1)
    ground = np.column_stack([rng.uniform(-40, 40, (1500, 2)), np.full(1500, -6.0)])
    facade = np.column_stack([np.full(6000, 4.0), rng.uniform(-30, 30, 6000), rng.uniform(-6, 20, 6000)])
    scene = np.concatenate([ground, facade]) + rng.normal(0, 0.02, (7500, 3))
    tilt = rpy_matrix(0.0, np.radians(pitch_deg), 0.0)
    cloud = transform_points(se3(tilt.T), np.column_stack([scene, np.zeros(len(scene))]).astype(np.float32))
    return cloud, tilt.T @ np.array([0.0, 0.0, 1.0])


def test_an_imu_gravity_keeps_a_drone_from_levelling_on_a_facade():
    cloud, up = _drone_beside_a_facade(-50.0)
    blind = canonicalize(cloud)
    assert blind.plane[:3] @ up < 0.1 and blind.gravity_offset_deg is None  # the facade, 90 deg off, taken for ground
    # and not refused: 80 % of the returns lie on the facade and the scene is flatter over it than over the ground
    assert blind.rival_support == 0.0 and blind.ground_share > 0.5
    canonical = canonicalize(cloud, gravity=9.81 * up)  # an accelerometer's reading: any length
    assert canonical.gravity_offset_deg < 0.1
    assert canonical.sensor_height == pytest.approx(6.0, abs=0.05)
    # untilted, the ground wins without help, but the facade is a better-supported plane with the scene flatter
    # over it: without an IMU the scan is refused as ambiguous
    untilted = _drone_beside_a_facade(0.0)[0]
    with pytest.raises(AmbiguousGroundError, match="a plane across the one found"):
        canonicalize(untilted)
    level = canonicalize(untilted, CanonicalConfig(refuse_ambiguous=False))
    assert level.sensor_height == pytest.approx(6.0, abs=0.05) and level.rival_support > 1.0


def test_a_scan_whose_ground_disagrees_with_its_imu_is_refused():
    cloud, up = _drone_beside_a_facade(0.0)
    off = rpy_matrix(np.radians(40.0), 0.0, 0.0) @ up  # an IMU 40 deg off (a bad extrinsic, a stale attitude)
    for wrong in (off, -up):  # -up: upside down
        with pytest.raises(NoGroundPlaneError, match="disagrees with the IMU"):
            canonicalize(cloud, gravity=wrong)
    slope = rpy_matrix(np.radians(10.0), 0.0, 0.0) @ up  # within the tolerance: a 10 deg slope is still ground
    assert canonicalize(cloud, gravity=slope).gravity_offset_deg == pytest.approx(10.0, abs=0.2)
    with pytest.raises(NoGroundPlaneError):
        canonicalize(cloud, CanonicalConfig(gravity_tolerance_deg=5.0), gravity=slope)


@pytest.mark.parametrize("gravity", [[0.0, 0.0, 0.0], [0.0, np.nan, 1.0], [0.0, 1.0], [[0.0, 0.0, 1.0]] * 2])
def test_a_malformed_gravity_is_a_typed_error(gravity):
    with pytest.raises(InvalidScanError, match="gravity"):
        canonicalize(synthetic_scene(), gravity=gravity)


def test_a_sparse_cloud_needs_only_a_share_of_its_points_on_the_ground():
    rng = np.random.default_rng(6)
    ground = np.column_stack([rng.uniform(-20, 20, (150, 2)), np.full(150, -1.7)])
    clutter = np.column_stack([rng.uniform(-20, 20, (250, 2)), rng.uniform(0.5, 6.0, 250)])
    cloud = np.column_stack([np.concatenate([ground, clutter]), np.zeros(400)]).astype(np.float32)
    assert canonicalize(cloud).sensor_height == pytest.approx(1.7, abs=0.05)  # 150 ground points, not 200
    with pytest.raises(NoGroundPlaneError, match="fewer than 200"):
        canonicalize(cloud, CanonicalConfig(min_inlier_share=0.9))


def _ground_on_one_side(ground_points: int) -> np.ndarray:
    """A sensor 1.7 m up that sees the ground only ahead (x > 3 m, a blind or steeply tilted sensor) among trees."""
    rng = np.random.default_rng(3)
    ground = np.column_stack(
        [rng.uniform(3, 25, ground_points), rng.uniform(-6, 6, ground_points), np.full(ground_points, -1.7)]
    )
    trees = np.column_stack([rng.uniform(-30, 30, (3000, 2)), rng.uniform(0.5, 8.0, 3000)])
    scene = np.concatenate([ground, trees]) + rng.normal(0, 0.02, (ground_points + 3000, 3))
    return np.column_stack([scene, np.zeros(len(scene))]).astype(np.float32)


def test_a_ground_seen_by_too_few_points_is_refused_as_ambiguous(kitti_scan):
    scene = _ground_on_one_side(1000)
    confident = canonicalize(scene)
    assert confident.ground_share == pytest.approx(0.25, abs=0.02)
    assert confident.rival_support <= CanonicalConfig().max_rival_support
    with pytest.raises(
        AmbiguousGroundError, match=r"2[45]\.\d% of the points lie on the plane found, fewer than .*30\.0%"
    ):
        canonicalize(scene, CanonicalConfig(min_ground_share=0.3))
    with_imu = canonicalize(scene, CanonicalConfig(min_ground_share=0.3), gravity=[0.0, 0.0, 1.0])
    assert with_imu.sensor_height == pytest.approx(1.7, abs=0.05)  # an IMU's gravity levels it: never refused
    assert CanonicalConfig().min_ground_share < canonicalize(kitti_scan).ground_share  # a real scan passes


def test_a_wall_taken_for_ground_is_refused_when_the_ground_rivals_it():
    """Pitched 84 deg, past max_tilt_deg, the ground cannot be a hypothesis and a wall is the only plane left; the
    ground, better supported and with the scene flatter over it, is its rival."""
    rng = np.random.default_rng(4)
    ground = np.column_stack([rng.uniform(-30, 30, (6000, 2)), np.full(6000, -1.7)])
    wall = np.column_stack([np.full(2000, -5.0), rng.uniform(-20, 20, 2000), rng.uniform(-1.7, 6, 2000)])
    scene = np.concatenate([ground, wall]) + rng.normal(0, 0.02, (8000, 3))
    tilt = rpy_matrix(0.0, np.radians(84.0), 0.0)
    cloud = transform_points(se3(tilt.T), np.column_stack([scene, np.zeros(len(scene))]).astype(np.float32))
    with pytest.raises(AmbiguousGroundError, match="a plane across the one found"):
        canonicalize(cloud)
    on_the_wall = canonicalize(cloud, CanonicalConfig(refuse_ambiguous=False))
    assert abs(on_the_wall.plane[:3] @ (tilt.T @ [0.0, 0.0, 1.0])) < 0.05 and on_the_wall.rival_support > 1.0
    assert canonicalize(transform_points(se3(rpy_matrix(0.0, np.radians(60.0), 0.0).T), scene)).rival_support == 0.0


@pytest.mark.parametrize(
    "field,value", [("min_ground_share", 1.0), ("min_ground_share", -0.1), ("max_rival_support", 0.0)]
)
def test_bad_confidence_thresholds_are_config_errors(field, value):
    with pytest.raises(ConfigError, match="min_ground_share"):
        CanonicalConfig(**{field: value})
