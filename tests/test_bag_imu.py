"""Gravity from a bag's sensor_msgs/Imu topic (orientation or accelerometer, rotated into the LiDAR frame), looked up
at each scan's stamp, handed to the SLAM keyframes; its error cases and the slam command's IMU options."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from findernet.errors import BagTopicError, ConfigError, ScanReadError
from findernet.io.imu import MAX_GAP_S, StampedGravity
from findernet.io.rosbag import read_bag_gravity
from test_rosbag import _cloud_message, _scene_scans

START_NS = 1_700_000_000 * 10**9
SCAN_NS = 100_000_000  # scans at 10 Hz
IMU_NS = 5_000_000  # the IMU at 200 Hz
LIDAR_FROM_IMU = Rotation.from_euler("xyz", [180.0, 0.0, 90.0], degrees=True)  # an IMU mounted upside down, turned


def true_up(k: float) -> np.ndarray:
    """The up direction in the LiDAR frame at scan time ``k`` (a roll and pitch of 5-20 deg, under 1 deg a scan)."""
    roll, pitch = np.radians(12.0 + 8.0 * np.sin(0.1 * k)), np.radians(-5.0 - 6.0 * np.cos(0.15 * k))
    return Rotation.from_euler("xy", [roll, pitch]).inv().apply([0.0, 0.0, 1.0])


def _imu_message(types, stamp_ns: int, ros1: bool, orientation=None, acceleration=None):
    """An Imu message; ``orientation`` None marks it absent (covariance[0] = -1, REP-145)."""
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header = types["std_msgs/msg/Header"](**({"seq": 0} if ros1 else {}), stamp=stamp, frame_id="imu")
    q = np.zeros(4) if orientation is None else orientation
    a = np.zeros(3) if acceleration is None else acceleration
    covariance = np.zeros(9)
    covariance[0] = -1.0 if orientation is None else 0.0
    vector = types["geometry_msgs/msg/Vector3"]
    return types["sensor_msgs/msg/Imu"](
        header=header,
        orientation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        orientation_covariance=covariance,
        angular_velocity=vector(x=0.0, y=0.0, z=0.0),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=vector(x=a[0], y=a[1], z=a[2]),
        linear_acceleration_covariance=np.zeros(9),
    )


def imu_reading(k: float, source: str, damage=None):
    """(orientation, acceleration) an IMU mounted by LIDAR_FROM_IMU reports at scan time ``k``."""
    up_imu = LIDAR_FROM_IMU.inv().apply(true_up(k))
    # the IMU's attitude: a rotation R into the z-up world with R^T e_z = up_imu (its yaw is free)
    attitude = Rotation.align_vectors([[0.0, 0.0, 1.0]], [up_imu])[0]
    orientation = attitude.as_quat() if source == "orientation" else None
    acceleration = 9.81 * up_imu + (0.0 if source == "orientation" else 0.3 * np.sin([k, 2 * k, 3 * k]))
    if damage == "nan":
        acceleration = np.full(3, np.nan)
    return orientation, acceleration


def write_imu_bag(path, kind: str, scans, source: str = "orientation", imu_from=0.0, damage_at=None, damage=None):
    """Scans on /points at 10 Hz and an Imu on /imu at 200 Hz from scan time ``imu_from`` to the last scan, in a
    ROS1 .bag or a ROS2 mcap bag; message ``damage_at`` of /imu damaged by ``damage``."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer, serialize = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP), store.serialize_cdr
    imu_ns = imu_stamps_ns(len(scans), imu_from)
    slots = sorted([(START_NS + k * SCAN_NS, 0) for k in range(len(scans))] + [(ns, 1) for ns in imu_ns])
    with writer:
        clouds = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
        imu = writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        imu_index = 0
        for ns, topic in slots:
            k = (ns - START_NS) / SCAN_NS
            if topic == 0:
                message = _cloud_message(store.types, scans[round(k)], ns, ros1)
                writer.write(clouds, ns, serialize(message, "sensor_msgs/msg/PointCloud2"))
                continue
            orientation, acceleration = imu_reading(k, source, damage if imu_index == damage_at else None)
            if damage == "no orientation" and imu_index == damage_at:
                orientation = None
            message = _imu_message(store.types, ns, ros1, orientation, acceleration)
            writer.write(imu, ns, serialize(message, "sensor_msgs/msg/Imu"))
            imu_index += 1
    return path


