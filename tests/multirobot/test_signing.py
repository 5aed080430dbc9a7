"""Signatures on multi-robot messages: what they cover, their cost, and the key and trust files."""

from __future__ import annotations

import base64
import json
import os
import statistics
import time

import numpy as np
import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from findernet.errors import AgentError, KeyFileError, SignatureError
from findernet.multirobot import wire
from findernet.multirobot.agent import keyframe_key, zenoh_config
from findernet.multirobot.signing import add_to_trust, generate_key, load_signer, load_trust, public_key_text


@pytest.fixture
def fleet(tmp_path):
    """Keys of robots A and B, both in one trust file, and a real encoded keyframe of A."""
    signers = {}
    for robot in ("A", "B"):
        key = generate_key(tmp_path / f"{robot}.key")
        add_to_trust(tmp_path / "trust.json", robot, public_key_text(key.public_key()))
        signers[robot] = load_signer(tmp_path / f"{robot}.key", robot)
    latent = np.maximum(np.random.default_rng(3).normal(size=(4, 50, 50)), 0).astype(np.float32)
    message = wire.encode(wire.KeyframeMessage("A", 7, 1.5, latent, model_tag=0x1234))
    return signers, load_trust(tmp_path / "trust.json"), message


def test_signature_covers_robot_keyframe_id_and_payload(fleet):
    signers, trust, message = fleet
    key = keyframe_key("A", 7)
    signature = signers["A"].sign(key, message)
    trust.verify("A", key, message, signature)
    tampered = bytearray(message)
    tampered[40] ^= 1
    cases = {
        "unsigned": ("A", key, message, None),
        "altered payload": ("A", key, bytes(tampered), signature),
        "replayed under another id": ("A", keyframe_key("A", 8), message, signature),
        "replayed as another robot": ("B", keyframe_key("B", 7), message, signature),
        "signed by another robot": ("A", key, message, signers["B"].sign(key, message)),
        "truncated signature": ("A", key, message, signature[:-1]),
        "robot outside the trust list": ("C", keyframe_key("C", 7), message, signature),
    }
    for what, args in cases.items():
        with pytest.raises(SignatureError):
            trust.verify(*args)
            pytest.fail(what)


def test_signing_and_checking_a_keyframe_costs_well_under_a_millisecond(fleet):
    signers, trust, message = fleet
    key = keyframe_key("A", 7)
    times = []
    for _ in range(200):
        start = time.perf_counter()
        trust.verify("A", key, message, signers["A"].sign(key, message))
        times.append(time.perf_counter() - start)
    median = statistics.median(times)
    print(f"sign + verify of a {len(message)}-byte keyframe: median {median * 1e6:.0f} us over 200")
    assert median < 1e-3


def test_generated_key_is_private_and_never_overwritten(tmp_path):
    path = tmp_path / "A.key"
    generate_key(path)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert path.read_bytes().startswith(b"-----BEGIN PRIVATE KEY-----")
    with pytest.raises(KeyFileError, match="cannot create"):
        generate_key(path)


def _ec_key(path):
    pem = ec.generate_private_key(ec.SECP256R1()).private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    path.write_bytes(pem)
    path.chmod(0o600)


@pytest.mark.parametrize(
    "setup, message",
    [
        (lambda p: None, "cannot read the private key"),
        (lambda p: (p.write_text("not a key"), p.chmod(0o600)), "not an unencrypted PEM private key"),
        (lambda p: (generate_key(p), p.chmod(0o644)), "readable by other users (mode 0644)"),
        (_ec_key, "expected Ed25519"),
    ],
)
def test_bad_private_key_files_raise_one_line_errors(tmp_path, setup, message):
    path = tmp_path / "robot.key"
    setup(path)
    with pytest.raises(KeyFileError, match=message.replace("(", r"\(").replace(")", r"\)")) as error:
        load_signer(path, "A")
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "cannot read the trust file"),
        ("{not json", "trust file is not JSON"),
        ('{"A": "key"}', 'trust file must be {"robots"'),
        ('{"robots": {"A": 5}}', 'trust file must be {"robots"'),
        ('{"robots": {"A": "not base64!"}}', "robot 'A': not a base64 32-byte Ed25519 public key"),
        ('{"robots": {"A": "' + base64.b64encode(b"short").decode() + '"}}', "robot 'A'"),
        ('{"robots": {"A/b": "' + base64.b64encode(bytes(32)).decode() + '"}}', "robot 'A/b'"),
    ],
)
def test_bad_trust_files_raise_one_line_errors(tmp_path, content, message):
    path = tmp_path / "trust.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(KeyFileError) as error:
        load_trust(path)
    assert message in str(error.value) and "\n" not in str(error.value)


def test_keys_command_writes_the_key_and_the_trust_entry(tmp_path, capsys):
    from findernet.cli import main

    trust = tmp_path / "trust.json"
    for robot in ("A", "B"):
        assert main(["keys", "--robot", robot, "--key", str(tmp_path / f"{robot}.key"), "--trust", str(trust)]) == 0
    document = json.loads(trust.read_text())
    assert sorted(document["robots"]) == ["A", "B"]
    assert document["robots"]["A"] in capsys.readouterr().out.splitlines()[0]
    assert load_signer(tmp_path / "A.key", "A").public_key == document["robots"]["A"]
    assert main(["keys", "--robot", "A", "--key", str(tmp_path / "A.key")]) == 2
    assert "cannot create the private key" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--key", "missing.key"], "missing.key: cannot read the private key"),
        (["--trust", "missing.json"], "missing.json: cannot read the trust file"),
        (["--key", "A.key", "--trust", "other.json"], "robot 'A' is listed with another public key"),
        (["--zenoh-config", "missing.json5"], "missing.json5: not a usable Zenoh configuration"),
    ],
)
def test_agent_command_rejects_bad_key_trust_and_zenoh_files(
    tmp_path, flags, message, model_weights, capsys, monkeypatch
):
    from findernet.cli import main

    monkeypatch.chdir(tmp_path)
    generate_key(tmp_path / "A.key")
    add_to_trust(tmp_path / "other.json", "A", public_key_text(generate_key(tmp_path / "other.key").public_key()))
    assert main(["agent", "--weights", str(model_weights), "--duration", "1", "--robot", "A", "--detect", *flags]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert message in error[-1], error


def test_zenoh_config_file_settings_stand_unless_flags_override_them(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text(
        '{mode: "peer", listen: {endpoints: ["tls/127.0.0.1:7447"]}, // comment\n'
        "transport: {link: {tls: {enable_mtls: true}}}}"
    )
    config = zenoh_config(file=path)
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    config = zenoh_config(listen=("tls/127.0.0.1:7448",), connect=("tls/127.0.0.1:7449",), file=path)
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/127.0.0.1:7448"]
    assert json.loads(config.get_json("connect/endpoints")) == ["tls/127.0.0.1:7449"]
    path.write_text("{mode: ")
    with pytest.raises(AgentError, match="not a usable Zenoh configuration"):
        zenoh_config(file=path)
