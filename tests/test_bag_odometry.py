"""Odometry from the scans' own ROS bag (nav_msgs/Odometry, geometry_msgs/PoseStamped; ROS1 and ROS2), matched
to the scans by stamp, and TUM files interpolated at a bag's stamps; loops closed on it, and its error cases."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from findernet.errors import BagTopicError, ConfigError, ScanReadError, SlamError
from findernet.eval.trajectory import ate_rmse, write_tum_trajectory
from findernet.geometry import Trajectory, interpolate_poses, pose_error, rpy_matrix, se3
from findernet.io.rosbag import ODOMETRY, POSE_STAMPED, read_bag_poses, read_bag_scans
from findernet.io.trajectory import read_trajectory
from findernet.slam import make_odometry, open_source
from test_byo_odometry import lio_drift
from test_rosbag import _cloud_message

START_NS = 1_700_000_000 * 10**9
SCAN_NS = 100_000_000  # scans at 10 Hz
TINY_CLOUD = np.random.default_rng(1).normal(scale=5.0, size=(16, 4)).astype(np.float32)


def _pose_message(types, msgtype: str, pose: np.ndarray, stamp_ns: int, ros1: bool, quaternion=None):
    """An Odometry (pose in pose.pose) or PoseStamped message of a 4 x 4 pose; ``quaternion`` overrides its
    orientation (x, y, z, w) as written, unnormalized or broken."""
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header = types["std_msgs/msg/Header"](**({"seq": 0} if ros1 else {}), stamp=stamp, frame_id="odom")
    q = Rotation.from_matrix(pose[:3, :3]).as_quat() if quaternion is None else quaternion
    geometry = {name: types[f"geometry_msgs/msg/{name}"] for name in ("Point", "Quaternion", "Pose", "Vector3")}
    body = geometry["Pose"](
        position=geometry["Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        orientation=geometry["Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    if msgtype == POSE_STAMPED:
        return types[POSE_STAMPED](header=header, pose=body)
    zero = geometry["Vector3"](x=0.0, y=0.0, z=0.0)
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
    )
    return types[ODOMETRY](
        header=header,
        child_frame_id="velodyne",
        twist=twist,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=body, covariance=np.zeros(36)),
    )


def write_odometry_bag(
    path, kind: str, scans, poses, pose_ns, msgtype: str = ODOMETRY, quaternions=None, pose_order=None
):
    """Scans on /points (10 Hz from START_NS) and ``poses`` with header stamps ``pose_ns`` on /odom, in a ROS1
    .bag (``ros1``) or a ROS2 bag (``ros2-sqlite3``, ``ros2-mcap``); returns its path. Bag times are the sorted
    stamps; the pose messages are recorded as given or in ``pose_order``, so recording order need not be stamp
    order."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), store.serialize_cdr
    quaternions = [None] * len(poses) if quaternions is None else quaternions
    pose_order = iter(range(len(poses)) if pose_order is None else pose_order)
    slots = sorted(
        [(START_NS + k * SCAN_NS, 0, k) for k in range(len(scans))]
        + [(int(stamp), 1, None) for stamp in sorted(pose_ns)]
    )
    with writer:
        clouds = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
        odometry = writer.add_connection("/odom", msgtype, typestore=store)
        for bag_ns, topic, k in slots:
            if topic == 0:
                message = _cloud_message(store.types, scans[k], bag_ns, ros1)
                writer.write(clouds, bag_ns, serialize(message, "sensor_msgs/msg/PointCloud2"))
            else:
                j = next(pose_order)
                message = _pose_message(store.types, msgtype, poses[j], int(pose_ns[j]), ros1, quaternions[j])
                writer.write(odometry, bag_ns, serialize(message, msgtype))
    return path


def _bag(tmp_path, kind: str):
    return tmp_path / ("run.bag" if kind == "ros1" else f"run_{kind}")


def scan_stamps(bag) -> np.ndarray:
    return np.array([stamp for stamp, _ in read_bag_scans(bag, "/points")])


