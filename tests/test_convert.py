"""``findernet convert``: a bag's scans, odometry and IMU as a sequence folder that the other commands read, the
scans that cannot be frames left out and listed."""

import json

import numpy as np
import pytest

from findernet.errors import ConfigError
from findernet.geometry import rpy_matrix, se3
from findernet.io import Sequence
from findernet.io.convert import BAG_INFO, bag_to_sequence
from test_bag_imu import LIDAR_FROM_IMU, true_up, write_imu_bag
from test_bag_odometry import START_NS, write_odometry_bag
from test_rosbag import _cloud_message, _scene_scans


@pytest.fixture(scope="module")
def scans():
    return _scene_scans(12)


def _degrees(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0))).max())


def test_odometry_gives_poses_at_the_scans_stamps_and_scans_outside_it_are_left_out(tmp_path, scans):
    pose_times = np.arange(2.5, 11.01, 0.5)  # scan times 0..11: the odometry starts at scan 2.5 (1/20 s steps)
    poses = np.stack([se3(rpy_matrix(0.0, 0.0, 0.05 * t), [1.2 * t, 0.1 * t, 0.0]) for t in pose_times])
    bag = write_odometry_bag(tmp_path / "run.bag", "ros1", scans, poses, START_NS + np.round(pose_times * 1e8))
    info = bag_to_sequence(bag, "/points", tmp_path / "seq", odometry_topic="/odom")
    sequence = Sequence.open(tmp_path / "seq")
    assert len(sequence) == 9 and [f["message"] for f in info["frames"]] == list(range(3, 12))
    assert [s["message"] for s in info["skipped"]] == [0, 1, 2]
    assert info["skipped"][0]["reason"].startswith("outside the odometry's time span")
    np.testing.assert_allclose(sequence.times, 0.1 * np.arange(9), atol=1e-6)  # from the first frame written
    for k, t in enumerate(range(3, 12)):  # the pose at scan t: 0.05 t rad of yaw, (1.2 t, 0.1 t) m
        np.testing.assert_allclose(
            sequence.poses[k], se3(rpy_matrix(0.0, 0.0, 0.05 * t), [1.2 * t, 0.1 * t, 0]), atol=1e-6
        )
    np.testing.assert_array_equal(sequence.scan(0), scans[3])
    assert json.loads((tmp_path / "seq" / BAG_INFO).read_text())["odometry_message_type"] == "nav_msgs/msg/Odometry"
    assert sequence.gravity is None


def test_imu_gives_gravity_txt_and_scans_far_from_any_sample_are_left_out(tmp_path, scans):
    bag = write_imu_bag(tmp_path / "run.bag", "ros1", scans, imu_from=6.45)
    info = bag_to_sequence(
        bag, "/points", tmp_path / "seq", imu_topic="/imu", imu_to_lidar=LIDAR_FROM_IMU.as_matrix(), max_frames=6
    )
    sequence = Sequence.open(tmp_path / "seq")
    assert [f["message"] for f in info["frames"]] == list(range(2, 8)) and len(sequence) == 6  # max_frames
    assert [s["message"] for s in info["skipped"]] == [0, 1] and "no IMU sample within 0.5 s" in info["skipped"][0][
        "reason"
    ]
    expected = np.stack([true_up(max(k, 6.45)) for k in range(2, 8)])
    assert _degrees(sequence.gravity, expected) < 0.5
    assert info["imu"]["source"] == "orientation" and sequence.poses is None


def test_a_scan_that_does_not_decode_is_left_out_and_the_rest_renumbered(tmp_path, scans):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    bag = write_imu_bag(tmp_path / "run.bag", "ros1", scans[:4])
    message = _cloud_message(store.types, scans[1], START_NS + 100_000_000, True)
    raw = bytes(store.serialize_ros1(message, "sensor_msgs/msg/PointCloud2"))
    message.point_step = 15  # the intensity field now ends beyond the point: a layout error, same length
    bag.write_bytes(bag.read_bytes().replace(raw, bytes(store.serialize_ros1(message, "sensor_msgs/msg/PointCloud2"))))
    info = bag_to_sequence(bag, "/points", tmp_path / "seq")
    assert [f["message"] for f in info["frames"]] == [0, 2, 3]
    assert "message 1: PointCloud2 field 'intensity'" in info["skipped"][0]["reason"]
    np.testing.assert_array_equal(Sequence.open(tmp_path / "seq").scan(1), scans[2])


def test_a_scan_stamped_no_later_than_the_frame_before_is_left_out(tmp_path, scans):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    stamps = [0, 1, 1, 3, 2, 4]  # x 0.1 s: a repeated stamp, then one from the past
    with Writer(tmp_path / "run.bag") as writer:
        clouds = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
        for k, tenth in enumerate(stamps):
            message = _cloud_message(store.types, scans[k], START_NS + tenth * 100_000_000, True)
            writer.write(clouds, START_NS + k, store.serialize_ros1(message, "sensor_msgs/msg/PointCloud2"))
    info = bag_to_sequence(tmp_path / "run.bag", "/points", tmp_path / "seq")
    assert [f["message"] for f in info["frames"]] == [0, 1, 3, 5]
    assert [s["message"] for s in info["skipped"]] == [2, 4] and "is not after the previous frame's" in info["skipped"][
        0
    ]["reason"]
    np.testing.assert_allclose(Sequence.open(tmp_path / "seq").times, [0.0, 0.1, 0.3, 0.4], atol=1e-6)


def test_cli_convert_then_dem_and_its_errors(tmp_path, scans, capsys):
    from findernet.cli import main

    bag = write_imu_bag(tmp_path / "run.bag", "ros1", scans[:3])
    out = tmp_path / "seq"
    assert main(["convert", "--bag", str(bag), "--imu-topic", "/imu", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert f"3 frames written to {out}/ (velodyne/, times.txt, gravity.txt, {BAG_INFO})" in printed
    assert main(["dem", str(out / "velodyne" / "000001.bin"), "--out", str(tmp_path / "dem.png")]) == 0
    detect = ["detect", "--sequence", str(out), "--exclusion", "1", "--out", str(tmp_path / "det")]
    assert main(detect) == 0  # levelled by the converted gravity.txt
    assert json.loads((tmp_path / "det" / "report.json").read_text())["config"]["levelling"].endswith("(gravity.txt)")
    capsys.readouterr()
    for argv, message in [
        (["--out", str(out)], "already holds scans"),
        (
            ["--topic", "/imu", "--out", str(tmp_path / "o")],
            "carries sensor_msgs/msg/Imu, not sensor_msgs/msg/PointCloud2",
        ),
        (["--odometry-topic", "/points", "--out", str(tmp_path / "o2")], "carries sensor_msgs/msg/PointCloud2"),
        (["--imu-rotation", "0", "0", "0", "1", "--out", str(tmp_path / "o3")], "--imu-rotation needs --imu-topic"),
    ]:
        assert main(["convert", "--bag", str(bag), "--quiet", *argv]) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(ConfigError, match="max_frames must be >= 1"):
        bag_to_sequence(bag, "/points", tmp_path / "o4", max_frames=0)
