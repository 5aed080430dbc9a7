"""sensor_msgs/PointCloud2 scans from ROS1 ``.bag`` files and ROS2 bags (sqlite3 / mcap) via rosbags.

``read_bag_scans(path, topic)`` yields ``(timestamp_s, points N x 4 float32)`` in recording order, the
timestamp taken from the message header (the bag's receive time when the header stamp is zero).
Fields x, y, z are required; intensity is read when present, else 0. Points with a NaN coordinate
(organised clouds mark missing returns that way) are dropped.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from findernet.errors import BagTopicError, ScanReadError

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
# sensor_msgs/PointField datatype codes -> numpy scalar types
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def _bag_path(path: Path) -> Path:
    """A ROS2 bag is a folder; accept the storage file inside it as well."""
    if path.is_file() and path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


def _open_reader(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.highlevel.anyreader import AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise ScanReadError(path, "bag does not exist")
    default = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    try:
        reader = AnyReader([_bag_path(path)], default_typestore=default)
        reader.open()
    except (AnyReaderError, FileNotFoundError, ValueError, KeyError, OSError) as exc:
        raise ScanReadError(path, f"not a readable ROS1 .bag or ROS2 bag ({type(exc).__name__}: {exc})") from exc
    return reader


def bag_topics(path) -> dict[str, str]:
    """Every topic of a bag with its message type (ROS2 spelling, e.g. sensor_msgs/msg/PointCloud2)."""
    path = Path(path)
    reader = _open_reader(path)
    try:
        return {name: info.msgtype or "?" for name, info in reader.topics.items()}
    finally:
        reader.close()


def count_bag_scans(path, topic: str) -> int:
    """How many messages the PointCloud2 ``topic`` holds (validates the topic like read_bag_scans)."""
    path = Path(path)
    reader = _open_reader(path)
    try:
        return sum(c.msgcount for c in _pointcloud_connections(reader, path, topic))
    finally:
        reader.close()


def read_bag_scans(path, topic: str) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(timestamp seconds, N x 4 float32)`` for every PointCloud2 message on ``topic``."""
    path = Path(path)
    reader = _open_reader(path)
    try:
        connections = _pointcloud_connections(reader, path, topic)
        for connection, bag_time_ns, raw in reader.messages(connections=connections):
            message = reader.deserialize(raw, connection.msgtype)
            stamp = message.header.stamp
            stamp_ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
            yield (stamp_ns or bag_time_ns) * 1e-9, pointcloud2_to_array(message, f"{path}:{topic}")
    finally:
        reader.close()


def _pointcloud_connections(reader, path: Path, topic: str):
    topics = reader.topics
    clouds = sorted(name for name, info in topics.items() if info.msgtype == POINTCLOUD2)
    if topic not in topics:
        raise BagTopicError(path, f"no topic {topic!r}; PointCloud2 topics in this bag: {clouds or 'none'}")
    msgtype = topics[topic].msgtype
    if msgtype != POINTCLOUD2:
        raise BagTopicError(path, f"topic {topic!r} carries {msgtype}, not {POINTCLOUD2}; "
                                  f"PointCloud2 topics in this bag: {clouds or 'none'}")
    return [c for c in reader.connections if c.topic == topic]


def pointcloud2_to_array(message, source: str = "PointCloud2") -> np.ndarray:
    """Decode a deserialised PointCloud2 into N x 4 float32 (x, y, z, intensity)."""
    fields = {f.name: f for f in message.fields}
    missing = [name for name in ("x", "y", "z") if name not in fields]
    if missing:
        raise ScanReadError(source, f"PointCloud2 lacks field(s) {missing}; has {sorted(fields)}")
    endian = ">" if message.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name in ("x", "y", "z", "intensity"):
        if name not in fields:
            continue
        field = fields[name]
        if field.datatype not in _FIELD_TYPES:
            raise ScanReadError(source, f"PointCloud2 field {name!r} has unknown datatype {field.datatype}")
        names.append(name)
        formats.append(endian + _FIELD_TYPES[field.datatype])
        offsets.append(field.offset)
    point_step = int(message.point_step)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    width, height, row_step = int(message.width), int(message.height), int(message.row_step)
    data = np.asarray(message.data, dtype=np.uint8)
    if point_step <= 0 or row_step < width * point_step or len(data) < height * row_step:
        raise ScanReadError(source, f"PointCloud2 of {width} x {height} points, point_step {point_step}, "
                                    f"row_step {row_step} does not fit its {len(data)} data bytes")
    rows = data[: height * row_step].reshape(height, row_step)[:, : width * point_step]
    structured = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    points = np.zeros((len(structured), 4), dtype=np.float32)
    for column, name in enumerate(("x", "y", "z", "intensity")):
        if name in names:
            points[:, column] = structured[name]
    return points[np.all(np.isfinite(points[:, :3]), axis=1)]
