"""Agents as separate processes on loopback Zenoh: inter-robot loops, catch-up, malformed input, duplicate ids."""

from __future__ import annotations

import json
import signal
import time
import zlib

import numpy as np
import pytest
import zenoh
from agent_runner import ENDPOINT, loop_between
from multirobot_world import free_ports, pooling_model

from findernet.config import SubmapConfig
from findernet.geometry import pose_error, relative_pose
from findernet.io import Sequence
from findernet.multirobot import wire
from findernet.multirobot.agent import AgentOptions, zenoh_config
from findernet.multirobot.keyframes import model_fingerprint

pytestmark = pytest.mark.timeout(240)


def _check_pose(loop, sequences):
    """The loop's T (match points -> query frame) agrees with the ground truth of the two sequences."""
    query = Sequence.open(sequences[loop["query_robot"]]).poses[loop["query_keyframe"]]
    match = Sequence.open(sequences[loop["match_robot"]]).poses[loop["match_keyframe"]]
    metres, degrees = pose_error(np.array(loop["T"]), relative_pose(query, match))
    assert metres < 1.5 and degrees < 5.0, (metres, degrees)


def test_two_agents_find_the_planted_loop_and_a_late_agent_catches_up(agents, robot_sequences):
    port_a, port_b = free_ports(2)
    _, events_a = agents.start(
        "A", "A", "--sequence", str(robot_sequences["A"]), "--publish", "--listen", ENDPOINT.format(port_a)
    )
    agents.wait(events_a, lambda ev: [e for e in ev if e["event"] == "own_done"], what="A's keyframes")
    _, events_b = agents.start(
        "B",
        "B",
        "--sequence",
        str(robot_sequences["B"]),
        "--detect",
        "--listen",
        ENDPOINT.format(port_b),
        "--connect",
        ENDPOINT.format(port_a),
    )
    loop = agents.wait(events_b, lambda ev: loop_between(ev, "B", 2, "A", 3), what="loop B/2 - A/3")
    _check_pose(loop, robot_sequences)
    agents.wait(events_b, lambda ev: len([e for e in ev if e["event"] == "keyframe"]) >= 6, what="6 keyframes")
    time.sleep(1.5)  # a few more catch-up rounds: nothing may arrive twice
    received = agents.events(events_b, "keyframe")
    assert sorted(e["keyframe"] for e in received) == list(range(6)), "late agent must get every keyframe once"
    assert {e["via"] for e in received} == {"query"}, "A published before B started: all came by catch-up"
    assert all(e["bytes"] <= 2048 for e in received)
    with zenoh.open(zenoh_config(listen=(), connect=(ENDPOINT.format(port_b),))) as session:
        deadline, loops = time.monotonic() + 20, []
        while not loops and time.monotonic() < deadline:
            for reply in session.get("findernet/B/loops", timeout=3.0):
                if reply.ok is not None:
                    loops = json.loads(reply.ok.payload.to_bytes())
        assert loop_between([{"event": "loop", **record} for record in loops], "B", 2, "A", 3)


def test_an_agent_publishes_centred_submap_keyframes_once_their_later_scans_arrived(agents, robot_sequences):
    flags = ["--sequence", str(robot_sequences["A"]), "--publish", "--period", "0.4"]
    _, events = agents.start("A", "A", *flags, "--submap-scans", "5", "--submap-centred")
    agents.wait(events, lambda ev: [e for e in ev if e["event"] == "own_done"], what="A's keyframes")
    started, *_ = agents.events(events, "started")
    assert started["keyframe_lag_s"] == 0.8  # the last of 5 centred scans comes 2 scans (2 x 0.4 s) later
    published = agents.events(events, "published")
    assert [e["keyframe"] for e in published] == list(range(6))
    assert published[0]["time"] - started["time"] >= 0.8