# ---------------------------------------------------------------------- loops closed on a bag's own odometry
@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A simulated town drive (VLP-16, 4 m steps) back at its start from scan 63, its ground truth, and a LIO-like
    drifted odometry of it (1 % scale, 0.02 deg/m yaw) sampled at 15 Hz, not at the scans' 10 Hz."""
    from findernet.io import Sequence
    from findernet.sim import simulate_sequence

    sequence = Sequence.open(
        simulate_sequence(
            tmp_path_factory.mktemp("drive") / "town",
            world="town",
            sensor="vlp16",
            trajectory="loop",
            frames=70,
            seed=3,
            voxel=0.5,
            trajectory_options={"step": 4.0},
        )
    )
    scans = [sequence.scan(k) for k in range(len(sequence))]
    elapsed = 0.1 * np.arange(len(scans))
    odometry_elapsed = np.linspace(0.0, elapsed[-1], round(15 * elapsed[-1]) + 1)
    drifted = Trajectory(None, "tum", lio_drift(sequence.poses), elapsed)
    return {
        "scans": scans,
        "truth": sequence.poses,
        "odometry": interpolate_poses(drifted, odometry_elapsed),
        "odometry_ns": START_NS + np.round(odometry_elapsed * 1e9).astype(np.int64),
    }


@pytest.mark.parametrize("kind, msgtype", [("ros1", ODOMETRY), ("ros2-mcap", POSE_STAMPED)])
def test_cli_closes_loops_on_the_bags_own_odometry(tmp_path, drive, kind, msgtype, capsys):
    from findernet.cli import main

    bag = write_odometry_bag(
        _bag(tmp_path, kind), kind, drive["scans"], drive["odometry"], drive["odometry_ns"], msgtype
    )
    out = tmp_path / "out"
    assert (
        main(
            ["slam", "--bag", str(bag), "--topic", "/points", "--odometry-topic", "/odom", "--out", str(out), "--quiet"]
        )
        == 0
    )
    assert "by-timestamp); corrected trajectory: " in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["odometry"] == "topic" and report["config"]["odometry_topic"] == "/odom"
    assert report["config"]["odometry_file"] == {
        "path": str(bag),
        "topic": "/odom",
        "message_type": msgtype,
        "format": "bag",
        "matching": "by-timestamp",
        "poses_in_file": len(drive["odometry"]),
        "optimized": "optimized_tum.txt",
    }
    # The odometry the pipeline used: the 15 Hz poses interpolated at each scan's PointCloud2 stamp.
    used, optimized = read_trajectory(out / "odometry_tum.txt"), read_trajectory(out / "optimized_tum.txt")
    stamps = scan_stamps(bag)
    np.testing.assert_allclose(optimized.times, START_NS / 1e9 + 0.1 * np.arange(len(stamps)), rtol=0, atol=1e-6)
    expected = interpolate_poses(Trajectory(None, "tum", drive["odometry"], read_bag_poses(bag, "/odom")[1]), stamps)
    np.testing.assert_allclose(used.poses, expected, atol=1e-5)
    # FinderNet loops on the revisit, each within 2 m and 5 deg of the truth, and a lower ATE than the odometry's.
    truth = drive["truth"]
    assert report["loops_accepted"] >= 5
    rows = (out / "loops.csv").read_text().splitlines()[1:]
    for row in (r.split(",") for r in rows):
        a, b, status = int(row[2]), int(row[3]), row[7]
        if status == "accepted":
            assert b >= 60
            relative = np.linalg.inv(truth[a]) @ truth[b]
            measured = se3(rpy_matrix(0.0, 0.0, np.radians(float(row[12]))), [float(v) for v in row[9:12]])
            metres, degrees = pose_error(measured, relative)
            assert metres < 2.0 and degrees < 5.0
    assert ate_rmse(optimized.poses, truth) < 0.6 * ate_rmse(used.poses, truth)


# ---------------------------------------------------------------------- a TUM file at a bag's scan stamps
def steady_motion(t: np.ndarray) -> np.ndarray:
    """Constant velocity on a line and a constant yaw rate: linear translation and SLERP interpolate it exactly."""
    t = np.asarray(t, dtype=np.float64) - START_NS / 1e9
    return np.stack([se3(rpy_matrix(0.0, 0.0, 0.3 * s), [2.0 * s, 0.5 * s, 1.0]) for s in t])


