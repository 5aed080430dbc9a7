"""ROS bag input: PointCloud2 from ROS1 .bag and ROS2 (sqlite3, mcap) bags written here with rosbags."""

import numpy as np
import pytest

from findernet.errors import BagTopicError, ScanReadError
from findernet.geometry import rpy_matrix, se3
from findernet.io.kitti import write_kitti_bin
from findernet.io.rosbag import bag_topics, pointcloud2_to_array, read_bag_scans

FLOAT32 = 7
ROS2 = ("ros2-sqlite3", "ros2-mcap")


def _scene_scans(n: int = 10) -> list[np.ndarray]:
    """Scans of walls, pillars and ground along a short drive, sensor frame, N x 4 float32."""
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-30, 40, 20000), rng.uniform(-30, 30, 20000), np.zeros(20000)])
    walls = []
    for y in (-10.0, 12.0):
        t = rng.uniform(-30, 40, 5000)
        walls.append(np.column_stack([t, np.full_like(t, y), rng.uniform(0, 4, 5000)]))
    pillars = [np.column_stack([cx + 0.4 * np.cos(a), cy + 0.4 * np.sin(a), rng.uniform(0, 3, 300)])
               for cx, cy in rng.uniform([-20, -8], [35, 10], (15, 2)) for a in [rng.uniform(0, 6.3, 300)]]
    world = np.concatenate([ground, *walls, *pillars])
    scans = []
    for k in range(n):
        pose = se3(rpy_matrix(0, 0, 0.03 * k), [1.2 * k, 0.1 * k, 1.7])
        near = world[rng.choice(len(world), 8000, replace=False)]
        local = (near - pose[:3, 3]) @ pose[:3, :3]
        scans.append(np.column_stack([local, rng.uniform(0, 1, len(local))]).astype(np.float32))
    return scans


def _cloud_message(types, points: np.ndarray, stamp_ns: int, ros1: bool, pad: int = 0, intensity: bool = True):
    """A PointCloud2 with x, y, z (and intensity) float32 fields, plus ``pad`` unused bytes per point."""
    names = ["x", "y", "z"] + (["intensity"] if intensity else [])
    step = 4 * len(names) + pad
    data = np.zeros((len(points), step), np.uint8)
    values = np.ascontiguousarray(points[:, : len(names)], "<f4")
    data[:, : 4 * len(names)] = values.view(np.uint8).reshape(len(points), -1)
    field_type = types["sensor_msgs/msg/PointField"]
    fields = [field_type(name=name, offset=4 * i, datatype=FLOAT32, count=1) for i, name in enumerate(names)]
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header_type = types["std_msgs/msg/Header"]
    header = header_type(seq=0, stamp=stamp, frame_id="velodyne") if ros1 else header_type(stamp=stamp,
                                                                                             frame_id="velodyne")
    return types["sensor_msgs/msg/PointCloud2"](
        header=header, height=1, width=len(points), fields=fields, is_bigendian=False, point_step=step,
        row_step=step * len(points), data=data.reshape(-1), is_dense=True)