def test_three_agents_find_both_planted_loops(agents, robot_sequences):
    port_a, port_b, port_c = free_ports(3)
    _, events_a = agents.start(
        "A", "A", "--sequence", str(robot_sequences["A"]), "--detect", "--listen", ENDPOINT.format(port_a)
    )
    for name, port in (("B", port_b), ("C", port_c)):
        agents.start(
            name,
            name,
            "--sequence",
            str(robot_sequences[name]),
            "--publish",
            "--listen",
            ENDPOINT.format(port),
            "--connect",
            ENDPOINT.format(port_a),
        )
    both = agents.wait(
        events_a,
        lambda ev: (
            (loop_between(ev, "A", 3, "B", 2), loop_between(ev, "A", 1, "C", 1))
            if loop_between(ev, "A", 3, "B", 2) and loop_between(ev, "A", 1, "C", 1)
            else None
        ),
        what="loops A/3 - B/2 and A/1 - C/1",
    )
    for loop in both:
        _check_pose(loop, robot_sequences)
    far = [
        e
        for e in agents.events(events_a, "loop")
        if "B" in (e["query_robot"], e["match_robot"]) and 2 not in (e["query_keyframe"], e["match_keyframe"])
    ]
    assert not far, f"B's other scans are 90 m away from A's: no loop expected, got {far}"


def test_killed_and_restarted_agent_catches_up_without_gaps_or_duplicates(agents, robot_sequences, tmp_path):
    port_a, port_b = free_ports(2)
    _, events_a = agents.start(
        "A",
        "A",
        "--sequence",
        str(robot_sequences["A"]),
        "--publish",
        "--period",
        "1.0",
        "--listen",
        ENDPOINT.format(port_a),
    )
    state = tmp_path / "state_B"
    first, events_1 = agents.start(
        "B1",
        "B",
        "--detect",
        "--state",
        str(state),
        "--listen",
        ENDPOINT.format(port_b),
        "--connect",
        ENDPOINT.format(port_a),
    )
    agents.wait(events_1, lambda ev: len([e for e in ev if e["event"] == "keyframe"]) >= 2, what="2 keyframes")
    first.send_signal(signal.SIGKILL)
    first.wait(10)
    _, events_2 = agents.start(
        "B2",
        "B",
        "--detect",
        "--state",
        str(state),
        "--listen",
        ENDPOINT.format(port_b),
        "--connect",
        ENDPOINT.format(port_a),
    )
    agents.wait(events_a, lambda ev: [e for e in ev if e["event"] == "own_done"], what="A done")

    def complete(ev):
        restored = [i for e in ev if e["event"] == "restored" and e["robot"] == "A" for i in e["ids"]]
        received = [e["keyframe"] for e in ev if e["event"] == "keyframe"]
        return (restored, received) if len(restored) + len(received) >= 6 else None

    restored, received = agents.wait(events_2, complete, what="all 6 keyframes after the restart")
    time.sleep(1.5)  # a few more sync rounds: nothing may arrive twice
    received = [e["keyframe"] for e in agents.events(events_2, "keyframe")]
    assert len(restored) >= 2, "the keyframes stored before the kill are restored from the state folder"
    assert sorted(restored + received) == list(range(6)), (restored, received)


