"""ROS bag input: PointCloud2 from ROS1 .bag and ROS2 (sqlite3, mcap) bags written here with rosbags, and fuzzed."""

import os
import shutil
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from findernet.errors import BagTopicError, FinderNetError, ScanReadError
from findernet.geometry import rpy_matrix, se3
from findernet.io.kitti import write_kitti_bin
from findernet.io.rosbag import bag_topics, count_bag_scans, pointcloud2_to_array, read_bag_scans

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
    pillars = [
        np.column_stack([cx + 0.4 * np.cos(a), cy + 0.4 * np.sin(a), rng.uniform(0, 3, 300)])
        for cx, cy in rng.uniform([-20, -8], [35, 10], (15, 2))
        for a in [rng.uniform(0, 6.3, 300)]
    ]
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
    header = (
        header_type(seq=0, stamp=stamp, frame_id="velodyne") if ros1 else header_type(stamp=stamp, frame_id="velodyne")
    )
    return types["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=1,
        width=len(points),
        fields=fields,
        is_bigendian=False,
        point_step=step,
        row_step=step * len(points),
        data=data.reshape(-1),
        is_dense=True,
    )


def write_bag(path, kind: str, scans, topic: str = "/points", extra_string_topic: str | None = None):
    """Write scans as PointCloud2 (10 Hz) into a ROS1 .bag (``ros1``, ``ros1-lz4``) or a ROS2 bag; returns its path."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind.startswith("ros1")
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = store.types
    cloud_type = "sensor_msgs/msg/PointCloud2"
    if ros1:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), store.serialize_ros1
        if kind == "ros1-lz4":
            writer.set_compression(Writer.CompressionFormat.LZ4)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "ros2-mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), store.serialize_cdr
    with writer:
        cloud = writer.add_connection(topic, cloud_type, typestore=store)
        text = None
        if extra_string_topic:
            text = writer.add_connection(extra_string_topic, "std_msgs/msg/String", typestore=store)
        for k, points in enumerate(scans):
            stamp = 1_700_000_000 * 10**9 + k * 100_000_000
            writer.write(cloud, stamp, serialize(_cloud_message(types, points, stamp, ros1), cloud_type))
            if text is not None:
                writer.write(
                    text, stamp, serialize(types["std_msgs/msg/String"](data=f"scan {k}"), "std_msgs/msg/String")
                )
    return path


def _bag_path(tmp_path, kind):
    return tmp_path / ("run.bag" if kind.startswith("ros1") else f"run_{kind}")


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
    from findernet.apps.slam import run
    from findernet.slam import open_source

    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    for k, points in enumerate(scans):
        write_kitti_bin(seq / "velodyne" / f"{k:06d}.bin", points)
    bag = write_bag(_bag_path(tmp_path, kind), kind, scans)
    runs = []
    for number, source in enumerate((open_source(sequence=seq), open_source(bag=bag, topic="/points"))):
        outcome = run(source=source, out=tmp_path / f"out{number}", odometry="kiss", loops="none", progress=False)
        runs.append(outcome.slam)
        assert outcome.report["frames"] == len(scans)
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
    assert (
        main(
            ["slam", "--bag", str(bag), "--topic", "/lidar", "--loops", "none", "--out", str(tmp_path / "o"), "--quiet"]
        )
        == 2
    )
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


def _set(message, **changes):
    for key, value in changes.items():
        setattr(message, key, value)


def _set_field(message, name, **changes):
    _set(next(f for f in message.fields if f.name == name), **changes)


@pytest.mark.parametrize(
    ("damage", "problem"),
    [
        (
            lambda m: _set_field(m, "intensity", offset=13),
            r"field 'intensity' at offset 13 \(4 bytes\) ends beyond "
            r"point_step 16",
        ),
        (lambda m: _set(m, point_step=14), r"field 'intensity' at offset 12 \(4 bytes\) ends beyond point_step 14"),
        (lambda m: _set_field(m, "intensity", datatype=8), r"field 'intensity' at offset 12 \(8 bytes\) ends beyond"),
        (lambda m: _set_field(m, "y", datatype=9), r"field 'y' has unknown datatype 9"),
        (lambda m: _set_field(m, "z", count=3), r"field 'z' has count 3, expected 1"),
        (lambda m: _set_field(m, "z", count=0), r"field 'z' has count 0, expected 1"),
        (lambda m: _set(m, fields=[*m.fields, m.fields[0]]), r"has field 'x' twice"),
        (lambda m: _set(m, row_step=47), r"of 3 x 1 points, point_step 16, row_step 47 does not fit its 48 data bytes"),
        (lambda m: _set(m, data=m.data[:-1]), r"of 3 x 1 points, point_step 16, row_step 48 does not fit its 47 data"),
        (lambda m: _set(m, height=2), r"of 3 x 2 points, point_step 16, row_step 48 does not fit its 48 data bytes"),
    ],
)
def test_pointcloud2_layout_errors(damage, problem):
    from rosbags.typesys import Stores, get_typestore

    message = _cloud_message(get_typestore(Stores.ROS2_HUMBLE).types, np.ones((3, 4), np.float32), 0, ros1=False)
    damage(message)
    with pytest.raises(ScanReadError, match=r"^cloud: PointCloud2 " + problem):
        pointcloud2_to_array(message, "cloud")


def test_pointcloud2_big_endian_mixed_types_and_non_finite_values():
    from rosbags.typesys import Stores, get_typestore

    types = get_typestore(Stores.ROS1_NOETIC).types
    record = np.dtype(
        {
            "names": ["z", "x", "y", "intensity"],
            "formats": [">f8", ">i2", ">u1", ">f4"],
            "offsets": [0, 8, 11, 12],
            "itemsize": 17,
        }
    )
    values = np.zeros(3, record)
    values["x"], values["y"], values["z"], values["intensity"] = [-3, 7, 1], [200, 0, 5], [1e300, 2.5, -1], 0.5
    values["intensity"][2] = np.nan
    message = _cloud_message(types, np.zeros((1, 4), np.float32), 0, ros1=True)
    fields = [
        types["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1)
        for n, o, d in (("z", 0, 8), ("x", 8, 3), ("y", 11, 2), ("intensity", 12, 7))
    ]
    _set(
        message,
        is_bigendian=True,
        width=3,
        point_step=17,
        row_step=51,
        fields=fields,
        data=np.frombuffer(values.tobytes(), np.uint8),
    )
    np.testing.assert_array_equal(pointcloud2_to_array(message), [[7, 0, 2.5, 0.5]])  # 1e300 and NaN rows dropped


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3"])
def test_bad_message_in_a_bag_names_the_bag_topic_and_index(tmp_path, kind):
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    bag = write_bag(_bag_path(tmp_path, kind), kind, TINY)
    storage = bag if ros1 else next(bag.glob("*.db3"))
    stamp = 1_700_000_000 * 10**9 + 100_000_000
    message = _cloud_message(store.types, TINY[1], stamp, ros1)
    raw = bytes(serialize(message, "sensor_msgs/msg/PointCloud2"))
    message.point_step = 15  # same length when serialized: patch the second cloud in place
    patched = bytes(serialize(message, "sensor_msgs/msg/PointCloud2"))
    storage.write_bytes(storage.read_bytes().replace(raw, patched))
    scans = read_bag_scans(bag, "/points")
    np.testing.assert_array_equal(next(scans)[1], TINY[0])
    with pytest.raises(ScanReadError, match=rf"^{bag}: /points message 1: PointCloud2 field 'intensity' at offset 12"):
        next(scans)
    read = list(read_bag_scans(bag, "/points", yield_errors=True))  # what slam skips, reading on to the end
    assert len(read) == len(TINY) and isinstance(read[1][1], ScanReadError)
    np.testing.assert_array_equal(read[0][1], TINY[0])
    length = len(raw) - len(message.data) - 5  # the data array's length prefix, before the data and is_dense
    storage.write_bytes(storage.read_bytes().replace(patched, raw[:length] + b"\xff" * 4 + raw[length + 4 :]))
    with pytest.raises(ScanReadError, match=rf"^{bag}: /points message 1: corrupt \("):
        list(read_bag_scans(bag, "/points"))


def test_ros2_storage_file_inside_the_bag_folder_is_accepted(tmp_path, scans):
    bag = write_bag(_bag_path(tmp_path, "ros2-mcap"), "ros2-mcap", scans[:3])
    storage = next(bag.glob("*.mcap"))
    assert len(list(read_bag_scans(storage, "/points"))) == 3


# ---------------------------------------------------------------------------------------------- fuzzing
# Damaged bags and PointCloud2 layouts: each case reads correctly or raises a findernet error naming the bag.
# FINDERNET_BAG_FUZZ_EXAMPLES (default 250) damaged bags per kind and twice that many PointCloud2 layouts:
# 1,000 bags (ROS1 plain and lz4, ROS2 sqlite3 and mcap) and 500 layouts, about 35 s on two cores;
# ``--run-slow`` runs ten times as many (``-k long``, about 6 minutes).
BAG_EXAMPLES = int(os.environ.get("FINDERNET_BAG_FUZZ_EXAMPLES", "250"))
BAG_KINDS = ("ros1", "ros1-lz4", *ROS2)
FUZZ = settings(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
INTERESTING = [0, 1, 2, 3, 4, 7, 8, 12, 16, 255, 256, 65535, 65536, 2**31 - 1, 2**31, 2**32 - 1]
TINY = [np.random.default_rng(5).normal(scale=5.0, size=(n, 4)).astype(np.float32) for n in (8, 5)]


def _seed_bag(folder, kind: str) -> dict:
    """A two-cloud bag (plus a String topic): its files' bytes, the storage file, the clouds' byte spans in it."""
    from rosbags.typesys import Stores, get_typestore

    bag = write_bag(
        folder / (f"{kind}.bag" if kind.startswith("ros1") else kind), kind, TINY, extra_string_topic="/chatter"
    )
    files = {bag.name: bag.read_bytes()} if bag.is_file() else {f.name: f.read_bytes() for f in bag.iterdir()}
    storage = bag.name if bag.is_file() else next(n for n in files if n != "metadata.yaml")
    ros1 = kind.startswith("ros1")
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    spans = []
    for k, points in enumerate(TINY):
        stamp = 1_700_000_000 * 10**9 + k * 100_000_000
        raw = bytes(serialize(_cloud_message(store.types, points, stamp, ros1), "sensor_msgs/msg/PointCloud2"))
        at = files[storage].find(raw)
        if at >= 0:  # compressed chunks hide them
            spans.append((at, at + len(raw)))
    return {"files": files, "storage": storage, "spans": spans or [(0, len(files[storage]))]}


@pytest.fixture(scope="module")
def seed_bags(tmp_path_factory):
    folder = tmp_path_factory.mktemp("seed_bags")
    return {kind: _seed_bag(folder, kind) for kind in BAG_KINDS}


@st.composite
def damaged_bag(draw, seed: dict) -> dict[str, bytes]:
    """The files of a seed bag with its storage file (or a ROS2 bag's metadata.yaml) damaged one way."""
    files = dict(seed["files"])
    name = seed["storage"]
    data = bytearray(files[name])
    kind = draw(st.sampled_from(["truncate", "bytes", "message", "word", "splice", "random", "metadata"]))
    if kind == "metadata" and "metadata.yaml" in files:
        name, data = "metadata.yaml", bytearray(files["metadata.yaml"])
        kind = draw(st.sampled_from(["truncate", "bytes", "splice"]))
    start, end = draw(st.sampled_from(seed["spans"])) if kind in ("message", "word") else (0, len(data))
    if kind == "truncate":
        data = data[: draw(st.integers(0, len(data)))]
    elif kind in ("bytes", "message"):
        for _ in range(draw(st.integers(1, 8))):
            data[draw(st.integers(start, end - 1))] = draw(st.integers(0, 255))
    elif kind == "word":
        at = draw(st.integers(start, end - 4))
        struct.pack_into(draw(st.sampled_from(["<I", ">I"])), data, at, draw(st.sampled_from(INTERESTING)))
    elif kind == "splice":
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.binary(max_size=64)) + data[at + draw(st.integers(0, 64)) :]
    else:
        data = bytearray(draw(st.binary(max_size=2048)))
    files[name] = bytes(data)
    return files


