"""A fleet on loopback Zenoh: a late robot catches up from its peers' queryables, fresh and after a kill.

    python benchmarks/fleet.py [--peers 10] [--keyframes 1000] [--kill-at 0.5] [--signed] [--out result.json]

``--peers`` serving agent processes (peer mode, each listening on its own tcp/127.0.0.1 port, multicast
scouting off) each serve ``--keyframes`` synthetic keyframes from a pre-filled state folder
(findernet.multirobot.synthetic: valid wire keyframes, no scans). Then a late agent (``--detect``,
connected to every peer) joins with an empty state folder and catches up. Measured: seconds from its
Zenoh session being up (and from its process start) until it holds every keyframe, keyframes missing and
received twice, bytes per keyframe (the wire message, and everything its TCP sockets received divided
by the keyframes), catch-up requests and their sizes, memory (peak RSS) of the late agent and the peers,
load average. Resume: a second late agent is killed (SIGKILL) once it holds ``--kill-at`` of the fleet's
keyframes and restarted on its state folder; it must request only the keyframes it lacks.
``--signed``: every agent signs (``--key``) and checks (``--trust``) as in a deployment.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from findernet.cli import main as findernet_cli
from findernet.database import PlaceDatabase
from findernet.multirobot.keyframes import get_model
from findernet.multirobot.synthetic import fill_state
from findernet.runtime import __version__

ENDPOINT = "tcp/127.0.0.1:{}"


def free_ports(n: int) -> list[int]:
    """n distinct free TCP ports on the loopback interface."""
    sockets = [socket.socket() for _ in range(n)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


class AgentProcess:
    """One ``findernet agent`` process and its JSON-lines event log, read incrementally."""

    def __init__(self, folder: Path, name: str, flags: list[str]):
        self.events_path = folder / f"{name}.jsonl"
        self.log_path = folder / f"{name}.log"
        self.events: list[dict] = []
        self._offset = 0
        self.spawned = time.time()
        with open(self.log_path, "w") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "findernet.cli", "agent", "--events", str(self.events_path), *flags],
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**os.environ, "OMP_NUM_THREADS": "1"},
            )

    def poll(self) -> list[dict]:
        """Events written since the last call (complete lines only)."""
        if not self.events_path.exists():
            return []
        with open(self.events_path, "rb") as f:
            f.seek(self._offset)
            data = f.read()
        end = data.rfind(b"\n") + 1
        self._offset += end
        new = [json.loads(line) for line in data[:end].splitlines()]
        self.events += new
        return new

    def of(self, kind: str) -> list[dict]:
        return [e for e in self.events if e["event"] == kind]

    def check_alive(self) -> None:
        if self.process.poll() is not None:
            raise SystemExit(f"agent died (rc {self.process.returncode}): {self.log_path.read_text()[-2000:]}")

    def memory_mb(self) -> dict:
        """Resident and peak resident memory (MiB) from /proc."""
        status = Path(f"/proc/{self.process.pid}/status").read_text()
        values = {k: int(re.search(rf"{k}:\s+(\d+) kB", status).group(1)) / 1024 for k in ("VmRSS", "VmHWM")}
        return {"rss_mb": round(values["VmRSS"], 1), "peak_rss_mb": round(values["VmHWM"], 1)}

    def tcp_bytes_received(self) -> int:
        """Bytes this process's TCP sockets received (``ss -ti``: bytes_received), Zenoh framing included."""
        out = subprocess.run(["ss", "-tinpH"], capture_output=True, text=True, check=True).stdout
        total, mine = 0, False
        for line in out.splitlines():
            if not line[:1].isspace():
                mine = f"pid={self.process.pid}," in line
            elif mine and (found := re.search(r"bytes_received:(\d+)", line)):
                total += int(found.group(1))
        return total

    def stop(self, sig=signal.SIGTERM) -> None:
        if self.process.poll() is None:
            self.process.send_signal(sig)
        try:
            self.process.wait(30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def wait_for(agent: AgentProcess, done, timeout: float, what: str, others=()):
    """Poll the agent's events until ``done(agent)`` is truthy; every agent must stay alive meanwhile."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        agent.poll()
        found = done(agent)
        if found:
            return found
        for process in (agent, *others):
            process.check_alive()
        time.sleep(0.05)
    raise SystemExit(f"timed out after {timeout:.0f} s waiting for {what} ({agent.log_path})")


def received(agent: AgentProcess) -> Counter:
    return Counter((e["robot"], e["keyframe"]) for e in agent.of("keyframe"))


def restored(agent: AgentProcess) -> set:
    return {(e["robot"], i) for e in agent.of("restored") for i in e["ids"]}


def stored_ids(state: Path) -> Counter:
    """(robot, id) of every keyframe in a late agent's state folder (each store opened, checked, closed)."""
    held = Counter()
    for path in sorted(state.glob("*.sqlite")):
        with PlaceDatabase(path) as database:
            held.update((path.stem, int(i)) for i in database.ids)
    return held


def late_agent(folder: Path, name: str, state: Path, ports: list[int], args, extra: list[str]) -> AgentProcess:
    flags = [
        "--robot",
        "LATE",
        "--detect",
        "--state",
        str(state),
        "--listen",
        ENDPOINT.format(0),
        "--sync-period",
        str(args.sync_period),
        "--catch-up-rate",
        str(args.catch_up_rate),
        *extra,
    ]
    for port in ports:
        flags += ["--connect", ENDPOINT.format(port)]
    return AgentProcess(folder, name, flags)


def catch_up_figures(agent: AgentProcess, expected: set, before: set = frozenset()) -> dict:
    """Timing and exactly-once figures of one late-agent run, from its events."""
    counts = received(agent)
    started = agent.of("started")[0]["time"]
    keyframes = agent.of("keyframe")
    requests = agent.of("catch_up")
    requested = [(e["robot"], i) for e in requests for i in e["missing"]]
    done = max(e["time"] for e in keyframes) if keyframes else started
    sizes = [e["bytes"] for e in keyframes]
    return {
        "received": len(counts),
        "restored": len(before),
        "missing": len(expected - set(counts) - before),
        "received_twice": sum(n > 1 for n in counts.values()),
        "received_again_after_restore": len(set(counts) & before),
        "requested": len(requested),
        "requested_twice": sum(n > 1 for n in Counter(requested).values()),
        "requested_but_restored": len(set(requested) & before),
        "requests": len(requests),
        "max_ids_per_request": max((len(e["missing"]) for e in requests), default=0),
        "seconds_from_session": round(done - started, 2),
        "seconds_from_process_start": round(done - agent.spawned, 2),
        "keyframes_per_s": round(len(counts) / max(done - started, 1e-9), 1),
        "wire_bytes_mean": round(sum(sizes) / max(len(sizes), 1), 1),
        "wire_bytes_max": max(sizes, default=0),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--peers", type=int, default=10, help="serving agents (default 10)")
    parser.add_argument("--keyframes", type=int, default=1000, help="keyframes each peer serves (default 1000)")
    parser.add_argument(
        "--kill-at",
        type=float,
        default=0.5,
        help="fraction of the fleet's keyframes held when the resumed agent is killed (default 0.5)",
    )
    parser.add_argument("--sync-period", type=float, default=2.0, help="agents' --sync-period (default 2)")
    parser.add_argument("--catch-up-rate", type=float, default=500.0, help="agents' --catch-up-rate (default 500)")
    parser.add_argument("--signed", action="store_true", help="sign and verify every message (--key, --trust)")
    parser.add_argument("--timeout", type=float, default=300.0, help="s allowed per phase (default 300)")
    parser.add_argument(
        "--work", type=Path, default=None, help="folder for state, logs and events (default: a temporary one)"
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON")
    args = parser.parse_args(argv)
    folder = args.work or Path(tempfile.mkdtemp(prefix="findernet-fleet-"))
    folder.mkdir(parents=True, exist_ok=True)
    robots = [f"P{k:02d}" for k in range(args.peers)]
    expected = {(robot, i) for robot in robots for i in range(args.keyframes)}
    results = {
        "peers": args.peers,
        "keyframes_per_peer": args.keyframes,
        "sync_period_s": args.sync_period,
        "catch_up_rate_per_peer": args.catch_up_rate,
        "signed": args.signed,
        "cpus": os.cpu_count(),
        "findernet_version": __version__,
        "load_average": {"start": os.getloadavg()},
    }

    started = time.perf_counter()
    model = get_model("cpu")
    for k, robot in enumerate(robots):
        fill_state(model, folder / "peers" / robot, robot, args.keyframes, seed=k)
    results["generate_s"] = round(time.perf_counter() - started, 1)
    signing = {}
    if args.signed:
        trust = folder / "trust.json"
        for robot in [*robots, "LATE"]:
            if (
                findernet_cli(["keys", "--robot", robot, "--key", str(folder / f"{robot}.key"), "--trust", str(trust)])
                != 0
            ):
                return 2
            signing[robot] = ["--key", str(folder / f"{robot}.key"), "--trust", str(trust)]
    print(
        f"fleet benchmark: {args.peers} peers x {args.keyframes} synthetic keyframes (generated in "
        f"{results['generate_s']} s), {'signed' if args.signed else 'unsigned'}, work folder {folder}"
    )

    ports = free_ports(args.peers)
    peers = [
        AgentProcess(
            folder,
            robot,
            [
                "--robot",
                robot,
                "--publish",
                "--state",
                str(folder / "peers" / robot),
                "--listen",
                ENDPOINT.format(port),
                "--sync-period",
                str(args.sync_period),
                *signing.get(robot, []),
            ],
        )
        for robot, port in zip(robots, ports, strict=True)
    ]
    try:
        started = time.perf_counter()
        for peer in peers:
            wait_for(peer, lambda a: a.of("started"), args.timeout, "a peer's start", peers)
        results["peers_up_s"] = round(time.perf_counter() - started, 1)
        results["peer_memory_mb"] = [peer.memory_mb() for peer in peers]
        results["load_average"]["peers_up"] = os.getloadavg()
        print(f"{args.peers} peers serving after {results['peers_up_s']} s")

        def complete(before=frozenset()):
            return lambda a: len(set(received(a)) | before) >= len(expected)

        late = late_agent(folder, "late", folder / "late", ports, args, signing.get("LATE", []))
        wait_for(late, complete(), args.timeout, "the late agent's catch-up", peers)
        time.sleep(2 * args.sync_period)  # more sync rounds: nothing may arrive twice
        late.poll()
        fresh = catch_up_figures(late, expected)
        fresh["tcp_bytes_received"] = late.tcp_bytes_received()
        fresh["tcp_bytes_per_keyframe"] = round(fresh["tcp_bytes_received"] / len(expected), 1)
        fresh.update(late.memory_mb())
        results["load_average"]["fresh_done"] = os.getloadavg()
        late.stop()
        stored = stored_ids(folder / "late")
        fresh["stored"], fresh["stored_twice"] = len(stored), sum(n > 1 for n in stored.values())
        fresh["stored_missing"] = len(expected - set(stored))
        results["fresh"] = fresh

        state = folder / "resumed"
        first = late_agent(folder, "resume-1", state, ports, args, signing.get("LATE", []))
        wait_for(
            first,
            lambda a: len(received(a)) >= args.kill_at * len(expected),
            args.timeout,
            "the first half of the catch-up",
            peers,
        )
        first.stop(signal.SIGKILL)
        killed = {"received_before_kill": len(received(first)), "stored_at_kill": len(stored_ids(state))}
        second = late_agent(folder, "resume-2", state, ports, args, signing.get("LATE", []))
        wait_for(second, lambda a: a.of("started"), args.timeout, "the restarted agent", peers)
        before = restored(second)
        wait_for(second, complete(before), args.timeout, "the restarted agent's catch-up", peers)
        time.sleep(2 * args.sync_period)
        second.poll()
        resumed = {**killed, **catch_up_figures(second, expected, before), **second.memory_mb()}
        results["load_average"]["resume_done"] = os.getloadavg()
        second.stop()
        stored = stored_ids(state)
        resumed["stored"], resumed["stored_twice"] = len(stored), sum(n > 1 for n in stored.values())
        resumed["stored_missing"] = len(expected - set(stored))
        results["resumed"] = resumed
    finally:
        for peer in peers:
            peer.stop()
    report(results)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


def report(results: dict) -> None:
    fresh, resumed = results["fresh"], results["resumed"]
    total = results["peers"] * results["keyframes_per_peer"]
    peak = max(m["peak_rss_mb"] for m in results["peer_memory_mb"])
    rows = [
        ("keyframes held / expected", f"{fresh['stored']} / {total}", f"{resumed['stored']} / {total}"),
        (
            "missing, received twice",
            f"{fresh['missing']}, {fresh['received_twice']}",
            f"{resumed['missing']}, {resumed['received_twice']}",
        ),
        ("restored at restart / stored at kill", "-", f"{resumed['restored']} / {resumed['stored_at_kill']}"),
        (
            "requested (restored ones among them)",
            f"{fresh['requested']}",
            f"{resumed['requested']} ({resumed['requested_but_restored']})",
        ),
        (
            "requests, max ids per request",
            f"{fresh['requests']}, {fresh['max_ids_per_request']}",
            f"{resumed['requests']}, {resumed['max_ids_per_request']}",
        ),
        (
            "s from session up (from process start)",
            f"{fresh['seconds_from_session']} ({fresh['seconds_from_process_start']})",
            f"{resumed['seconds_from_session']} ({resumed['seconds_from_process_start']})",
        ),
        ("keyframes per s", f"{fresh['keyframes_per_s']}", f"{resumed['keyframes_per_s']}"),
        (
            "wire bytes per keyframe, mean / max",
            f"{fresh['wire_bytes_mean']} / {fresh['wire_bytes_max']}",
            f"{resumed['wire_bytes_mean']} / {resumed['wire_bytes_max']}",
        ),
        ("TCP bytes received per keyframe", f"{fresh['tcp_bytes_per_keyframe']}", "-"),
        ("late agent peak RSS MiB", f"{fresh['peak_rss_mb']}", f"{resumed['peak_rss_mb']}"),
    ]
    print(f"{'':<42}{'fresh late agent':>20}{'killed + restarted':>22}")
    for name, a, b in rows:
        print(f"{name:<42}{a:>20}{b:>22}")
    load = ", ".join(f"{k} {v[0]:.2f}" for k, v in results["load_average"].items())
    print(f"peers: peak RSS {peak} MiB each at most; 1-min load average: {load} ({results['cpus']} CPUs)")


if __name__ == "__main__":
    sys.exit(main())