def test_tum_file_is_interpolated_at_the_bags_scan_stamps(tmp_path, capsys):
    from findernet.cli import main

    bag = write_odometry_bag(tmp_path / "run.bag", "ros1", [TINY_CLOUD] * 12, [], [])
    stamps = scan_stamps(bag)
    times = np.arange(stamps[0] - 0.05, stamps[-1] + 0.2, 1 / 7)  # 7 Hz, spanning every scan
    write_tum_trajectory(tmp_path / "lio.txt", steady_motion(times), times)
    odometry = make_odometry(tmp_path / "lio.txt", open_source(bag=bag, topic="/points"))
    assert odometry.file["matching"] == "by-timestamp" and odometry.file["poses_in_file"] == len(times)
    np.testing.assert_allclose(np.stack([odometry.step(None, t) for t in stamps]), steady_motion(stamps), atol=1e-6)
    out = tmp_path / "out"
    assert (
        main(
            [
                "slam",
                "--bag",
                str(bag),
                "--odometry",
                str(tmp_path / "lio.txt"),
                "--loops",
                "none",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert "(TUM, by-timestamp); corrected trajectory in its format" in capsys.readouterr().out
    np.testing.assert_allclose(read_trajectory(out / "odometry_tum.txt").poses, steady_motion(stamps), atol=1e-6)
    # A file that starts after the first scan: the error names the file, its span and the scan's stamp.
    write_tum_trajectory(tmp_path / "late.txt", steady_motion(times[2:]), times[2:])
    assert (
        main(
            [
                "slam",
                "--bag",
                str(bag),
                "--odometry",
                str(tmp_path / "late.txt"),
                "--loops",
                "none",
                "--out",
                str(tmp_path / "late"),
                "--quiet",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert f"late.txt: covers t = {times[2]:.4f}" in err and "but scan 0 at t = 1700000000.0 s lies outside it" in err


# ---------------------------------------------------------------------- what read_bag_poses checks
@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3"])
def test_poses_are_sorted_normalized_and_repeats_dropped(tmp_path, kind):
    stamps = START_NS + np.array([0, 40, 80, 80, 120, 160]) * 10**6
    poses = steady_motion(stamps / 1e9)
    quaternions = [None] * 6
    quaternions[1] = 3.0 * Rotation.from_matrix(poses[1][:3, :3]).as_quat()  # unnormalized, same rotation
    quaternions[3] = -Rotation.from_matrix(poses[3][:3, :3]).as_quat()  # the repeat, as the other quaternion sign
    bag = write_odometry_bag(
        _bag(tmp_path, kind),
        kind,
        [TINY_CLOUD],
        poses,
        stamps,
        POSE_STAMPED,
        quaternions,
        pose_order=[4, 0, 2, 3, 1, 5],
    )
    msgtype, times, read = read_bag_poses(bag, "/odom")
    assert msgtype == POSE_STAMPED
    np.testing.assert_allclose(times, stamps[[0, 1, 2, 4, 5]] / 1e9, rtol=0, atol=1e-6)
    np.testing.assert_allclose(read, poses[[0, 1, 2, 4, 5]], atol=1e-12)


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3"])
@pytest.mark.parametrize(
    "damage, problem",
    [
        ({"position": (2, [np.nan, 0, 0])}, r"/odom message 2: pose contains NaN or Inf"),
        ({"quaternion": (1, [0, 0, 0, 0])}, r"/odom message 1: orientation quaternion has norm 0, not a rotation"),
        ({"quaternion": (3, [0, 0, np.inf, 1])}, r"/odom message 3: pose contains NaN or Inf"),
        ({"stamp": (3, 1)}, r"/odom messages 1 and 3: the same stamp t = 1700000000.04 s with different poses"),
    ],
)
def test_bad_odometry_messages_name_the_bag_topic_and_message(tmp_path, kind, damage, problem):
    stamps = START_NS + np.arange(5) * 40 * 10**6
    poses = steady_motion(stamps / 1e9)
    quaternions = [None] * 5
    for what, (index, value) in damage.items():
        if what == "position":
            poses[index][:3, 3] = value
        elif what == "quaternion":
            quaternions[index] = value
        else:
            stamps[index] = stamps[value]
    bag = write_odometry_bag(_bag(tmp_path, kind), kind, [TINY_CLOUD], poses, stamps, ODOMETRY, quaternions)
    with pytest.raises(ScanReadError, match="^" + str(bag) + ": " + problem):
        read_bag_poses(bag, "/odom")


def test_odometry_topic_of_another_type_lists_the_bags_topics(tmp_path):
    bag = write_odometry_bag(tmp_path / "run.bag", "ros1", [TINY_CLOUD], [], [])
    with pytest.raises(
        BagTopicError,
        match=r"topic '/points' carries sensor_msgs/msg/PointCloud2, not "
        r"nav_msgs/msg/Odometry or geometry_msgs/msg/PoseStamped; topics in this "
        r"bag: /odom \(nav_msgs/msg/Odometry\), /points \(sensor_msgs",
    ):
        read_bag_poses(bag, "/points")
    with pytest.raises(BagTopicError, match=r"no topic '/odometry'; topics in this bag: /odom"):
        read_bag_poses(bag, "/odometry")
    with pytest.raises(ScanReadError, match=r"/odom: no messages"):
        read_bag_poses(bag, "/odom")


def test_corrupt_odometry_message_is_a_read_error(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    stamps = START_NS + np.arange(3) * 40 * 10**6
    poses = steady_motion(stamps / 1e9)
    bag = write_odometry_bag(tmp_path / "run.bag", "ros1", [TINY_CLOUD], poses, stamps)
    store = get_typestore(Stores.ROS1_NOETIC)
    raw = bytes(store.serialize_ros1(_pose_message(store.types, ODOMETRY, poses[1], int(stamps[1]), True), ODOMETRY))
    assert bag.read_bytes().count(raw) == 1
    broken = raw[:12] + b"\xff" * 4 + raw[16:]  # the header's frame_id claims 4 GB
    bag.write_bytes(bag.read_bytes().replace(raw, broken))
    with pytest.raises(ScanReadError, match=rf"^{bag}: /odom message 1: corrupt \("):
        read_bag_poses(bag, "/odom")


# ---------------------------------------------------------------------- the odometry's span, and the CLI's checks
def test_scans_beyond_the_odometry_topic_stop_with_the_outputs_so_far(tmp_path, capsys):
    from findernet.cli import main

    stamps = START_NS + np.arange(0, 800, 50) * 10**6  # 20 Hz, to t0 + 0.75 s: scans 8-11 have none
    bag = write_odometry_bag(tmp_path / "run.bag", "ros1", [TINY_CLOUD] * 12, steady_motion(stamps / 1e9), stamps)
    source = open_source(bag=bag, topic="/points")
    odometry = make_odometry("kiss", source, odometry_topic="/odom")
    with pytest.raises(
        SlamError,
        match=rf"^{bag}: /odom: covers t = 1700000000.0 .. 1700000000.75 s, but scan 0 "
        r"at t = 1699999999.9 s lies outside it",
    ):
        odometry.step(None, 1_699_999_999.9)
    out = tmp_path / "out"
    assert (
        main(["slam", "--bag", str(bag), "--odometry-topic", "/odom", "--loops", "none", "--out", str(out), "--quiet"])
        == 2
    )
    err = capsys.readouterr().err
    assert f"SLAM stopped: SlamError: {bag}: /odom: covers t = " in err
    assert "but scan 8 at t = 1700000000.8 s lies outside it; outputs of the first 8 scans written" in err
    assert json.loads((out / "report.json").read_text())["frames"] == 8


def test_cli_odometry_topic_needs_a_bag_and_no_other_odometry(tmp_path, capsys):
    from findernet.cli import main
    from test_slam import rectangle_drive, sequence_folder

    seq = sequence_folder(tmp_path / "seq", rectangle_drive(0.1), times=True)
    assert main(["slam", "--sequence", str(seq), "--odometry-topic", "/odom", "--out", str(tmp_path / "a")]) == 2
    assert capsys.readouterr().err == (
        "findernet: error: --odometry-topic needs --bag: the odometry is read from the scans' bag\n"
    )
    bag = write_odometry_bag(tmp_path / "run.bag", "ros1", [TINY_CLOUD], [], [])
    write_tum_trajectory(tmp_path / "lio.txt", np.stack([np.eye(4)] * 2), np.array([0.0, 1.0]))
    assert (
        main(
            [
                "slam",
                "--bag",
                str(bag),
                "--odometry-topic",
                "/odom",
                "--odometry",
                str(tmp_path / "lio.txt"),
                "--out",
                str(tmp_path / "b"),
            ]
        )
        == 2
    )
    assert "--odometry-topic and --odometry both give the odometry: choose one" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="give a bag"):
        make_odometry("kiss", open_source(sequence=seq), odometry_topic="/odom")