def _write_files(folder, kind: str, files: dict[str, bytes]):
    """The damaged bag written afresh (no leftovers of the last case, such as sqlite journals)."""
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder / next(iter(files)) if kind.startswith("ros1") else folder


def read_or_findernet_error(bag) -> str:
    """'read' for a bag read into finite float32 clouds, 'error' for a findernet error naming it."""
    try:
        total = count_bag_scans(bag, "/points")
        read = list(read_bag_scans(bag, "/points"))
    except FinderNetError as exc:
        assert str(bag) in str(exc)
        return "error"
    assert total >= 0
    for stamp, points in read:
        assert np.isfinite(stamp)
        assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 4
        assert np.isfinite(points).all()
    return "read"


def _fuzz_bags(folder, seed: dict, kind: str, examples: int) -> None:
    outcomes = []

    @settings(FUZZ, max_examples=examples)
    @given(files=damaged_bag(seed))
    def bag_survives(files):
        outcomes.append(read_or_findernet_error(_write_files(folder / "case", kind, files)))

    bag_survives()
    print(f"{kind}: {len(outcomes)} damaged bags, {outcomes.count('read')} read, {outcomes.count('error')} errors")
    assert len(outcomes) >= examples and {"read", "error"} <= set(outcomes)


@pytest.mark.parametrize("kind", BAG_KINDS)
def test_seed_bags_read(tmp_path, seed_bags, kind):
    bag = _write_files(tmp_path / "case", kind, seed_bags[kind]["files"])
    assert read_or_findernet_error(bag) == "read"
    for (_, points), original in zip(read_bag_scans(bag, "/points"), TINY, strict=True):
        np.testing.assert_array_equal(points, original)
    assert len(seed_bags[kind]["spans"]) == (1 if kind == "ros1-lz4" else 2)


