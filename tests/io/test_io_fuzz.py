"""Property-based fuzzing of every reader: whatever the bytes, only findernet errors escape.

Each reader gets random bytes, truncations, byte mutations, mutated header numbers and lines, and
mutated binary count fields of valid seed files.  The default suite runs FINDERNET_FUZZ_EXAMPLES
(default 200) examples per reader; ``--run-slow`` adds 10,000 per reader (about 8 minutes on two
cores): ``pytest tests/io/test_io_fuzz.py --run-slow -k long --hypothesis-show-statistics``.
"""

from __future__ import annotations

import io
import os
import re
import struct
import zipfile

import laspy
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from findernet.errors import FinderNetError
from findernet.io import read_scan
from findernet.io.pcd import write_pcd
from findernet.io.ply import write_ply

EXAMPLES = int(os.environ.get("FINDERNET_FUZZ_EXAMPLES", "200"))
LONG_EXAMPLES = 10_000
FUZZ = settings(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

RNG = np.random.default_rng(11)
CLOUD = RNG.normal(scale=10.0, size=(12, 4)).astype(np.float32)
CLOUD[:, 3] = RNG.uniform(0, 1, len(CLOUD))
INTERESTING = [
    0,
    1,
    2,
    3,
    4,
    7,
    8,
    12,
    16,
    255,
    256,
    65535,
    65536,
    2**31 - 1,
    2**31,
    2**32 - 1,
    2**32,
    2**63 - 1,
    2**64,
    -1,
    -12,
    10**12,
    10**30,
]
HEADER_WORDS = [
    "FIELDS",
    "SIZE",
    "TYPE",
    "COUNT",
    "WIDTH",
    "HEIGHT",
    "POINTS",
    "DATA",
    "ascii",
    "binary",
    "binary_compressed",
    "element",
    "vertex",
    "face",
    "property",
    "list",
    "float",
    "double",
    "uchar",
    "int",
    "end_header",
    "format",
    "x",
    "y",
    "z",
    "intensity",
    "_",
    "F",
    "U",
    "I",
    "nan",
    "inf",
    "-",
    "",
    "0",
    "1",
]


def _to_bytes(write, suffix: str, *args) -> bytes:
    """Bytes of a file written by ``write(path, *args)`` (writers want a real path)."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"seed{suffix}"
        write(path, *args)
        return path.read_bytes()


def _pcd_seeds() -> list[bytes]:
    seeds = [_to_bytes(write_pcd, ".pcd", CLOUD, data) for data in ("ascii", "binary", "binary_compressed")]
    header = (
        b"FIELDS intensity x _ y z\nSIZE 2 8 1 4 4\nTYPE U F U F F\nCOUNT 1 1 3 1 2\nWIDTH 4\nHEIGHT 1\n"
        b"POINTS 4\nDATA binary\n"
    )
    record = np.dtype([("i", "<u2"), ("x", "<f8"), ("pad", "u1", (3,)), ("y", "<f4"), ("z", "<f4", (2,))])
    seeds.append(header + np.zeros(4, record).tobytes())
    return seeds


def _ply_seeds() -> list[bytes]:
    seeds = [_to_bytes(write_ply, ".ply", CLOUD, fmt) for fmt in ("ascii", "binary_little_endian", "binary_big_endian")]
    faces_first = (
        b"ply\nformat binary_little_endian 1.0\nelement face 2\nproperty list uchar int idx\n"
        b"element vertex 3\nproperty double x\nproperty float y\nproperty float z\n"
        b"property uchar intensity\nend_header\n"
    )
    faces_first += struct.pack("<B3iB2i", 3, 0, 1, 2, 2, 0, 1)
    faces_first += np.zeros(3, [("x", "<f8"), ("y", "<f4"), ("z", "<f4"), ("i", "u1")]).tobytes()
    seeds.append(faces_first)
    return seeds


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _npy_seeds() -> list[bytes]:
    rec = np.zeros(5, [("x", "<f4"), ("y", "<f4"), ("z", "<f8"), ("intensity", "u1")])
    return [
        _npy_bytes(CLOUD),
        _npy_bytes(CLOUD[:, :3].astype(">f8")),
        _npy_bytes(np.asfortranarray(CLOUD)),
        _npy_bytes(rec),
    ]


def _zip(members: dict[str, bytes], method: int) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", method) as archive:
        for name, payload in members.items():
            archive.writestr(name, payload)
    return buffer.getvalue()


def _npz_seeds() -> list[bytes]:
    return [
        _zip({"points.npy": _npy_bytes(CLOUD)}, zipfile.ZIP_STORED),
        _zip({"scan.npy": _npy_bytes(CLOUD)}, zipfile.ZIP_DEFLATED),
        _zip({"meta.npy": _npy_bytes(np.arange(3)), "points.npy": _npy_bytes(CLOUD)}, zipfile.ZIP_DEFLATED),
    ]


def _las(path, point_format: int, version: str) -> None:
    las = laspy.LasData(laspy.LasHeader(point_format=point_format, version=version))
    las.x, las.y, las.z = CLOUD[:, 0], CLOUD[:, 1], CLOUD[:, 2]
    las.intensity = (CLOUD[:, 3] * 65535).astype(np.uint16)
    las.write(path)


def _las_seeds(suffix: str) -> list[bytes]:
    return [_to_bytes(_las, suffix, fmt, version) for fmt, version in ((3, "1.2"), (6, "1.4"))]


SEEDS = {
    ".pcd": _pcd_seeds(),
    ".ply": _ply_seeds(),
    ".npy": _npy_seeds(),
    ".npz": _npz_seeds(),
    ".las": _las_seeds(".las"),
    ".laz": _las_seeds(".laz"),
    ".bin": [CLOUD.tobytes()],
}
MAGIC = {
    ".pcd": b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\n",
    ".ply": b"ply\nformat ascii 1.0\n",
    ".npy": b"\x93NUMPY\x01\x00",
    ".npz": b"PK\x03\x04",
    ".las": b"LASF",
    ".laz": b"LASF",
    ".bin": b"",
}
# Binary count/offset fields worth hitting directly: (offset, struct code).
LAS_FIELDS = [
    (24, "B"),
    (25, "B"),
    (94, "<H"),
    (96, "<I"),
    (100, "<I"),
    (104, "B"),
    (105, "<H"),
    (107, "<I"),
    (235, "<Q"),
    (243, "<I"),
    (247, "<Q"),
]


def _header_end(data: bytes, suffix: str) -> int:
    for marker in (b"end_header\n", b"DATA ascii\n", b"DATA binary\n", b"DATA binary_compressed\n"):
        at = data.find(marker)
        if at >= 0:
            return at + len(marker)
    return min(len(data), 375 if suffix in (".las", ".laz") else 128)


@st.composite
def mutated(draw, suffix: str) -> bytes:
    """One fuzzed file for ``suffix``: random bytes or a seed damaged in one of several ways."""
    kind = draw(st.sampled_from(["random", "truncate", "bytes", "number", "line", "field", "splice"]))
    if kind == "random":
        return draw(st.sampled_from([b"", MAGIC[suffix]])) + draw(st.binary(max_size=1024))
    data = bytearray(draw(st.sampled_from(SEEDS[suffix])))
    head = _header_end(bytes(data), suffix)
    if kind == "truncate":
        return bytes(data[: draw(st.integers(0, len(data)))])
    if kind == "bytes":
        for _ in range(draw(st.integers(1, 8))):
            limit = draw(st.sampled_from([head, len(data)])) - 1
            data[draw(st.integers(0, max(limit, 0)))] = draw(st.integers(0, 255))
        return bytes(data)
    if kind == "splice":
        at = draw(st.integers(0, len(data)))
        return bytes(data[:at]) + draw(st.binary(max_size=64)) + bytes(data[at + draw(st.integers(0, 64)) :])
    if kind == "field" and suffix in (".las", ".laz"):
        offset, code = draw(st.sampled_from(LAS_FIELDS))
        bits = 8 * struct.calcsize(code)
        value = draw(
            st.one_of(st.sampled_from([v for v in INTERESTING if 0 <= v < 2**bits]), st.integers(0, 2**bits - 1))
        )
        struct.pack_into(code, data, offset, value)
        return bytes(data)
    text = data[:head].decode("latin-1")
    if kind in ("number", "field"):
        numbers = list(re.finditer(r"-?\d+", text))
        if numbers:
            match = draw(st.sampled_from(numbers))
            value = draw(st.one_of(st.sampled_from(INTERESTING), st.integers(-(2**70), 2**70)))
            text = text[: match.start()] + str(value) + text[match.end() :]
    else:
        lines = text.split("\n")
        k = draw(st.integers(0, len(lines) - 1))
        action = draw(st.sampled_from(["delete", "duplicate", "swap", "word"]))
        if action == "delete":
            del lines[k]
        elif action == "duplicate":
            lines.insert(k, lines[k])
        elif action == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[k], lines[j] = lines[j], lines[k]
        else:
            words = lines[k].split(" ")
            words[draw(st.integers(0, len(words) - 1))] = draw(st.sampled_from(HEADER_WORDS))
            lines[k] = " ".join(words)
        text = "\n".join(lines)
    return text.encode("latin-1") + bytes(data[head:])


@st.composite
def npz_with_mutated_member(draw) -> bytes:
    """An archive that is itself well formed but holds a damaged .npy member."""
    member = draw(mutated(".npy"))
    name = draw(st.sampled_from(["points.npy", "scan.npy", "points", "x/y.npy"]))
    return _zip({name: member}, draw(st.sampled_from([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED])))


def assert_only_findernet_errors(folder, suffix: str, data: bytes) -> None:
    path = folder / f"fuzz{suffix}"
    path.write_bytes(data)
    try:
        points = read_scan(path)
    except FinderNetError as exc:
        assert str(path) in str(exc)
        return
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 4
    assert np.isfinite(points).all()


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@pytest.mark.parametrize("suffix", sorted(SEEDS))
def test_seeds_are_valid(folder, suffix):
    for seed in SEEDS[suffix]:
        (folder / f"seed{suffix}").write_bytes(seed)
        assert len(read_scan(folder / f"seed{suffix}")) > 0


STRATEGIES = {suffix: mutated(suffix) for suffix in SEEDS}
STRATEGIES[".npz"] = st.one_of(mutated(".npz"), npz_with_mutated_member())


def _fuzz(folder, suffix: str, examples: int) -> None:
    """Run ``examples`` fuzzed files through read_scan and check every one was tried."""
    survived = []

    @settings(FUZZ, max_examples=examples)
    @given(data=STRATEGIES[suffix])
    def reader_survives(data):
        assert_only_findernet_errors(folder, suffix, data)
        survived.append(len(data))

    reader_survives()
    print(f"{suffix}: {len(survived)} fuzzed inputs survived (sizes {min(survived)}-{max(survived)} bytes)")
    assert len(survived) >= examples


@pytest.mark.parametrize("suffix", sorted(SEEDS))
def test_fuzz(folder, suffix):
    _fuzz(folder, suffix, EXAMPLES)


@pytest.mark.slow
@pytest.mark.parametrize("suffix", sorted(SEEDS))
def test_fuzz_long(folder, suffix):
    _fuzz(folder, suffix, max(EXAMPLES, LONG_EXAMPLES))
