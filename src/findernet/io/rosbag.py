"""sensor_msgs/PointCloud2 scans from ROS1 ``.bag`` files and ROS2 bags (sqlite3 / mcap) via rosbags.

``read_bag_scans(path, topic)`` yields ``(timestamp_s, points N x 4 float32)`` in recording order, the
timestamp taken from the message header (the bag's receive time when the header stamp is zero).
Fields x, y, z are required; intensity is read when present, else 0; each must be a single value
(count 1) inside the point. Points with a NaN or Inf value (organized clouds mark missing returns
that way) are dropped. A bag that cannot be read, a message that does not deserialize and a cloud
whose layout does not fit its data are ScanReadErrors naming the bag, the topic and the message index.

``read_bag_poses(path, topic)`` reads a robot's own odometry from the same bag (nav_msgs/Odometry or
geometry_msgs/PoseStamped), sorted by stamp, so loops can be closed on it with the scans matched by time.

``read_bag_gravity(path, topic)`` reads an IMU's up direction (sensor_msgs/Imu) in the LiDAR frame, to level each
scan on a ground plane that agrees with it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from itertools import count
from pathlib import Path

import numpy as np

from findernet.errors import BagTopicError, FinderNetError, ScanReadError
from findernet.geometry import poses_from_quaternions
from findernet.io.imu import StampedGravity

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"  # the pose is message.pose.pose
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"  # the pose is message.pose
POSE_TYPES = (ODOMETRY, POSE_STAMPED)
IMU = "sensor_msgs/msg/Imu"
GRAVITY_SOURCES = ("auto", "orientation", "acceleration")  # what of an Imu message gives the up direction
MIN_QUATERNION_NORM = 1e-6  # below this an orientation is unset (all zeros), not a rotation to normalize
# sensor_msgs/PointField datatype codes -> numpy scalar types
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_COLUMNS = ("x", "y", "z", "intensity")


def _bag_path(path: Path) -> Path:
    """A ROS2 bag is a folder; accept the storage file inside it as well."""
    if path.is_file() and path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


@contextmanager
def _bag_errors(path: Path, where: str):
    """Report whatever rosbags or its storage (sqlite3, mcap, bz2, lz4, yaml) raises on a corrupt bag as a
    ScanReadError: each has its own exception types, and a damaged bag must not end in a traceback."""
    try:
        yield
    except FinderNetError:
        raise
    except Exception as exc:
        raise ScanReadError(path, f"{where} ({type(exc).__name__}: {exc})") from exc


@contextmanager
def _open_bag(path: Path):
    """An open rosbags AnyReader on a ROS1 ``.bag`` or a ROS2 bag, closed on exit."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise ScanReadError(path, "bag does not exist")
    default = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    with _bag_errors(path, "not a readable ROS1 .bag or ROS2 bag"):
        reader = AnyReader([_bag_path(path)], default_typestore=default)
        reader.open()
    try:
        yield reader
    finally:
        with _bag_errors(path, "closing the bag"):
            reader.close()


def bag_topics(path) -> dict[str, str]:
    """Every topic of a bag with its message type (ROS2 spelling, e.g. sensor_msgs/msg/PointCloud2)."""
    path = Path(path)
    with _open_bag(path) as reader, _bag_errors(path, "reading the topics"):
        return _topic_types(reader)


def _topic_types(reader) -> dict[str, str]:
    return {name: info.msgtype or "?" for name, info in reader.topics.items()}


def count_bag_scans(path, topic: str) -> int:
    """How many messages the PointCloud2 ``topic`` holds (validates the topic like read_bag_scans)."""
    path = Path(path)
    with _open_bag(path) as reader:
        return sum(c.msgcount for c in _pointcloud_connections(reader, path, topic))


