"""The keyframe message robots exchange (seed 7.5.2-7.5.3): canonicalization + a compact latent.

One message per keyframe, little-endian::

    magic "FNKF" | version u8 | flags u8 | bits u8 | reserved u8 (= 0)
    robot id: length u8 + ASCII [A-Za-z0-9_-]{1,32}
    keyframe id u32 | timestamp f64 (s) | model tag u32
    roll f32 (deg) | pitch f32 (deg) | plane a, b, c, d f32 (sensor frame) | sensor height f32 (m)
    [flags bit 0] pose prior: 12 f64 (3 x 4 row-major [R|t]) + covariance: 21 f32 (6 x 6 upper triangle)
    latent shape: channels u16, height u16, width u16
    per-channel offset f32 x C | per-channel scale f32 x C
    payload length u32 | payload: one zstd frame holding C*H*W uint8 codes (values < 2**bits)
    CRC32 u32 of every byte before it

The latent is quantized per channel: code = round((x - offset) / scale), x' = offset + scale * code,
with offset = the channel minimum (0 for ReLU latents, so empty cells stay exactly 0). Codes stay one
byte each: zstd's entropy coder then spends about ``bits`` bits or fewer per value, and many fewer on
the long zero runs of empty DEM regions.

The parser is strict and bounded: a message longer than ``MAX_MESSAGE_BYTES``, a declared shape above
``MAX_LATENT_VALUES``, a bad CRC, or a zstd frame whose declared content size differs from the shape
is rejected before any decompression, so a compression bomb never allocates memory. Pose prior entries
must be finite and within ``MAX_POSE_ABS`` (metres; rotation entries lie in [-1, 1]), covariance entries
within ``MAX_COVARIANCE_ABS``: a prior of 1e300 m would wreck any pose graph it reached.
"""

from __future__ import annotations

import math
import re
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np
import zstandard

from findernet.errors import WireFormatError
from findernet.geometry import rpy_matrix, se3
from findernet.quantization import dequantize_latent, quantize_latent

MAGIC = b"FNKF"
VERSION = 1
FLAG_POSE_PRIOR = 0x01
KNOWN_FLAGS = FLAG_POSE_PRIOR
MAX_MESSAGE_BYTES = 256 * 1024
MAX_LATENT_VALUES = 4 * 256 * 256
MAX_CHANNELS = 64
MAX_ROBOT_ID = 32
ROBOT_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,32}")
MAX_POSE_ABS = 1e6  # m: no map frame is a thousand kilometres wide
MAX_COVARIANCE_ABS = 1e12  # m^2, rad^2 and m rad
DEFAULT_BITS = 8  # measured: 4 bits cost 0.046 inter-robot P1 AP, 6 bits 0.015 (cpu config, simulated cars)
DEFAULT_BUDGET = 2048  # bytes per keyframe the agents aim for (rate control: fewer bits when needed)
ZSTD_LEVEL = 19

_HEAD = struct.Struct("<4sBBBB")
_IDENT = struct.Struct("<IdI")
_CANON = struct.Struct("<7f")
_POSE = struct.Struct("<12d21f")
_SHAPE = struct.Struct("<3H")
_U32 = struct.Struct("<I")
_TRIU = np.triu_indices(6)


def check_robot_id(robot: str) -> str:
    """Return ``robot`` if it is a valid id (it is used in Zenoh key expressions), else raise."""
    if not isinstance(robot, str) or not ROBOT_ID_PATTERN.fullmatch(robot):
        raise WireFormatError(f"robot id {robot!r} must be 1-{MAX_ROBOT_ID} characters of A-Z a-z 0-9 _ -")
    return robot


