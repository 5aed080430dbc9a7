"""Wire format: round trip, size on the wire, strict rejection of malformed and oversized messages."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from findernet.errors import WireFormatError
from findernet.multirobot import wire


def _sparse_latent(seed: int = 0, shape=(4, 50, 50)) -> np.ndarray:
    """A ReLU-like latent: non-negative, mostly zero outside a blob, like a DEM's encoder output."""
    rng = np.random.default_rng(seed)
    latent = np.maximum(rng.normal(size=shape), 0).astype(np.float32)
    yy, xx = np.mgrid[: shape[1], : shape[2]]
    latent *= (yy - shape[1] / 2) ** 2 + (xx - shape[2] / 2) ** 2 < (shape[1] / 3) ** 2
    return latent


def _keyframe(pose: bool = True, seed: int = 0) -> wire.KeyframeMessage:
    return wire.KeyframeMessage(
        robot="drone_A",
        keyframe_id=42,
        timestamp=12.5,
        latent=_sparse_latent(seed),
        roll_deg=3.0,
        pitch_deg=-4.5,
        plane=np.array([0.05, -0.07, 0.99, 1.73], np.float32),
        sensor_height=1.73,
        pose=np.array([[0, -1, 0, 10.0], [1, 0, 0, -3.0], [0, 0, 1, 0.5], [0, 0, 0, 1]]) if pose else None,
        covariance=np.diag([0.1, 0.1, 0.2, 0.01, 0.01, 0.02]) if pose else None,
        model_tag=0xDEADBEEF,
    )


VALID = wire.encode(_keyframe(), bits=4)


@pytest.mark.parametrize("bits", [8, 6, 4, 2])
@pytest.mark.parametrize("pose", [True, False])
def test_round_trip_keeps_every_field_and_bounds_the_quantization_error(bits, pose):
    original = _keyframe(pose)
    decoded = wire.decode(wire.encode(original, bits=bits))
    assert (decoded.robot, decoded.keyframe_id, decoded.timestamp, decoded.model_tag) == (
        "drone_A",
        42,
        12.5,
        0xDEADBEEF,
    )
    assert decoded.roll_deg == pytest.approx(3.0) and decoded.pitch_deg == pytest.approx(-4.5)
    np.testing.assert_allclose(decoded.plane, original.plane, rtol=1e-6)
    if pose:
        np.testing.assert_allclose(decoded.pose, original.pose)
        np.testing.assert_allclose(decoded.covariance, original.covariance, rtol=1e-6)
    else:
        assert decoded.pose is None and decoded.covariance is None
    span = original.latent.reshape(4, -1).max(axis=1)
    error = np.abs(decoded.latent - original.latent).reshape(4, -1).max(axis=1)
    assert np.all(error <= span / ((1 << bits) - 1) / 2 + 1e-6)
    assert np.all(decoded.latent[original.latent == 0] == 0), "empty cells must stay exactly zero"


def test_fewer_bits_give_smaller_messages():
    sizes = [len(wire.encode(_keyframe(), bits=b)) for b in (8, 4, 2)]
    assert sizes[0] > sizes[1] > sizes[2]


def test_rate_control_picks_the_finest_width_within_the_budget():
    sizes = {b: len(wire.encode(_keyframe(), bits=b)) for b in range(1, 9)}
    budget = (sizes[4] + sizes[5]) // 2
    message, bits = wire.encode_within(_keyframe(), budget)
    assert bits == 4 and len(message) == sizes[4] and wire.decode(message).keyframe_id == 42
    with pytest.raises(WireFormatError, match="budget"):
        wire.encode_within(_keyframe(), sizes[1] - 1)


def test_encoder_rejects_bad_robot_ids_and_latents():
    for robot in ["", "a/b", "x" * 33, "é", "a*"]:
        with pytest.raises(WireFormatError, match="robot id"):
            wire.encode(wire.KeyframeMessage(robot, 0, 0.0, _sparse_latent()))
    with pytest.raises(WireFormatError, match="finite"):
        wire.encode(wire.KeyframeMessage("A", 0, 0.0, np.full((4, 8, 8), np.nan, np.float32)))
    with pytest.raises(WireFormatError, match="32 bits"):
        wire.encode(wire.KeyframeMessage("A", 2**32, 0.0, _sparse_latent()))


def _recrc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def _payload_offset(message: bytes) -> int:
    """Offset of the payload-length field of a message made by ``_keyframe()`` (4 channels)."""
    robot_len = message[8]
    pose = 8 * 12 + 4 * 21 if message[5] & wire.FLAG_POSE_PRIOR else 0
    return 8 + 1 + robot_len + 16 + 28 + pose + 6 + 8 * 4


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda m: b"XXXX" + m[4:], "magic"),
        (lambda m: _recrc(m[:4] + bytes([99]) + m[5:-4]), "version"),
        (lambda m: _recrc(m[:5] + bytes([0x80 | m[5]]) + m[6:-4]), "flags"),
        (lambda m: _recrc(m[:6] + bytes([0]) + m[7:-4]), "bits"),
        (lambda m: m[:-1] + bytes([m[-1] ^ 1]), "CRC32"),
        (lambda m: m[:30], "CRC32|truncated"),
        (lambda m: b"", "truncated"),
        (lambda m: _recrc(m[:-4] + b"trailing"), "payload length"),
        (lambda m: _recrc(m[:8] + bytes([0]) + m[9 + m[8] : -4]), "robot id|truncated"),
    ],
)
def test_each_malformation_is_rejected_with_its_reason(mutate, reason):
    with pytest.raises(WireFormatError, match=reason):
        wire.decode(mutate(VALID))


