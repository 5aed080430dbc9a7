"""sensor_msgs/PointCloud2 scans from ROS1 ``.bag`` files and ROS2 bags (sqlite3 / mcap) via rosbags.

``read_bag_scans(path, topic)`` yields ``(timestamp_s, points N x 4 float32)`` in recording order, the
timestamp taken from the message header (the bag's receive time when the header stamp is zero).
Fields x, y, z are required; intensity is read when present, else 0; each must be a single value
(count 1) inside the point. Points with a NaN or Inf value (organised clouds mark missing returns
that way) are dropped. A bag that cannot be read, a message that does not deserialise and a cloud
whose layout does not fit its data are ScanReadErrors naming the bag, the topic and the message index.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from itertools import count
from pathlib import Path

import numpy as np

from findernet.errors import BagTopicError, FinderNetError, ScanReadError

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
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
        messages = reader.messages(connections=_pointcloud_connections(reader, path, topic))
        for index in count():
            where = f"{topic} message {index}"
            with _bag_errors(path, f"{where}: corrupt"):
                item = next(messages, None)
            if item is None:
                return
            connection, bag_time_ns, raw = item
            try:
                with _bag_errors(path, f"{where}: corrupt"):
                    message = reader.deserialize(raw, connection.msgtype)
                    stamp_ns = int(message.header.stamp.sec) * 1_000_000_000 + int(message.header.stamp.nanosec)
                    points = pointcloud2_to_array(message, f"{path}: {where}")
            except ScanReadError as exc:
                if not yield_errors:
                    raise
                yield bag_time_ns * 1e-9, exc
                continue
            yield (stamp_ns or bag_time_ns) * 1e-9, points


def _pointcloud_connections(reader, path: Path, topic: str):
    with _bag_errors(path, "reading the topics"):
        topics = reader.topics
        connections = [c for c in reader.connections if c.topic == topic]
    clouds = sorted(name for name, info in topics.items() if info.msgtype == POINTCLOUD2)
    if topic not in topics:
        raise BagTopicError(path, f"no topic {topic!r}; PointCloud2 topics in this bag: {clouds or 'none'}")
    msgtype = topics[topic].msgtype
    if msgtype != POINTCLOUD2:
        raise BagTopicError(path, f"topic {topic!r} carries {msgtype}, not {POINTCLOUD2}; "
                                  f"PointCloud2 topics in this bag: {clouds or 'none'}")
    return connections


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
            raise ScanReadError(source, f"PointCloud2 field {name!r} at offset {field.offset} ({size} bytes) "
                                        f"ends beyond point_step {message.point_step}")
        layout.append((name, endian + _FIELD_TYPES[field.datatype], int(field.offset)))
    return layout


def pointcloud2_to_array(message, source: str = "PointCloud2") -> np.ndarray:
    """Decode a deserialised PointCloud2 into N x 4 float32 (x, y, z, intensity).

    The layout is checked before any byte is read: every used field inside ``point_step``, a row of
    ``width`` points inside ``row_step``, ``height`` rows inside ``data``; a violation is a ScanReadError.
    """
    layout = _point_fields(message, source)
    width, height = int(message.width), int(message.height)
    point_step, row_step = int(message.point_step), int(message.row_step)
    data = np.asarray(message.data, dtype=np.uint8)
    if row_step < width * point_step or len(data) < height * row_step:
        raise ScanReadError(source, f"PointCloud2 of {width} x {height} points, point_step {point_step}, "
                                    f"row_step {row_step} does not fit its {len(data)} data bytes")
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