def write_bag(path, kind: str, scans, topic: str = "/points", extra_string_topic: str | None = None):
    """Write scans as PointCloud2 (10 Hz) into a ROS1 .bag or a ROS2 bag; returns the bag's path."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = store.types
    cloud_type = "sensor_msgs/msg/PointCloud2"
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), store.serialize_cdr
    with writer:
        cloud = writer.add_connection(topic, cloud_type, typestore=store)
        text = writer.add_connection(extra_string_topic, "std_msgs/msg/String", typestore=store) \
            if extra_string_topic else None
        for k, points in enumerate(scans):
            stamp = 1_700_000_000 * 10**9 + k * 100_000_000
            writer.write(cloud, stamp, serialize(_cloud_message(types, points, stamp, ros1), cloud_type))
            if text is not None:
                writer.write(text, stamp, serialize(types["std_msgs/msg/String"](data=f"scan {k}"),
                                                    "std_msgs/msg/String"))
    return path


def _bag_path(tmp_path, kind):
    return tmp_path / ("run.bag" if kind == "ros1" else f"run_{kind}")


@pytest.fixture(scope="module")
def scans():
    return _scene_scans()


@pytest.mark.parametrize("kind", ["ros1", *ROS2])
def test_bag_scans_and_stamps_round_trip(tmp_path, scans, kind):
    bag = write_bag(_bag_path(tmp_path, kind), kind, scans, extra_string_topic="/chatter")
    topics = bag_topics(bag)
    assert topics["/points"] == "sensor_msgs/msg/PointCloud2" and topics["/chatter"] == "std_msgs/msg/String"
    read = list(read_bag_scans(bag, "/points"))
    assert len(read) == len(scans)
    for k, ((stamp, points), original) in enumerate(zip(read, scans, strict=True)):
        assert stamp == pytest.approx(1_700_000_000 + 0.1 * k, abs=1e-6)
        np.testing.assert_array_equal(points, original)


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_slam_on_a_bag_matches_slam_on_the_folder(tmp_path, scans, kind):
    from findernet.slam import open_source, slam

    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    for k, points in enumerate(scans):
        write_kitti_bin(seq / "velodyne" / f"{k:06d}.bin", points)
    bag = write_bag(_bag_path(tmp_path, kind), kind, scans)
    runs = []
    for source in (open_source(sequence=seq), open_source(bag=bag, topic="/points")):
        result, report = slam(source, odometry="kiss", loops="none", progress=False)
        runs.append(result)
        assert report["frames"] == len(scans)
    np.testing.assert_allclose(runs[0].optimized, runs[1].optimized, atol=1e-9)
    motion = np.linalg.norm(runs[1].optimized[-1, :3, 3])
    assert 8.0 < motion < 14.0  # 9 steps of ~1.2 m: the odometry did track


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3"])
def test_missing_or_wrong_topic_is_a_clear_error(tmp_path, scans, kind):
    bag = write_bag(_bag_path(tmp_path, kind), kind, scans[:2], extra_string_topic="/chatter")
    with pytest.raises(BagTopicError, match=r"no topic '/velodyne_points'.*\['/points'\]"):
        next(read_bag_scans(bag, "/velodyne_points"))
    with pytest.raises(BagTopicError, match=r"'/chatter' carries std_msgs/msg/String, not sensor_msgs/msg/PointCloud2"):
        next(read_bag_scans(bag, "/chatter"))


def test_cli_slam_bag_errors(tmp_path, scans, capsys):
    from findernet.cli import main

    bag = write_bag(tmp_path / "run.bag", "ros1", scans[:2])
    assert main(["slam", "--bag", str(bag), "--topic", "/lidar", "--loops", "none", "--out", str(tmp_path / "o"),
                 "--quiet"]) == 2
    assert "no topic '/lidar'" in capsys.readouterr().err


def test_not_a_bag_is_a_read_error(tmp_path):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    with pytest.raises(ScanReadError, match="junk.bag"):
        bag_topics(junk)
    with pytest.raises(ScanReadError, match="does not exist"):
        bag_topics(tmp_path / "missing.bag")


def test_pointcloud2_padding_nan_and_missing_intensity():
    from rosbags.typesys import Stores, get_typestore

    types = get_typestore(Stores.ROS2_HUMBLE).types
    points = np.array([[1, 2, 3, 0.5], [np.nan, 0, 0, 1], [4, 5, 6, 0.25]], np.float32)
    padded = pointcloud2_to_array(_cloud_message(types, points, 0, ros1=False, pad=4))
    np.testing.assert_array_equal(padded, points[[0, 2]])
    bare = pointcloud2_to_array(_cloud_message(types, points, 0, ros1=False, intensity=False))
    np.testing.assert_array_equal(bare[:, :3], points[[0, 2], :3])
    assert np.all(bare[:, 3] == 0)
    message = _cloud_message(types, points, 0, ros1=False)
    message.fields = message.fields[1:]
    with pytest.raises(ScanReadError, match=r"lacks field\(s\) \['x'\]"):
        pointcloud2_to_array(message)


def test_ros2_storage_file_inside_the_bag_folder_is_accepted(tmp_path, scans):
    bag = write_bag(_bag_path(tmp_path, "ros2-mcap"), "ros2-mcap", scans[:3])
    storage = next(bag.glob("*.mcap"))
    assert len(list(read_bag_scans(storage, "/points"))) == 3
