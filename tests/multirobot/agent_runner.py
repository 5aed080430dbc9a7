"""Helpers of the agent tests: ``findernet agent`` processes, their JSON-lines event logs, test certificates."""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import signal
import subprocess
import sys
import time

import pytest

ENDPOINT = "tcp/127.0.0.1:{}"


class Agents:
    """Starts ``findernet agent`` processes and reads their JSON-lines event logs."""

    def __init__(self, tmp_path, weights):
        self.tmp_path, self.weights = tmp_path, weights
        self.processes: list[subprocess.Popen] = []

    def start(self, name: str, robot: str, *flags: str) -> tuple[subprocess.Popen, object]:
        events = self.tmp_path / f"{name}.jsonl"
        command = [
            sys.executable,
            "-m",
            "findernet.cli",
            "agent",
            "--robot",
            robot,
            "--weights",
            str(self.weights),
            "--threshold",
            "1e9",
            "--max-closures",
            "10",
            "--sync-period",
            "0.5",
            "--events",
            str(events),
            "--duration",
            "200",
            *flags,
        ]
        log = open(self.tmp_path / f"{name}.log", "w")
        process = subprocess.Popen(
            command, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"}
        )
        self.processes.append(process)
        return process, events

    @staticmethod
    def events(path, kind: str | None = None) -> list[dict]:
        if not path.exists():
            return []
        lines = [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]
        return [e for e in lines if kind is None or e["event"] == kind]

    def wait(self, path, predicate, timeout: float = 90.0, what: str = "event"):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = predicate(self.events(path))
            if found:
                return found
            for process in self.processes:
                if process.poll() not in (None, 0, -signal.SIGKILL, -signal.SIGTERM):
                    pytest.fail(
                        f"an agent died (rc {process.returncode}): "
                        + "".join(p.read_text()[-2000:] for p in self.tmp_path.glob("*.log"))
                    )
            time.sleep(0.2)
        pytest.fail(f"timed out waiting for {what} in {path.name}: {self.events(path)[-5:]}")

    def stop(self):
        for process in self.processes:
            if process.poll() is None:
                process.terminate()
        for process in self.processes:
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def loop_between(events, robot_1, id_1, robot_2, id_2):
    for e in events:
        if e["event"] == "loop":
            ends = {(e["query_robot"], e["query_keyframe"]), (e["match_robot"], e["match_keyframe"])}
            if ends == {(robot_1, id_1), (robot_2, id_2)}:
                return e
    return None


def write_test_certificates(folder, names) -> None:
    """A one-day test CA (``ca.pem``) and, for each name, ``NAME.pem`` / ``NAME.key``: a certificate with
    common name NAME for 127.0.0.1 and localhost, usable by a TLS server and client."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    def builder(subject: str, issuer: str, public_key):
        now = datetime.datetime.now(datetime.UTC)
        return (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
            .issuer_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer)]))
            .public_key(public_key)
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(hours=1))
            .not_valid_after(now + datetime.timedelta(days=1))
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        builder("findernet-test-ca", "findernet-test-ca", ca_key.public_key())
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    (folder / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            builder(name, "findernet-test-ca", key.public_key())
            .add_extension(
                x509.SubjectAlternativeName(
                    [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
                ),
                critical=False,
            )
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        (folder / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        (folder / f"{name}.key").write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            )
        )