@dataclass
class KeyframeMessage:
    """What one robot tells the others about one keyframe: enough to detect and close a loop."""

    robot: str
    keyframe_id: int
    timestamp: float
    latent: np.ndarray  # C x h x w float32
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    plane: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0, 0.0], np.float32))
    sensor_height: float = 0.0
    pose: np.ndarray | None = None  # 4 x 4 sensor pose prior in the robot's own map frame
    covariance: np.ndarray | None = None  # 6 x 6 covariance of the pose prior
    model_tag: int = 0  # fingerprint of the encoder that produced the latent

    @property
    def transform(self) -> np.ndarray:
        """4 x 4 sensor -> canonical transform rebuilt from roll, pitch and sensor height (for closure)."""
        rotation = rpy_matrix(math.radians(self.roll_deg), math.radians(self.pitch_deg), 0.0)
        return se3(rotation, [0.0, 0.0, self.sensor_height])


def quantize(latent: np.ndarray, bits: int = DEFAULT_BITS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quantize a finite C x h x w latent for the wire (findernet.quantization, 1..8 bits)."""
    if not 1 <= bits <= 8:
        raise WireFormatError(f"quantization bits must be 1..8, got {bits}")
    values = np.asarray(latent, dtype=np.float32)
    if values.ndim != 3 or not np.all(np.isfinite(values)):
        raise WireFormatError(f"latent must be a finite C x h x w array, got shape {values.shape}")
    return quantize_latent(values, bits)


def encode(keyframe: KeyframeMessage, bits: int = DEFAULT_BITS, level: int = ZSTD_LEVEL) -> bytes:
    """Serialize a keyframe into one wire message (see the module docstring for the layout)."""
    robot = check_robot_id(keyframe.robot).encode("ascii")
    if not 0 <= int(keyframe.keyframe_id) < 2**32:
        raise WireFormatError(f"keyframe id {keyframe.keyframe_id} does not fit in 32 bits")
    codes, scale, offset = quantize(keyframe.latent, bits)
    channels, height, width = codes.shape
    if channels > MAX_CHANNELS or codes.size > MAX_LATENT_VALUES or codes.size == 0:
        raise WireFormatError(f"latent shape {codes.shape} is outside the wire limits")
    has_pose = keyframe.pose is not None
    parts = [
        _HEAD.pack(MAGIC, VERSION, FLAG_POSE_PRIOR if has_pose else 0, bits, 0),
        bytes([len(robot)]) + robot,
        _IDENT.pack(int(keyframe.keyframe_id), float(keyframe.timestamp), int(keyframe.model_tag) & 0xFFFFFFFF),
        _CANON.pack(
            keyframe.roll_deg, keyframe.pitch_deg, *np.asarray(keyframe.plane, float).reshape(4), keyframe.sensor_height
        ),
    ]
    if has_pose:
        pose = np.asarray(keyframe.pose, float).reshape(4, 4)[:3]
        cov = np.zeros((6, 6)) if keyframe.covariance is None else np.asarray(keyframe.covariance, float)
        values = (*pose.reshape(-1), *cov.reshape(6, 6)[_TRIU])
        _check_pose_prior(values)
        parts.append(_POSE.pack(*values))
    payload = zstandard.ZstdCompressor(level=level, write_content_size=True).compress(codes.tobytes())
    parts += [
        _SHAPE.pack(channels, height, width),
        offset.astype("<f4").tobytes(),
        scale.astype("<f4").tobytes(),
        _U32.pack(len(payload)),
        payload,
    ]
    body = b"".join(parts)
    message = body + _U32.pack(zlib.crc32(body))
    if len(message) > MAX_MESSAGE_BYTES:
        raise WireFormatError(f"encoded keyframe is {len(message)} bytes, above the {MAX_MESSAGE_BYTES} limit")
    return message


def encode_within(
    keyframe: KeyframeMessage, max_bytes: int, max_bits: int = 8, min_bits: int = 1, level: int = ZSTD_LEVEL
) -> tuple[bytes, int]:
    """(message, bits): the finest quantization from ``max_bits`` down whose message fits ``max_bytes``
    (rate control for a radio budget); WireFormatError when even ``min_bits`` does not fit."""
    for bits in range(max_bits, min_bits - 1, -1):
        message = encode(keyframe, bits, level)
        if len(message) <= max_bytes:
            return message, bits
    raise WireFormatError(
        f"keyframe {keyframe.robot}/{keyframe.keyframe_id} needs {len(message)} bytes at "
        f"{min_bits} bit(s), above the {max_bytes}-byte budget"
    )


class _Reader:
    """Bounded cursor over a message: every read checks the remaining length."""

    def __init__(self, data: bytes):
        self.data = data
        self.pos = 0

    def take(self, n: int, what: str) -> bytes:
        if self.pos + n > len(self.data):
            raise WireFormatError(
                f"truncated message: {what} needs {n} bytes at offset {self.pos}, {len(self.data) - self.pos} left"
            )
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def unpack(self, fmt: struct.Struct, what: str) -> tuple:
        return fmt.unpack(self.take(fmt.size, what))


def _decompress(payload: bytes, expected: int) -> bytes:
    """Decompress one zstd frame whose header already declared exactly ``expected`` bytes."""
    return zstandard.ZstdDecompressor().decompress(payload, max_output_size=expected, allow_extra_data=False)


def _finite(values, what: str) -> None:
    if not np.all(np.isfinite(values)):
        raise WireFormatError(f"non-finite value in {what}")


def _check_pose_prior(values) -> None:
    """12 pose then 21 covariance values: finite and within MAX_POSE_ABS / MAX_COVARIANCE_ABS."""
    _finite(values, "pose prior")
    pose, covariance = np.abs(values[:12]), np.abs(values[12:])
    if pose.max() > MAX_POSE_ABS or covariance.max() > MAX_COVARIANCE_ABS:
        raise WireFormatError(
            f"pose prior out of bounds: |pose| {pose.max():.3g} (limit {MAX_POSE_ABS:g} m), "
            f"|covariance| {covariance.max():.3g} (limit {MAX_COVARIANCE_ABS:g})"
        )


def decode(message: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> KeyframeMessage:
    """Parse and validate one wire message; anything malformed raises :class:`WireFormatError`."""
    if not isinstance(message, bytes | bytearray | memoryview):
        raise WireFormatError(f"message must be bytes, got {type(message).__name__}")
    message = bytes(message)
    if len(message) > max_bytes:
        raise WireFormatError(f"oversized message: {len(message)} bytes > limit {max_bytes}")
    if len(message) < _HEAD.size + _U32.size:
        raise WireFormatError(f"truncated message: {len(message)} bytes")
    body, (crc,) = message[:-4], _U32.unpack(message[-4:])
    reader = _Reader(body)
    magic, version, flags, bits, reserved = reader.unpack(_HEAD, "header")
    if magic != MAGIC:
        raise WireFormatError(f"bad magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise WireFormatError(f"unsupported version {version}, this build reads version {VERSION}")
    if flags & ~KNOWN_FLAGS or reserved:
        raise WireFormatError(f"unknown flags 0x{flags:02x} / reserved byte {reserved}")
    if not 1 <= bits <= 8:
        raise WireFormatError(f"quantization bits {bits} outside 1..8")
    if zlib.crc32(body) != crc:
        raise WireFormatError("CRC32 mismatch: message corrupted in transit")
    (robot_len,) = reader.take(1, "robot id length")
    try:
        robot = check_robot_id(reader.take(robot_len, "robot id").decode("ascii"))
    except UnicodeDecodeError as exc:
        raise WireFormatError("robot id is not ASCII") from exc
    keyframe_id, timestamp, model_tag = reader.unpack(_IDENT, "keyframe id / timestamp")
    roll, pitch, a, b, c, d, height = reader.unpack(_CANON, "canonicalization")
    _finite([timestamp, roll, pitch, a, b, c, d, height], "timestamp / canonicalization")
    pose = covariance = None
    if flags & FLAG_POSE_PRIOR:
        values = reader.unpack(_POSE, "pose prior")
        _check_pose_prior(values)
        pose = np.vstack([np.array(values[:12]).reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])
        covariance = np.zeros((6, 6))
        covariance[_TRIU] = values[12:]
        covariance = covariance + np.triu(covariance, 1).T
    channels, lat_h, lat_w = reader.unpack(_SHAPE, "latent shape")
    n_values = channels * lat_h * lat_w
    if not 0 < channels <= MAX_CHANNELS or not 0 < n_values <= MAX_LATENT_VALUES:
        raise WireFormatError(
            f"oversized or empty latent shape {channels} x {lat_h} x {lat_w} "
            f"(limit {MAX_CHANNELS} channels, {MAX_LATENT_VALUES} values)"
        )
    offset = np.frombuffer(reader.take(4 * channels, "offsets"), "<f4").astype(np.float32)
    scale = np.frombuffer(reader.take(4 * channels, "scales"), "<f4").astype(np.float32)
    _finite(offset, "offsets")
    _finite(scale, "scales")
    if np.any(scale <= 0):
        raise WireFormatError("non-positive quantization scale")
    (payload_len,) = reader.unpack(_U32, "payload length")
    if payload_len != len(body) - reader.pos:
        raise WireFormatError(
            f"payload length {payload_len} does not match the {len(body) - reader.pos} bytes that follow"
        )
    payload = reader.take(payload_len, "payload")
    try:
        frame = zstandard.get_frame_parameters(payload)
    except zstandard.ZstdError as exc:
        raise WireFormatError(f"payload is not a zstd frame: {exc}") from exc
    if frame.content_size != n_values:
        raise WireFormatError(
            f"zstd frame declares {frame.content_size} bytes, the latent shape needs "
            f"{n_values}: dropped before decompression"
        )
    try:
        raw = _decompress(payload, n_values)
    except zstandard.ZstdError as exc:
        raise WireFormatError(f"zstd decompression failed: {exc}") from exc
    if len(raw) != n_values:
        raise WireFormatError(f"payload decompressed to {len(raw)} bytes, expected {n_values}")
    codes = np.frombuffer(raw, np.uint8).reshape(channels, lat_h, lat_w)
    if int(codes.max()) >= 1 << bits:
        raise WireFormatError(f"code {int(codes.max())} does not fit in {bits} bits")
    latent = dequantize_latent(codes, scale, offset)
    _finite(latent, "latent")
    return KeyframeMessage(
        robot=robot,
        keyframe_id=keyframe_id,
        timestamp=timestamp,
        latent=latent,
        roll_deg=roll,
        pitch_deg=pitch,
        plane=np.array([a, b, c, d], np.float32),
        sensor_height=height,
        pose=pose,
        covariance=covariance,
        model_tag=model_tag,
    )


def differences(a: KeyframeMessage, b: KeyframeMessage) -> list[str]:
    """Fields in which two copies of one keyframe differ beyond re-quantization (empty: the same keyframe).

    A genuine copy re-encoded at any 1..8 bits (e.g. after its robot restarted) differs from the first
    by at most half its channel's span per latent value, so a latent counts as different beyond 0.6 span.
    """
    out = [
        name
        for name, x, y in (
            ("robot", a.robot, b.robot),
            ("keyframe id", a.keyframe_id, b.keyframe_id),
            ("timestamp", a.timestamp, b.timestamp),
            ("model tag", a.model_tag, b.model_tag),
        )
        if x != y
    ]
    canon = [a.roll_deg, a.pitch_deg, a.sensor_height, *np.asarray(a.plane).reshape(-1)]
    other = [b.roll_deg, b.pitch_deg, b.sensor_height, *np.asarray(b.plane).reshape(-1)]
    if not np.array_equal(np.float32(canon), np.float32(other)):
        out.append("canonicalization")
    if (a.pose is None) != (b.pose is None) or (a.pose is not None and not np.allclose(a.pose, b.pose, 1e-9, 1e-9)):
        out.append("pose prior")
    if a.latent.shape != b.latent.shape:
        out.append("latent shape")
    else:
        flat_a, flat_b = a.latent.reshape(len(a.latent), -1), b.latent.reshape(len(b.latent), -1)
        span = np.maximum(np.ptp(flat_a, axis=1), np.ptp(flat_b, axis=1))
        if np.any(np.abs(flat_a - flat_b).max(axis=1) > 0.6 * span + 1e-6):
            out.append("latent")
    return out