@pytest.mark.parametrize("kind", BAG_KINDS)
def test_fuzz_bags(tmp_path, seed_bags, kind):
    _fuzz_bags(tmp_path, seed_bags[kind], kind, BAG_EXAMPLES)


@pytest.mark.slow
@pytest.mark.parametrize("kind", BAG_KINDS)
def test_fuzz_bags_long(tmp_path, seed_bags, kind):
    _fuzz_bags(tmp_path, seed_bags[kind], kind, 10 * BAG_EXAMPLES)


CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}  # PointField datatype -> struct code


@st.composite
def pointcloud2(draw):
    """A PointCloud2 of random layout and bytes, valid or with one layout number damaged (ROS1 and ROS2
    define the message alike)."""
    from rosbags.typesys import Stores, get_typestore

    types = get_typestore(Stores.ROS2_HUMBLE).types
    extra = [name for name in ("intensity", "ring") if draw(st.booleans())]
    names = draw(st.permutations(["x", "y", "z", *extra]))
    fields, offset = [], 0
    for name in names:
        datatype = draw(st.sampled_from(sorted(CODES)))
        offset += draw(st.integers(0, 3))
        fields.append({"name": name, "offset": offset, "datatype": datatype, "count": 1})
        offset += struct.calcsize(CODES[datatype])
    cloud = {
        "width": draw(st.integers(0, 6)),
        "height": draw(st.integers(0, 3)),
        "is_bigendian": draw(st.booleans()),
        "point_step": offset + draw(st.integers(0, 4)),
    }
    cloud["row_step"] = cloud["width"] * cloud["point_step"] + draw(st.integers(0, 5))
    size = cloud["height"] * cloud["row_step"]
    damage = draw(st.sampled_from(["none"] * 4 + ["field", "cloud", "data", "drop", "repeat"]))
    if damage == "field":
        field = draw(st.sampled_from(fields))
        key = draw(st.sampled_from(["offset", "datatype", "count"]))
        field[key] = draw(st.sampled_from([v for v in INTERESTING if v < (256 if key == "datatype" else 2**32)]))
    elif damage == "cloud":
        cloud[draw(st.sampled_from(["width", "height", "point_step", "row_step"]))] = draw(st.sampled_from(INTERESTING))
    elif damage == "data":
        size = draw(st.integers(0, size + 8))
    elif damage in ("drop", "repeat"):
        k = draw(st.integers(0, len(fields) - 1))
        fields.insert(k, fields[k]) if damage == "repeat" else fields.pop(k)
    data = np.frombuffer(draw(st.binary(min_size=size, max_size=size)), np.uint8)
    header = types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="")
    point_fields = [types["sensor_msgs/msg/PointField"](**field) for field in fields]
    return types["sensor_msgs/msg/PointCloud2"](header=header, fields=point_fields, data=data, is_dense=False, **cloud)