def read_bag_scans(path, topic: str, yield_errors: bool = False) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(timestamp seconds, N x 4 float32)`` for every PointCloud2 message on ``topic``.

    ``yield_errors``: a message that cannot be decoded is yielded as ``(bag time, its ScanReadError)`` and
    reading goes on; a bag whose storage fails still raises.
    """
    path = Path(path)
    with _open_bag(path) as reader:
        connections = _pointcloud_connections(reader, path, topic)
        for where, connection, bag_time_ns, raw in _numbered_messages(reader, path, topic, connections):
            try:
                with _bag_errors(path, f"{where}: corrupt"):
                    message = reader.deserialize(raw, connection.msgtype)
                    stamp = _stamp_seconds(message, bag_time_ns)
                    points = pointcloud2_to_array(message, f"{path}: {where}")
            except ScanReadError as exc:
                if not yield_errors:
                    raise
                yield _seconds(bag_time_ns), exc
                continue
            yield stamp, points


def _numbered_messages(reader, path: Path, topic: str, connections):
    """``(where, connection, bag time ns, raw bytes)`` of each message on ``connections``; a storage failure
    is a ScanReadError naming the message (``where``: "<topic> message <index>")."""
    messages = reader.messages(connections=connections)
    for index in count():
        where = f"{topic} message {index}"
        with _bag_errors(path, f"{where}: corrupt"):
            item = next(messages, None)
        if item is None:
            return
        yield (where, *item)


def _stamp_seconds(message, bag_time_ns: int) -> float:
    """The header stamp in seconds, or the bag's record time when the header's is zero (unset)."""
    stamp_ns = int(message.header.stamp.sec) * 1_000_000_000 + int(message.header.stamp.nanosec)
    return _seconds(stamp_ns or bag_time_ns)


def _seconds(nanoseconds: int) -> float:
    """A stamp in seconds, the double nearest to it: whole seconds and the rest apart, as 1.7e18 ns is not exact
    as a double (``ns * 1e-9`` reads t0 + 0.75 s as t0 + 0.7500002 s)."""
    seconds, rest = divmod(int(nanoseconds), 1_000_000_000)
    return seconds + rest / 1e9


def _pointcloud_connections(reader, path: Path, topic: str):
    def clouds(topics: dict[str, str]) -> str:
        return f"PointCloud2 topics in this bag: {sorted(n for n, t in topics.items() if t == POINTCLOUD2) or 'none'}"

    return _topic_connections(reader, path, topic, (POINTCLOUD2,), clouds)


def _every_topic(topics: dict[str, str]) -> str:
    return "topics in this bag: " + (
        ", ".join(f"{name} ({msgtype})" for name, msgtype in sorted(topics.items())) or "none"
    )


def _topic_connections(reader, path: Path, topic: str, msgtypes: tuple[str, ...], listing):
    """The connections of ``topic``, or a BagTopicError when it is missing or carries none of ``msgtypes``;
    ``listing(topics)`` says what the bag does hold."""
    with _bag_errors(path, "reading the topics"):
        topics = _topic_types(reader)
        connections = [c for c in reader.connections if c.topic == topic]
    if topic not in topics:
        raise BagTopicError(path, f"no topic {topic!r}; {listing(topics)}")
    if topics[topic] not in msgtypes:
        raise BagTopicError(
            path, f"topic {topic!r} carries {topics[topic]}, not {' or '.join(msgtypes)}; {listing(topics)}"
        )
    return connections


def read_bag_poses(path, topic: str) -> tuple[str, np.ndarray, np.ndarray]:
    """``(message type, stamps in seconds, K x 4 x 4 poses)`` of an Odometry (``pose.pose``) or PoseStamped
    (``pose``) topic, sorted by stamp: a robot's own odometry, to be matched to the scans by time.

    Stamps are taken as read_bag_scans takes them (header, else bag time). Each pose must be finite with a
    non-zero quaternion, which is normalized (messages carry rounding); recording order need not be stamp
    order, so messages are sorted; a stamp repeated with the same pose is dropped, with another pose it is
    an error (which one is right cannot be told). Errors are ScanReadErrors naming the bag, topic and
    message index; a topic of another type is a BagTopicError listing the bag's topics with their types.
    """
    path = Path(path)
    stamps, rows = [], []
    with _open_bag(path) as reader:
        connections = _topic_connections(reader, path, topic, POSE_TYPES, _every_topic)
        for where, connection, bag_time_ns, raw in _numbered_messages(reader, path, topic, connections):
            with _bag_errors(path, f"{where}: corrupt"):
                msgtype = connection.msgtype
                message = reader.deserialize(raw, msgtype)
                stamp = _stamp_seconds(message, bag_time_ns)
                pose = message.pose.pose if msgtype == ODOMETRY else message.pose
                position, orientation = pose.position, pose.orientation
                row = np.array(
                    [position.x, position.y, position.z, orientation.x, orientation.y, orientation.z, orientation.w],
                    dtype=np.float64,
                )
            if not np.isfinite(row).all():
                raise ScanReadError(path, f"{where}: pose contains NaN or Inf")
            norm = float(np.linalg.norm(row[3:]))  # any other norm is normalized (poses_from_quaternions)
            if norm < MIN_QUATERNION_NORM:
                raise ScanReadError(path, f"{where}: orientation quaternion has norm {norm:.3g}, not a rotation")
            stamps.append(stamp)
            rows.append(row)
    if not rows:
        raise ScanReadError(path, f"{topic}: no messages")
    order = np.argsort(stamps, kind="stable")
    stamps, rows = np.asarray(stamps)[order], np.stack(rows)[order]
    poses = poses_from_quaternions(rows)
    repeated = np.flatnonzero(np.diff(stamps) == 0)
    conflicting = repeated[np.abs(poses[repeated + 1] - poses[repeated]).max(axis=(1, 2)) > 1e-9]
    if conflicting.size:
        first, second = sorted(order[conflicting[0] : conflicting[0] + 2])
        raise ScanReadError(
            path,
            f"{topic} messages {first} and {second}: the same stamp t = "
            f"{float(stamps[conflicting[0]])!r} s with different poses",
        )
    keep = np.setdiff1d(np.arange(len(stamps)), repeated + 1)
    return msgtype, stamps[keep], poses[keep]


def read_bag_gravity(path, topic: str, source: str = "auto", imu_to_lidar=None) -> tuple[StampedGravity, dict]:
    """``(the up direction over time in the LiDAR frame, what was read)`` from a sensor_msgs/Imu topic; the dict
    holds ``topic``, ``source`` (the one used), ``messages`` and ``imu_to_lidar`` (3 x 3, as lists) for reports.

    ``orientation``: the attitude filter's estimate (REP-145: rotation into a world frame with z up), up = R^T e_z;
    right on any platform. ``acceleration``: the accelerometer (REP-145: +g upward at rest), right at rest, on a
    car or a walking sensor, wrong in flight (a multirotor's accelerometer feels its thrust, not gravity).
    ``auto``: orientation when the first message carries one (orientation_covariance[0] != -1, a non-zero
    quaternion), else acceleration. ``imu_to_lidar``: the 3 x 3 rotation taking IMU-frame vectors into the LiDAR
    frame (default identity). A message without the chosen quantity, or with NaN / Inf or a zero vector, is a
    ScanReadError naming the bag, topic and message index; a topic of another type is a BagTopicError.
    """
    if source not in GRAVITY_SOURCES:
        raise ValueError(f"source must be one of {GRAVITY_SOURCES}, got {source!r}")
    path = Path(path)
    rotation = np.eye(3) if imu_to_lidar is None else np.asarray(imu_to_lidar, dtype=np.float64)
    stamps, vectors = [], []  # per message its quaternion (orientation) or acceleration
    with _open_bag(path) as reader:
        connections = _topic_connections(reader, path, topic, (IMU,), _every_topic)
        for where, connection, bag_time_ns, raw in _numbered_messages(reader, path, topic, connections):
            with _bag_errors(path, f"{where}: corrupt"):
                message = reader.deserialize(raw, connection.msgtype)
                stamp = _stamp_seconds(message, bag_time_ns)
                q, a = message.orientation, message.linear_acceleration
                quaternion = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
                acceleration = np.array([a.x, a.y, a.z], dtype=np.float64)
                has_orientation = float(message.orientation_covariance[0]) != -1.0
            has_orientation &= bool(np.isfinite(quaternion).all() and np.linalg.norm(quaternion) >= MIN_QUATERNION_NORM)
            if source == "auto":
                source = "orientation" if has_orientation else "acceleration"
            if source == "orientation" and not has_orientation:
                raise ScanReadError(
                    path, f"{where}: no orientation (covariance[0] = -1, or a zero or non-finite quaternion)"
                )
            if source == "acceleration" and not (
                np.isfinite(acceleration).all() and np.linalg.norm(acceleration) >= 1e-6
            ):
                raise ScanReadError(path, f"{where}: acceleration is not a finite, non-zero vector")
            stamps.append(stamp)
            vectors.append(quaternion if source == "orientation" else acceleration)
    if not vectors:
        raise ScanReadError(path, f"{topic}: no messages")
    vectors = np.stack(vectors)
    if source == "orientation":  # up = R^T e_z, the third row of each rotation: one scipy call for every message
        ups = poses_from_quaternions(np.c_[np.zeros((len(vectors), 3)), vectors])[:, 2, :3]
    else:
        ups = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    order = np.argsort(stamps, kind="stable")
    info = {"topic": topic, "source": source, "messages": len(ups), "imu_to_lidar": rotation.tolist()}
    return StampedGravity(np.asarray(stamps)[order], (ups @ rotation.T)[order]), info


def _point_fields(message, source: str) -> list[tuple[str, str, int]]:
    """(name, numpy format, offset) of x, y, z (and intensity), each checked to lie inside point_step."""
    fields: dict[str, object] = {}
    for field in message.fields:
        if field.name in _COLUMNS and field.name in fields:
            raise ScanReadError(source, f"PointCloud2 has field {field.name!r} twice")
        fields.setdefault(field.name, field)
    missing = [name for name in _COLUMNS[:3] if name not in fields]
    if missing:
        raise ScanReadError(source, f"PointCloud2 lacks field(s) {missing}; has {sorted(fields)}")
    endian = ">" if message.is_bigendian else "<"
    layout = []
    for name in (n for n in _COLUMNS if n in fields):
        field = fields[name]
        if field.datatype not in _FIELD_TYPES:
            raise ScanReadError(source, f"PointCloud2 field {name!r} has unknown datatype {field.datatype}")
        if field.count != 1:
            raise ScanReadError(source, f"PointCloud2 field {name!r} has count {field.count}, expected 1")
        size = np.dtype(_FIELD_TYPES[field.datatype]).itemsize
        if field.offset + size > message.point_step:
            raise ScanReadError(
                source,
                f"PointCloud2 field {name!r} at offset {field.offset} ({size} bytes) "
                f"ends beyond point_step {message.point_step}",
            )
        layout.append((name, endian + _FIELD_TYPES[field.datatype], int(field.offset)))
    return layout


def pointcloud2_to_array(message, source: str = "PointCloud2") -> np.ndarray:
    """Decode a deserialized PointCloud2 into N x 4 float32 (x, y, z, intensity).

    The layout is checked before any byte is read: every used field inside ``point_step``, a row of
    ``width`` points inside ``row_step``, ``height`` rows inside ``data``; a violation is a ScanReadError.
    """
    layout = _point_fields(message, source)
    width, height = int(message.width), int(message.height)
    point_step, row_step = int(message.point_step), int(message.row_step)
    data = np.asarray(message.data, dtype=np.uint8)
    if row_step < width * point_step or len(data) < height * row_step:
        raise ScanReadError(
            source,
            f"PointCloud2 of {width} x {height} points, point_step {point_step}, "
            f"row_step {row_step} does not fit its {len(data)} data bytes",
        )
    if width * height == 0:
        return np.zeros((0, 4), np.float32)
    names, formats, offsets = zip(*layout, strict=True)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    rows = data[: height * row_step].reshape(height, row_step)[:, : width * point_step]
    structured = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    points = np.zeros((len(structured), 4), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # float64 values beyond float32 become Inf, dropped below
        for column, name in enumerate(_COLUMNS):
            if name in names:
                points[:, column] = structured[name]
    return points[np.isfinite(points).all(axis=1)]
