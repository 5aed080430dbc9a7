"""Authenticated exchange between agent processes on loopback: signatures and trust lists, TLS with mutual
authentication and access control, conflicting copies, bounded catch-up, and hostile queries."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from agent_runner import ENDPOINT, loop_between, write_test_certificates
from multirobot_world import free_ports, pooling_model

from findernet.cli import main
from findernet.database import PlaceDatabase
from findernet.io import Sequence
from findernet.multirobot import wire
from findernet.multirobot.agent import MAX_CATCH_UP_IDS, keyframe_key, zenoh_config
from findernet.multirobot.keyframes import make_wire_keyframes, model_fingerprint
from findernet.multirobot.signing import load_signer, load_trust

pytestmark = pytest.mark.timeout(240)
BLOCK = {"congestion_control": zenoh.CongestionControl.BLOCK}  # every message must arrive
EXAMPLE_CONFIG = Path(__file__).parents[2] / "docs" / "zenoh" / "robot-A.json5"


def _session(port: int) -> zenoh.Session:
    return zenoh.open(zenoh_config(listen=(), connect=(ENDPOINT.format(port),)))


def _wait_for_answer(session, key: str) -> list:
    """The replies to a get on ``key``, asked again until one answers (up to 60 s: a loaded machine can take longer
    than one get's timeout)."""
    deadline = time.monotonic() + 60
    while not (answers := [r.ok for r in session.get(key, timeout=5.0) if r.ok is not None]):
        assert time.monotonic() < deadline, f"nobody answered {key}"
    return answers


def _ids(events, robot: str) -> list[int]:
    return sorted(e["keyframe"] for e in events if e["event"] == "keyframe" and e["robot"] == robot)


def test_signed_exchange_refuses_forgeries_and_serves_the_genuine_peer(
    agents, robot_sequences, model_weights, tmp_path
):
    trust = tmp_path / "trust.json"
    for robot in ("A", "B", "C", "F"):  # F, the forger, has a key of its own but is not in B's trust file
        assert (
            main(
                [
                    "keys",
                    "--robot",
                    robot,
                    "--key",
                    str(tmp_path / f"{robot}.key"),
                    "--trust",
                    str(trust if robot != "F" else tmp_path / "forger.json"),
                ]
            )
            == 0
        )
    port_a, port_b = free_ports(2)
    _, events_a = agents.start(
        "A",
        "A",
        "--sequence",
        str(robot_sequences["A"]),
        "--publish",
        "--key",
        str(tmp_path / "A.key"),
        "--trust",
        str(trust),
        "--listen",
        ENDPOINT.format(port_a),
    )
    agents.wait(events_a, lambda ev: [e for e in ev if e["event"] == "own_done"], what="A's keyframes")
    state = tmp_path / "state_B"
    process_b, events_b = agents.start(
        "B",
        "B",
        "--sequence",
        str(robot_sequences["B"]),
        "--detect",
        "--state",
        str(state),
        "--key",
        str(tmp_path / "B.key"),
        "--trust",
        str(trust),
        "--listen",
        ENDPOINT.format(port_b),
        "--connect",
        ENDPOINT.format(port_a),
    )
    agents.wait(events_b, lambda ev: [e for e in ev if e["event"] == "started"], what="B up")
    forger = load_signer(tmp_path / "F.key", "F")
    (genuine,), _ = make_wire_keyframes(pooling_model(), Sequence.open(robot_sequences["A"]), [3], "A", progress=False)
    with _session(port_b) as session:
        token = session.liveliness().declare_token("findernet/B/alive/1_0a")  # "older" than B: used to stop it
        fake = json.dumps({"robot": "A", "ids": list(range(1000))}).encode()
        manifest = session.declare_queryable(
            "findernet/A/manifest",
            lambda q: q.reply("findernet/A/manifest", fake, attachment=forger.sign("findernet/A/manifest", fake)),
        )
        _wait_for_answer(session, "findernet/B/manifest")
        (reply,) = _wait_for_answer(session, "findernet/A/keyframes/*?ids=3")
        real_message, real_signature = reply.payload.to_bytes(), reply.attachment.to_bytes()
        forged = {100: None, 101: "F", 102: "replay"}
        for keyframe_id, how in forged.items():
            genuine.keyframe_id = keyframe_id
            message = wire.encode(genuine)
            key = keyframe_key("A", keyframe_id)
            if how == "replay":  # A's genuine signed keyframe 3, re-sent under another id and as robot C
                session.put(key, real_message, attachment=real_signature, **BLOCK)
                session.put(keyframe_key("C", 3), real_message, attachment=real_signature, **BLOCK)
            else:
                session.put(key, message, attachment=None if how is None else forger.sign(key, message), **BLOCK)
        genuine.robot, genuine.keyframe_id = "F", 3
        session.put(keyframe_key("F", 3), wire.encode(genuine), **BLOCK)
        loop = agents.wait(events_b, lambda ev: loop_between(ev, "B", 2, "A", 3), what="loop B/2 - A/3")
        agents.wait(events_b, lambda ev: len(_ids(ev, "A")) >= 6, what="A's 6 keyframes")
        agents.wait(  # a sync round (every 2 s) has asked A's manifest and met the fake one
            events_b,
            lambda ev: [
                e
                for e in ev
                if e["event"] == "rejected" and e["key"] == "findernet/A/manifest" and "bad signature" in e["reason"]
            ],
            what="the fake manifest refused",
        )
        (reply,) = _wait_for_answer(session, "findernet/B/loops")
        load_trust(trust).verify("B", "findernet/B/loops", reply.payload.to_bytes(), reply.attachment.to_bytes())
        manifest.undeclare()
        token.undeclare()
    events = agents.events(events_b)
    assert process_b.poll() is None, "a forged liveliness token must not stop a robot whose peers sign"
    assert [e for e in events if e["event"] == "duplicate_robot" and e["advisory"]]
    assert _ids(events, "A") == list(range(6)) and not _ids(events, "C") and not _ids(events, "F")
    assert all(e["keyframe"] < 100 for e in events if e["event"] == "keyframe")
    loops = [e for e in events if e["event"] == "loop"]
    assert loop in loops and all(max(e["query_keyframe"], e["match_keyframe"]) < 100 for e in loops)
    reasons = [e["reason"] for e in events if e["event"] == "rejected"]
    for reason in ("unsigned message", "bad signature", "robot 'F' is not in the trust list"):
        assert any(reason in r for r in reasons), (reason, reasons)
    assert sum("bad signature" in r for r in reasons) >= 4  # F's keyframe, 2 replays, every fake manifest
    assert not [e for e in events if e["event"] == "catch_up" and max(e["missing"]) >= 6]
    assert not [e for e in events if e["event"] in ("unauthenticated", "unsigned")]
    agents.stop()
    assert sorted(p.name for p in state.glob("*.sqlite")) == ["A.sqlite", "B.sqlite"]
    with PlaceDatabase(state / "A.sqlite") as database:
        assert sorted(database.ids) == list(range(6)), "forged keyframes never reach the state folder"


def _keyframe(tag: int, seed: int, timestamp: float = 1.0) -> wire.KeyframeMessage:
    latent = np.maximum(np.random.default_rng(seed).normal(size=(4, 50, 50)), 0).astype(np.float32)
    return wire.KeyframeMessage("X", 7, timestamp, latent, model_tag=tag)


def test_a_differing_second_copy_is_logged_as_a_conflict_and_the_first_kept(agents):
    (port,) = free_ports(1)
    _, events = agents.start("B", "B", "--detect", "--listen", ENDPOINT.format(port))
    tag = model_fingerprint(pooling_model())
    with _session(port) as session:
        _wait_for_answer(session, "findernet/B/manifest")
        first = wire.encode(_keyframe(tag, 1))
        for message in (first, first, wire.encode(_keyframe(tag, 2)), wire.encode(_keyframe(tag, 1, 5.0))):
            session.put(keyframe_key("X", 7), message, **BLOCK)
        conflicts = agents.wait(
            events,
            lambda ev: [e for e in ev if e["event"] == "conflict"][1:] and [e for e in ev if e["event"] == "conflict"],
            what="2 conflicts",
        )
    assert [e["fields"] for e in conflicts] == [["latent"], ["timestamp"]], "the identical copy is no conflict"
    assert _ids(agents.events(events), "X") == [7]
    assert agents.events(events, "unauthenticated"), "an agent without a trust list says so"
    assert "the multi-robot exchange is unauthenticated" in (agents.tmp_path / "B.log").read_text()


def test_catch_up_is_bounded_and_hostile_queries_stay_inside_the_callback(agents):
    (port,) = free_ports(1)
    _, events = agents.start("B", "B", "--detect", "--listen", ENDPOINT.format(port))
    requested: list[int] = []

    def serve_nothing(query):
        requested.append(len(query.parameters.get("ids").split(",")))

    manifests = {"X": list(range(100_000)), "Y": list(range(5_000)), "Z": [1, -1]}
    with _session(port) as session:
        _wait_for_answer(session, "findernet/B/manifest")
        declared = [session.declare_queryable("findernet/Y/keyframes/*", serve_nothing)]
        for robot, ids in manifests.items():
            key, payload = f"findernet/{robot}/manifest", json.dumps({"robot": robot, "ids": ids})
            declared.append(session.declare_queryable(key, lambda q, k=key, p=payload: q.reply(k, p)))
            declared.append(session.liveliness().declare_token(f"findernet/{robot}/alive/1_0a"))
        selectors = ["ids=²", "ids=1,,2", "ids=-1", "ids=99999999999", "ids=" + ",".join(map(str, range(300))), "ids"]
        for selector in selectors:
            list(session.get(f"findernet/B/keyframes/*?{selector}", timeout=2.0))
        time.sleep(3.0)  # about 6 sync periods
        _wait_for_answer(session, "findernet/B/manifest")
        for entity in declared:
            entity.undeclare()
    ev = agents.events(events)
    reasons = [e["reason"] for e in ev if e["event"] == "rejected"]
    assert any(r.startswith("oversized manifest") for r in reasons), "a 100,000-id manifest is refused whole"
    assert any(r.startswith("malformed manifest") for r in reasons), "a negative id is refused"
    catch_up = [e for e in ev if e["event"] == "catch_up"]
    assert catch_up and {e["robot"] for e in catch_up} == {"Y"}
    assert max(len(e["missing"]) for e in catch_up) <= MAX_CATCH_UP_IDS
    assert requested and max(requested) <= MAX_CATCH_UP_IDS and sum(requested) <= 10 * MAX_CATCH_UP_IDS
    assert sum(r.startswith("catch-up query") for r in reasons) == len(selectors)
    assert not [e for e in ev if e["event"] == "callback_error"]
    assert "Traceback" not in (agents.tmp_path / "B.log").read_text()


def test_tls_with_mutual_authentication_and_access_control_admits_only_the_fleet(agents, robot_sequences, tmp_path):
    certificates = tmp_path / "tls"
    certificates.mkdir()
    write_test_certificates(certificates, ["robot-A", "robot-B", "robot-C"])
    example = EXAMPLE_CONFIG.read_text().replace("/etc/findernet/tls/", f"{certificates}/")
    for robot in ("A", "B"):
        (tmp_path / f"robot-{robot}.json5").write_text(example.replace("robot-A.", f"robot-{robot}."))
    port_a, port_b, port_plain = free_ports(3)
    tls = "tls/127.0.0.1:{}"
    agents.start(
        "A",
        "A",
        "--sequence",
        str(robot_sequences["A"]),
        "--publish",
        "--zenoh-config",
        str(tmp_path / "robot-A.json5"),
        "--listen",
        tls.format(port_a),
    )
    _, events_b = agents.start(
        "B",
        "B",
        "--detect",
        "--zenoh-config",
        str(tmp_path / "robot-B.json5"),
        "--listen",
        tls.format(port_b),
        "--connect",
        tls.format(port_a),
    )
    agents.wait(events_b, lambda ev: len(_ids(ev, "A")) >= 6, what="A's keyframes over TLS")
    (genuine,), _ = make_wire_keyframes(pooling_model(), Sequence.open(robot_sequences["A"]), [3], "A", progress=False)
    genuine.keyframe_id = 50
    forged = wire.encode(genuine)
    genuine.robot, genuine.keyframe_id = "C", 1
    own = wire.encode(genuine)
    (tmp_path / "robot-C.json5").write_text(example.replace("robot-A.", "robot-C."))
    no_certificate = json.dumps(
        {
            "mode": "peer",
            "listen": {"endpoints": []},
            "connect": {"endpoints": [tls.format(port_b)]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": str(certificates / "ca.pem")}}},
        }
    )
    configs = [
        zenoh.Config.from_json5(no_certificate),
        zenoh_config(listen=(), connect=(ENDPOINT.format(port_b),)),
    ]  # plain TCP to a TLS port
    robot_c = zenoh_config(
        listen=(tls.format(port_plain),), connect=(tls.format(port_b),), file=tmp_path / "robot-C.json5"
    )
    sessions = [zenoh.open(config) for config in configs]
    try:
        for session in sessions:
            session.put("findernet/A/keyframes/60", forged, **BLOCK)
        with zenoh.open(robot_c) as session:  # a fleet member (valid certificate) publishing as another robot
            deadline = time.monotonic() + 30
            while not session.info.peers_zid():
                assert time.monotonic() < deadline, "robot C's certificate was refused"
                time.sleep(0.1)
            session.put("findernet/A/keyframes/50", forged, **BLOCK)
            session.put("findernet/C/keyframes/1", own, **BLOCK)  # under its own id: allowed
            agents.wait(events_b, lambda ev: _ids(ev, "C"), what="robot C's own keyframe")
    finally:
        for session in sessions:
            session.close()
    events = agents.events(events_b)
    assert _ids(events, "A") == list(range(6)) and _ids(events, "C") == [1]
    assert not [e for e in events if e["event"] == "rejected"], "the denied messages never reach the agent"