def _malformed_batch(valid: bytes, n: int, seed: int = 0) -> list[bytes]:
    """Seeded corruptions: flips, truncations, insertions, garbage, re-CRC'd structural damage."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        data = bytearray(valid)
        kind = k % 4
        if kind == 0:
            for i in rng.integers(0, len(data), rng.integers(1, 6)):
                data[i] ^= int(rng.integers(1, 256))
        elif kind == 1:
            data = data[: int(rng.integers(0, len(data) - 1))]
        elif kind == 2:
            data = bytearray(rng.integers(0, 256, int(rng.integers(1, 600)), dtype=np.uint8).tobytes())
        else:
            body = data[:-4]
            body[int(rng.integers(4, 60))] ^= int(rng.integers(1, 256))
            data = body + zlib.crc32(bytes(body)).to_bytes(4, "little")
            if wire_ok(bytes(data)):
                data = data[:-5]
        out.append(bytes(data))
    return out


def wire_ok(message: bytes) -> bool:
    try:
        wire.decode(message)
    except wire.WireFormatError:
        return False
    return True


def test_malformed_and_oversized_messages_are_rejected_and_the_agent_keeps_serving(agents):
    (port,) = free_ports(1)
    _, events = agents.start("B", "B", "--detect", "--listen", ENDPOINT.format(port))
    tag = model_fingerprint(pooling_model())
    latent = np.maximum(np.random.default_rng(1).normal(size=(4, 50, 50)), 0).astype(np.float32)
    valid = wire.encode(wire.KeyframeMessage("X", 7, 1.0, latent, model_tag=tag))
    batch = _malformed_batch(valid, 1000)
    assert not any(wire_ok(m) for m in batch)
    with zenoh.open(zenoh_config(listen=(), connect=(ENDPOINT.format(port),))) as session:
        deadline = time.monotonic() + 60
        while not [r for r in session.get("findernet/B/manifest", timeout=2.0) if r.ok is not None]:
            assert time.monotonic() < deadline, "agent B never answered"
        block = {"congestion_control": zenoh.CongestionControl.BLOCK}  # every message must arrive
        for i, message in enumerate(batch):
            session.put(f"findernet/X/keyframes/{i}", message, **block)
        session.put("findernet/X/keyframes/5000", b"\0" * (wire.MAX_MESSAGE_BYTES + 1), **block)
        session.put("findernet/X/keyframes/not-a-number", valid, **block)
        session.put("findernet/X/keyframes/8", valid, **block)  # valid bytes under another keyframe's key
        reshaped = wire.encode(wire.KeyframeMessage("X", 9, 1.0, latent.reshape(4, 25, 100), model_tag=tag))
        session.put("findernet/X/keyframes/9", reshaped, **block)  # well-formed, but not this model's shape
        session.put("findernet/X/keyframes/7", valid, **block)
        agents.wait(
            events,
            lambda ev: [e for e in ev if e["event"] == "keyframe" and e["keyframe"] == 7],
            what="the valid keyframe after the malformed batch",
        )
    rejected = agents.events(events, "rejected")
    assert len(rejected) >= 1000 + 4
    assert all(e["reason"] for e in rejected)
    assert any(e["reason"].startswith("oversized message") and e["bytes"] > wire.MAX_MESSAGE_BYTES for e in rejected)
    assert any("published under" in e["reason"] for e in rejected)
    assert any(e["reason"].startswith("latent shape (4, 25, 100)") for e in rejected)


def test_two_agents_with_the_same_robot_id_give_a_clear_error(agents, robot_sequences):
    (port,) = free_ports(1)
    _, events = agents.start(
        "A1", "A", "--sequence", str(robot_sequences["A"]), "--publish", "--listen", ENDPOINT.format(port)
    )
    agents.wait(events, lambda ev: [e for e in ev if e["event"] == "started"], what="first agent A")
    second, _ = agents.start("A2", "A", "--detect", "--connect", ENDPOINT.format(port))
    agents.processes.remove(second)
    assert second.wait(90) == 2
    output = (agents.tmp_path / "A2.log").read_text()
    assert "robot id 'A' is already used by another agent" in output
    assert agents.processes[0].poll() is None, "the first agent keeps running"


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--robot", "A", "--publish"], "--publish needs --sequence"),
        (["--robot", "A"], "give --publish, --detect or both"),
        (["--robot", "A/b", "--detect"], "robot id 'A/b'"),
        (["--robot", "A", "--detect", "--connect", "http://127.0.0.1:7447"], "bad Zenoh endpoint"),
        (["--robot", "A", "--detect", "--mode", "client"], "client mode needs"),
    ],
)
def test_agent_command_rejects_bad_options_clearly(flags, message, model_weights, capsys):
    from findernet.cli import main

    assert main(["agent", "--weights", str(model_weights), "--duration", "1", *flags]) == 2
    assert message in capsys.readouterr().err


def test_agent_refuses_submap_keyframes_without_poses(tmp_path, robot_sequences, model_weights, capsys):
    from findernet.cli import main

    (tmp_path / "velodyne").mkdir()
    scan = Sequence.open(robot_sequences["A"]).scan_paths[0]
    (tmp_path / "velodyne" / scan.name).write_bytes(scan.read_bytes())
    assert (
        main(
            [
                "agent",
                "--weights",
                str(model_weights),
                "--duration",
                "1",
                "--robot",
                "A",
                "--publish",
                "--sequence",
                str(tmp_path),
                "--submap-scans",
                "2",
            ]
        )
        == 2
    )
    assert "--submap-scans 2 needs the robot's poses" in capsys.readouterr().err
    # a centred keyframe waits for its last scan, 9 x 2 scans later, at 2 scans per 0.5 s keyframe period
    centred = AgentOptions(robot="A", period=0.5, every=2, submap=SubmapConfig(scans=20, step=2, centred=True))
    assert centred.keyframe_lag == 4.5
    assert AgentOptions(robot="A", period=0.5, submap=SubmapConfig(scans=20, step=2)).keyframe_lag == 0.0
