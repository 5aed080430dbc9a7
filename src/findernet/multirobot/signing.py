"""End-to-end Ed25519 signatures on multi-robot messages (issue #17).

Zenoh's TLS and access control authenticate the *link* to the next hop; a signature authenticates the
*message*, whichever peers or routers relayed it. Every robot holds a private key (``findernet keys``) and
signs what it publishes and serves; receivers hold a trust file of robot id -> public key and refuse what
does not verify. The signature covers a domain tag, the Zenoh key (it names the robot and the keyframe id)
and the whole payload, so a message cannot be replayed as another robot, under another id or as another
kind of message. It travels as the Zenoh attachment of the put or reply: the payload is unchanged.

Files::

    private key   PEM PKCS#8 Ed25519 key, mode 0600 (a key readable by other users is refused)
    trust file    JSON {"robots": {"<robot id>": "<base64 of the 32-byte raw Ed25519 public key>", ...}}
"""

from __future__ import annotations

import base64
import binascii
import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from findernet.errors import KeyFileError, SignatureError, WireFormatError
from findernet.multirobot.wire import check_robot_id

DOMAIN = b"findernet-ed25519-v1"
SIGNATURE_BYTES = 64
MAX_KEY_FILE_BYTES = 64 * 1024  # a key or trust file larger than this is not one


def signed_bytes(key: str, payload: bytes) -> bytes:
    """What a signature covers: domain tag, Zenoh key and payload (a key expression holds no NUL byte)."""
    return DOMAIN + b"\0" + key.encode("ascii") + b"\0" + bytes(payload)


@dataclass(frozen=True)
class Signer:
    """A robot's private key: signs (key, payload) pairs."""

    robot: str
    private_key: Ed25519PrivateKey

    def sign(self, key: str, payload: bytes) -> bytes:
        return self.private_key.sign(signed_bytes(key, payload))

    @property
    def public_key(self) -> str:
        return public_key_text(self.private_key.public_key())


@dataclass(frozen=True)
class TrustList:
    """Robot id -> Ed25519 public key: the only robots whose messages are accepted."""

    keys: MappingProxyType

    def public_key(self, robot: str) -> str | None:
        """``robot``'s public key as the trust file writes it, or None when it is not listed."""
        key = self.keys.get(robot)
        return None if key is None else public_key_text(key)

    def verify(self, robot: str, key: str, payload: bytes, signature: bytes | None) -> None:
        """Raise SignatureError unless ``signature`` is ``robot``'s signature of (key, payload)."""
        public_key = self.keys.get(robot)
        if public_key is None:
            raise SignatureError(f"robot {robot!r} is not in the trust list")
        if signature is None:
            raise SignatureError(f"unsigned message (robot {robot!r} must sign)")
        if len(signature) != SIGNATURE_BYTES:
            raise SignatureError(f"signature is {len(signature)} bytes, expected {SIGNATURE_BYTES}")
        try:
            public_key.verify(bytes(signature), signed_bytes(key, payload))
        except InvalidSignature:
            raise SignatureError(f"bad signature: not made with the key of robot {robot!r}, or altered") from None


def public_key_text(public_key: Ed25519PublicKey) -> str:
    """Base64 of the raw 32-byte public key, as the trust file holds it."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return base64.b64encode(raw).decode("ascii")


def _read(path, what: str) -> bytes:
    path = Path(path)
    try:
        if path.stat().st_size > MAX_KEY_FILE_BYTES:
            raise KeyFileError(f"{path}: {what} is larger than {MAX_KEY_FILE_BYTES} bytes")
        return path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None


def generate_key(path) -> Ed25519PrivateKey:
    """Write a new private key to ``path`` (created with mode 0600; an existing file is never overwritten)."""
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot create the private key: {exc.strerror or exc}") from None
    with os.fdopen(fd, "wb") as file:
        file.write(pem)
    return key


def load_signer(path, robot: str) -> Signer:
    """``robot``'s signer from a private key file written by :func:`generate_key`."""
    mode = _mode(path)
    if mode & 0o077:
        raise KeyFileError(f"{path}: private key is readable by other users (mode {mode:04o}); chmod 600 it")
    try:
        key = serialization.load_pem_private_key(_read(path, "private key"), password=None)
    except (ValueError, TypeError) as exc:
        raise KeyFileError(f"{path}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"{path}: private key is {type(key).__name__}, expected Ed25519")
    return Signer(check_robot_id(robot), key)


def _mode(path) -> int:
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the private key: {exc.strerror or exc}") from None


def _trust_entries(path) -> dict[str, str]:
    """The trust file's {robot: base64 key} mapping, checked for shape (not for key validity)."""
    try:
        document = json.loads(_read(path, "trust file"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"{path}: trust file is not JSON ({exc})") from None
    robots = document.get("robots") if isinstance(document, dict) else None
    if not isinstance(robots, dict) or not all(isinstance(v, str) for v in robots.values()):
        raise KeyFileError(f'{path}: trust file must be {{"robots": {{"<robot id>": "<base64 public key>"}}}}')
    return robots


def load_trust(path) -> TrustList:
    """The trust list of a trust file; any malformed robot id or key names itself in a KeyFileError."""
    keys = {}
    for robot, text in _trust_entries(path).items():
        try:
            raw = base64.b64decode(text, validate=True)
            keys[check_robot_id(robot)] = Ed25519PublicKey.from_public_bytes(raw)
        except (binascii.Error, ValueError, WireFormatError) as exc:
            raise KeyFileError(
                f"{path}: robot {robot!r}: not a base64 32-byte Ed25519 public key or a valid robot id ({exc})"
            ) from None
    return TrustList(MappingProxyType(keys))


def add_to_trust(path, robot: str, public_key: str) -> None:
    """Set ``robot``'s public key in the trust file ``path`` (created when absent), written atomically."""
    path = Path(path)
    robots = _trust_entries(path) if path.exists() else {}
    robots[check_robot_id(robot)] = public_key
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps({"robots": dict(sorted(robots.items()))}, indent=2) + "\n", encoding="utf-8")
    temporary.replace(path)