def decoded_by_struct(message) -> np.ndarray:
    """The reference decoding: x, y, z, intensity of every point unpacked one by one, non-finite rows left out."""
    endian = ">" if message.is_bigendian else "<"
    fields = {f.name: f for f in reversed(message.fields)}
    data = bytes(message.data)
    rows = []
    for r in range(message.height):
        for c in range(message.width):
            base = r * message.row_step + c * message.point_step
            rows.append(
                [
                    struct.unpack_from(endian + CODES[fields[n].datatype], data, base + fields[n].offset)[0]
                    if n in fields
                    else 0
                    for n in ("x", "y", "z", "intensity")
                ]
            )
    with np.errstate(over="ignore", invalid="ignore"):
        points = np.array(rows, np.float64).reshape(-1, 4).astype(np.float32)
    return points[np.isfinite(points).all(axis=1)]


def _fuzz_clouds(examples: int) -> None:
    outcomes = []

    @settings(FUZZ, max_examples=examples)
    @given(message=pointcloud2())
    def cloud_decodes_or_fails_clearly(message):
        try:
            points = pointcloud2_to_array(message, "fuzzed")
        except ScanReadError as exc:
            assert str(exc).startswith("fuzzed: PointCloud2 ")
            outcomes.append("error")
            return
        np.testing.assert_array_equal(points, decoded_by_struct(message))
        outcomes.append("read")

    cloud_decodes_or_fails_clearly()
    print(f"PointCloud2: {len(outcomes)} layouts, {outcomes.count('read')} read, {outcomes.count('error')} errors")
    assert len(outcomes) >= examples and {"read", "error"} <= set(outcomes)


def test_fuzz_pointcloud2_layouts():
    _fuzz_clouds(2 * BAG_EXAMPLES)


@pytest.mark.slow
def test_fuzz_pointcloud2_layouts_long():
    _fuzz_clouds(20 * BAG_EXAMPLES)