def _with_payload(message: bytes, payload: bytes, shape=None) -> bytes:
    """Rebuild a valid-CRC message around another zstd payload (and optionally another shape)."""
    at = _payload_offset(message)
    head = message[:at]
    if shape is not None:
        head = head[: at - 6 - 32] + struct.pack("<3H", *shape) + head[at - 32 :]
    return _recrc(head + struct.pack("<I", len(payload)) + payload)


def test_compression_bomb_is_dropped_before_decompression(monkeypatch):
    calls = []
    monkeypatch.setattr(wire, "_decompress", lambda *a: calls.append(a) or b"")
    bomb = zstandard.ZstdCompressor(level=19).compress(b"\0" * 200_000_000)
    assert len(bomb) < 10_000
    with pytest.raises(WireFormatError, match="before decompression"):
        wire.decode(_with_payload(VALID, bomb))
    with pytest.raises(WireFormatError, match="oversized"):
        wire.decode(_with_payload(VALID, bomb, shape=(64, 4096, 4096)))
    no_size = zstandard.ZstdCompressor(write_content_size=False).compress(b"\0" * 10_000)
    with pytest.raises(WireFormatError, match="before decompression"):
        wire.decode(_with_payload(VALID, no_size))
    with pytest.raises(WireFormatError, match="oversized message"):
        wire.decode(VALID + b"\0" * wire.MAX_MESSAGE_BYTES)
    assert calls == [], "no oversized payload may reach the decompressor"


def test_codes_above_the_declared_bits_are_rejected():
    codes = np.full(4 * 50 * 50, 255, np.uint8).tobytes()
    with pytest.raises(WireFormatError, match="bits"):
        wire.decode(_with_payload(VALID, zstandard.ZstdCompressor().compress(codes)))


def _apply(message: bytes, edits) -> bytes:
    data = bytearray(message)
    for kind, position, value in edits:
        if not data:
            break
        i = position % len(data)
        if kind == "flip":
            data[i] ^= value or 1
        elif kind == "delete":
            del data[i]
        elif kind == "insert":
            data.insert(i, value)
        else:
            del data[i:]
    return bytes(data)


EDITS = st.lists(
    st.tuples(st.sampled_from(["flip", "delete", "insert", "truncate"]), st.integers(0, 10_000), st.integers(0, 255)),
    min_size=1,
    max_size=6,
)


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=EDITS)
def test_fuzzed_corruption_is_always_rejected(edits):
    corrupted = _apply(VALID, edits)
    if corrupted == VALID:
        return
    with pytest.raises(WireFormatError):
        wire.decode(corrupted)


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=EDITS)
def test_fuzzed_messages_with_a_valid_crc_never_crash_the_parser(edits):
    """The CRC is recomputed, so the structural checks behind it are exercised: either a clean
    rejection or a well-formed keyframe, never another exception."""
    corrupted = _apply(VALID[:-4], edits)
    try:
        keyframe = wire.decode(_recrc(corrupted))
    except WireFormatError as exc:
        assert str(exc)
        return
    assert np.all(np.isfinite(keyframe.latent)) and keyframe.latent.ndim == 3


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_are_rejected(data):
    with pytest.raises(WireFormatError):
        wire.decode(data)


def _with_pose_value(message: bytes, index: int, value: float) -> bytes:
    """``message`` (from ``_keyframe()``) with pose-prior value ``index`` (0-11 pose, 12-32 covariance) set."""
    start = 8 + 1 + message[8] + 16 + 28
    offset = start + (8 * index if index < 12 else 96 + 4 * (index - 12))
    packed = struct.pack("<d", value) if index < 12 else struct.pack("<f", value)
    return _recrc(message[:offset] + packed + message[offset + len(packed) : -4])


@pytest.mark.parametrize("index, value", [(3, 1e300), (7, -2e6), (0, float("nan")), (12, 1e30), (15, float("inf"))])
def test_pose_priors_out_of_bounds_are_rejected(index, value):
    with pytest.raises(WireFormatError, match="pose prior"):
        wire.decode(_with_pose_value(VALID, index, value))
    keyframe = _keyframe()
    if index < 12:
        keyframe.pose[index // 4, index % 4] = value
    else:
        keyframe.covariance[0, 3] = keyframe.covariance[3, 0] = value
    with pytest.raises(WireFormatError, match="pose prior"):
        wire.encode(keyframe)


def test_pose_priors_within_bounds_are_kept():
    decoded = wire.decode(_with_pose_value(VALID, 3, -wire.MAX_POSE_ABS))
    assert decoded.pose[0, 3] == -wire.MAX_POSE_ABS


def test_differences_ignore_requantization_and_name_what_changed():
    original = wire.decode(wire.encode(_keyframe(), bits=8))
    assert wire.differences(original, wire.decode(wire.encode(original, bits=1))) == []
    other = wire.decode(wire.encode(_keyframe(seed=5), bits=8))
    assert wire.differences(original, other) == ["latent"]
    moved = _keyframe()
    moved.timestamp, moved.pose = 99.0, None
    assert wire.differences(original, wire.decode(wire.encode(moved, bits=8))) == ["timestamp", "pose prior"]
