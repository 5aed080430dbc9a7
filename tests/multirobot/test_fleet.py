"""A small fleet on loopback Zenoh: a late agent catches up from three serving peers exactly once, an agent
killed mid catch-up resumes from its state folder, requesting only what it lacks (benchmarks/fleet.py at small
size), and agents in client mode catch up through a Zenoh router."""

from __future__ import annotations

import json
import signal
import time
from collections import Counter

import pytest
import zenoh
from agent_runner import ENDPOINT
from multirobot_world import free_ports, pooling_model

from findernet.database import PlaceDatabase
from findernet.multirobot.synthetic import fill_state

pytestmark = pytest.mark.timeout(240)
ROBOTS, KEYFRAMES = ("P0", "P1", "P2"), 50


def _received(events) -> Counter:
    return Counter((e["robot"], e["keyframe"]) for e in events if e["event"] == "keyframe")


def test_a_late_agent_gets_every_keyframe_once_and_a_killed_one_resumes(agents, tmp_path):
    model = pooling_model()
    ports = free_ports(len(ROBOTS))
    expected = {(robot, i) for robot in ROBOTS for i in range(KEYFRAMES)}
    for k, (robot, port) in enumerate(zip(ROBOTS, ports, strict=True)):
        fill_state(model, tmp_path / robot, robot, KEYFRAMES, seed=k)
        agents.start(robot, robot, "--publish", "--state", str(tmp_path / robot), "--listen", ENDPOINT.format(port))
    connect = [flag for port in ports for flag in ("--connect", ENDPOINT.format(port))]

    def complete(before=frozenset()):
        return lambda ev: set(_received(ev)) | before >= expected

    _, events = agents.start("late", "F", "--detect", *connect)
    agents.wait(events, complete(), what="every peer's keyframes")
    time.sleep(1.5)  # a few more sync rounds: nothing may arrive twice
    ev = agents.events(events)
    assert set(_received(ev)) == expected and max(_received(ev).values()) == 1
    assert {e["via"] for e in ev if e["event"] == "keyframe"} == {"query"}
    assert all(e["bytes"] <= 2048 for e in ev if e["event"] == "keyframe")

    state = tmp_path / "state_L"
    first, events_1 = agents.start("L1", "L", "--detect", "--state", str(state), "--catch-up-rate", "10", *connect)
    agents.wait(events_1, lambda ev: len(_received(ev)) >= 30, what="30 keyframes")
    first.send_signal(signal.SIGKILL)
    first.wait(10)
    requested_1 = [e for e in agents.events(events_1) if e["event"] == "catch_up"]
    assert max(len(e["missing"]) for e in requested_1) <= 10, "--catch-up-rate 10: at most 10 ids per request"
    _, events_2 = agents.start("L2", "L", "--detect", "--state", str(state), *connect)
    agents.wait(events_2, lambda ev: [e for e in ev if e["event"] == "started"], what="the restarted agent")
    restored = {(e["robot"], i) for e in agents.events(events_2, "restored") for i in e["ids"]}
    agents.wait(events_2, complete(restored), what="the rest of the keyframes after the restart")
    time.sleep(1.5)
    ev = agents.events(events_2)
    received = _received(ev)
    requested = [(e["robot"], i) for e in ev if e["event"] == "catch_up" for i in e["missing"]]
    assert 30 <= len(restored) < len(expected), "what was stored before the kill is restored"
    assert not restored & set(requested), "the restarted agent asks only for what it lacks"
    assert not restored & set(received) and max(received.values()) == 1
    assert restored | set(received) == expected
    agents.stop()
    for robot in ROBOTS:
        with PlaceDatabase(state / f"{robot}.sqlite") as database:
            assert sorted(database.ids) == list(range(KEYFRAMES))


def test_agents_in_client_mode_catch_up_through_a_zenoh_router(agents, tmp_path):
    """The deployment topology of docs/multirobot-fleet.md on loopback: a session in router mode (the routing
    zenohd runs; the Python package ships no zenohd) and every agent its client."""
    (port,) = free_ports(1)
    router = zenoh.open(
        zenoh.Config.from_json5(
            json.dumps(
                {
                    "mode": "router",
                    "listen": {"endpoints": [ENDPOINT.format(port)]},
                    "connect": {"endpoints": []},
                    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                }
            )
        )
    )
    client = ("--mode", "client", "--connect", ENDPOINT.format(port))
    try:
        for k, robot in enumerate(ROBOTS[:2]):
            fill_state(pooling_model(), tmp_path / robot, robot, 20, seed=k)
            agents.start(robot, robot, "--publish", "--state", str(tmp_path / robot), *client)
        _, events = agents.start("late", "L", "--detect", *client)
        expected = {(robot, i) for robot in ROBOTS[:2] for i in range(20)}
        agents.wait(events, lambda ev: set(_received(ev)) >= expected, what="both robots' keyframes via the router")
        time.sleep(1.0)
        assert max(_received(agents.events(events)).values()) == 1
    finally:
        agents.stop()
        router.close()