def imu_stamps_ns(n_scans: int, imu_from: float = 0.0) -> range:
    return range(START_NS + round(imu_from * SCAN_NS), START_NS + (n_scans - 1) * SCAN_NS + 1, IMU_NS)


def _bag(tmp_path, kind: str):
    return tmp_path / ("run.bag" if kind == "ros1" else "run_mcap")


def _degrees(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


@pytest.fixture(scope="module")
def scans():
    return _scene_scans(12)


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_orientation_gives_the_up_direction_in_the_lidar_frame(tmp_path, scans, kind):
    bag = write_imu_bag(_bag(tmp_path, kind), kind, scans)
    gravity, info = read_bag_gravity(bag, "/imu", imu_to_lidar=LIDAR_FROM_IMU.as_matrix())
    assert (
        info["source"] == "orientation"
        and info["messages"] == len(gravity.stamps) == 221
        and np.all(np.diff(gravity.stamps) > 0)
    )
    for k in range(len(scans)):
        assert _degrees(gravity.at(1_700_000_000 + 0.1 * k), true_up(k)) < 0.5  # the sweep's mean of a slow tilt
    unrotated, _ = read_bag_gravity(bag, "/imu")  # without the mount's rotation the IMU's own frame is wrong
    assert _degrees(unrotated.at(1_700_000_000.0), true_up(0)) > 90.0


def test_accelerometer_is_used_when_the_messages_carry_no_orientation(tmp_path, scans):
    bag = write_imu_bag(tmp_path / "run.bag", "ros1", scans, source="acceleration")
    gravity, info = read_bag_gravity(bag, "/imu", imu_to_lidar=LIDAR_FROM_IMU.as_matrix())
    assert info["source"] == "acceleration"
    errors = [_degrees(gravity.at(1_700_000_000 + 0.1 * k), true_up(k)) for k in range(len(scans))]
    assert max(errors) < 3.5  # at most 0.52 m/s^2 of motion on 9.81: within 3.1 deg
    with pytest.raises(ScanReadError, match=r"/imu message 0: no orientation"):
        read_bag_gravity(bag, "/imu", source="orientation")
    oriented = write_imu_bag(tmp_path / "oriented.bag", "ros1", scans)
    assert read_bag_gravity(oriented, "/imu", source="acceleration")[1]["source"] == "acceleration"


@pytest.mark.parametrize(
    "damage, source, problem",
    [
        ("nan", "auto", r"/imu message 7: acceleration is not a finite, non-zero vector"),
        ("no orientation", "auto", r"/imu message 7: no orientation"),
    ],
)
def test_bad_imu_messages_name_the_bag_topic_and_message(tmp_path, scans, damage, source, problem):
    kind = "acceleration" if damage == "nan" else "orientation"
    bag = write_imu_bag(tmp_path / "run.bag", "ros1", scans[:3], source=kind, damage_at=7, damage=damage)
    with pytest.raises(ScanReadError, match=problem) as caught:
        read_bag_gravity(bag, "/imu", source)
    assert str(bag) in str(caught.value)


def test_imu_topic_of_another_type_lists_the_bags_topics(tmp_path, scans):
    bag = write_imu_bag(tmp_path / "run.bag", "ros1", scans[:2])
    with pytest.raises(BagTopicError, match=r"'/points' carries sensor_msgs/msg/PointCloud2, not sensor_msgs/msg/Imu"):
        read_bag_gravity(bag, "/points")
    with pytest.raises(BagTopicError, match=r"no topic '/imu/data'.*/imu \(sensor_msgs/msg/Imu\)"):
        read_bag_gravity(bag, "/imu/data")


def test_a_stamp_takes_its_sweeps_mean_else_the_nearest_sample_else_none():
    ups = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    gravity = StampedGravity(np.array([0.0, 0.02, 1.0, 2.2]), ups)
    np.testing.assert_allclose(gravity.at(0.01), np.array([1.0, 0.0, 1.0]) / np.sqrt(2))  # both in the sweep
    np.testing.assert_allclose(gravity.at(0.45), [1.0, 0.0, 0.0])  # none within 0.05 s: the nearest, 0.43 s away
    np.testing.assert_allclose(gravity.at(1.0 + 0.9 * MAX_GAP_S), [0.0, 1.0, 0.0])  # 1.0 nearer than 2.2
    assert gravity.missed == 0
    assert gravity.at(-MAX_GAP_S - 0.01) is None and gravity.at(2.2 + MAX_GAP_S + 0.01) is None
    assert gravity.missed == 2


def test_slam_levels_keyframes_by_the_bags_imu(tmp_path, scans, capsys):
    from findernet.apps.slam import run
    from findernet.slam import open_source

    bag = write_imu_bag(tmp_path / "run.bag", "ros1", scans, imu_from=6.45)  # the IMU starts 0.645 s in
    source = open_source(bag=bag, imu_topic="/imu", imu_to_lidar=LIDAR_FROM_IMU.as_matrix())
    outcome = run(source=source, out=tmp_path / "out", odometry="kiss", loops="none", progress=False)
    keyframes = outcome.slam.pipeline.keyframes
    assert len(keyframes) >= 5 and keyframes[0].frame == 0
    for keyframe in keyframes:
        if keyframe.frame < 2:  # more than MAX_GAP_S before the IMU's first sample: no gravity
            assert keyframe.gravity is None
        else:  # before its first sample the nearest (that one), then the mean over the sweep
            assert _degrees(keyframe.gravity, true_up(max(keyframe.frame, 6.45))) < 0.5
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["config"]["levelling"] == "ground plane within the IMU's gravity (imu topic)"
    rotation = np.array(report["config"]["imu"].pop("imu_to_lidar"))
    np.testing.assert_allclose(rotation, LIDAR_FROM_IMU.as_matrix(), atol=1e-12)
    messages = len(imu_stamps_ns(len(scans), 6.45))
    assert report["config"]["imu"] == {
        "topic": "/imu",
        "source": "orientation",
        "messages": messages,
        "scans_without_imu": 2,
    }
    assert f"levelled within the gravity of /imu (orientation, {messages} messages); 2 scans" in outcome.summary()


def test_cli_imu_options(tmp_path, scans, capsys):
    from findernet.cli import main

    bag = write_imu_bag(tmp_path / "run.bag", "ros1", scans[:4])
    q = LIDAR_FROM_IMU.as_quat()
    base = ["slam", "--bag", str(bag), "--loops", "none", "--quiet", "--imu-topic", "/imu"]
    assert main([*base, "--imu-rotation", *map(str, q), "--out", str(tmp_path / "o")]) == 0
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    np.testing.assert_allclose(report["config"]["imu"]["imu_to_lidar"], LIDAR_FROM_IMU.as_matrix(), atol=1e-9)
    assert main(["slam", "--config", str(tmp_path / "o" / "config.yaml"), "--out", str(tmp_path / "again")]) == 0
    assert json.loads((tmp_path / "again" / "report.json").read_text())["config"]["imu"] == report["config"]["imu"]
    capsys.readouterr()
    for extra, message in [
        (["--no-gravity"], "--imu-topic and --no-gravity"),
        (["--imu-rotation", "0", "0", "0", "0"], "a zero quaternion is no rotation"),
        (["--imu-gravity", "orientation", "--imu-topic", "/points"], "carries sensor_msgs/msg/PointCloud2"),
    ]:
        assert main([*base, *extra, "--out", str(tmp_path / "bad")]) == 2
        assert message in capsys.readouterr().err
    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    np.asarray(scans[0], np.float32).tofile(seq / "velodyne" / "000000.bin")
    assert main(["slam", "--sequence", str(seq), "--imu-topic", "/imu", "--out", str(tmp_path / "s")]) == 2
    assert "--imu-topic needs --bag" in capsys.readouterr().err
    assert main([*base[:5], "--imu-rotation", "0", "0", "0", "1", "--out", str(tmp_path / "r")]) == 2
    assert "--imu-rotation needs --imu-topic" in capsys.readouterr().err


def test_open_source_refuses_an_imu_without_a_bag(tmp_path):
    from findernet.slam import open_source

    with pytest.raises(ConfigError, match="IMU topic is read from the scans' bag"):
        open_source(sequence=tmp_path, imu_topic="/imu")
