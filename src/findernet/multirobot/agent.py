"""A robot's multi-robot agent over Zenoh (seed 7.5.3): share keyframes, detect and close inter-robot loops.

Key expressions (``<robot>`` = the robot id, ``<id>`` = keyframe id)::

    findernet/<robot>/keyframes/<id>   one wire message per keyframe (pub/sub, and a queryable)
    findernet/<robot>/manifest         queryable: JSON list of the keyframe ids this robot can serve
    findernet/<robot>/loops            the robot's verified inter-robot loops (pub, and a queryable)
    findernet/<robot>/alive/<token>    liveliness token; two agents with one robot id are refused (advisory
                                       only with a trust list: a token proves nothing)

Catch-up: every agent watches the liveliness tokens; whenever another robot appears, and then every
``sync_period`` seconds, it asks that robot's manifest (at most ``MAX_MANIFEST_IDS`` ids) and fetches the
keyframes it lacks from the robot's queryable in bounded batches: one request in flight per robot, of at
most ``MAX_CATCH_UP_IDS`` ids and at most ``catch_up_rate`` keyframes per second per robot, so a late or
restarted agent misses none; keyframes are keyed by (robot, id) so none is processed twice, and a second
copy that differs from the first is logged as a conflict (the first stays). Received keyframes are stored
and indexed in batches as they arrive; matching them against this robot's own runs behind, from a backlog
(``InterRobotDetector.detect_backlog``), so matching never holds up a catch-up.
With ``state`` every robot's keyframes (and the backlog) persist in PlaceDatabases, and a restarted agent
resumes from them, requesting only what it lacks.

Security (docs/multirobot-security.md): with ``key`` the agent signs every keyframe, manifest and loop it
publishes or serves (findernet.multirobot.signing); with ``trust`` it accepts only messages that carry a
valid signature of the robot their key names, and refuses the rest with a logged reason. Link
authentication and access control (TLS with mutual authentication, ACL by certificate name) come from a
Zenoh configuration file (``zenoh_config``). Without a trust list the exchange is unauthenticated, and the
agent logs so. No exception escapes a Zenoh callback: each is logged as a ``callback_error`` event.

Network: peer mode on loopback by default, multicast scouting off (nothing leaves the machine unless an
endpoint says so). Give one agent ``--listen tcp/127.0.0.1:7447`` and the others ``--connect
tcp/127.0.0.1:7447``; gossip completes the mesh. For deployments, ``--connect`` a Zenoh router.

One module over 400 lines: ``Agent`` is one state machine over one Zenoh session, whose callbacks, catch-up
and matching threads share its locks and its per-robot state; split, that sharing would cross modules.
"""

from __future__ import annotations

import json
import logging
import queue
import re
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from findernet.config import Config, SubmapConfig
from findernet.detect import DetectionConfig
from findernet.errors import AgentError, FinderNetError, KeyFileError, SignatureError, WireFormatError
from findernet.io import Sequence
from findernet.multirobot import wire
from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION, InterRobotDetector, to_wire
from findernet.multirobot.signing import load_signer, load_trust
from findernet.submap import scans_after, submap_scan

log = logging.getLogger(__name__)

PREFIX = "findernet"
KEYFRAME_KEY = re.compile(rf"{PREFIX}/([A-Za-z0-9_-]{{1,32}})/keyframes/([0-9]{{1,10}})")
ALIVE_KEY = re.compile(rf"{PREFIX}/([A-Za-z0-9_-]{{1,32}})/alive/([0-9]+)_([0-9a-f]+)")
DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)
MAX_MANIFEST_IDS = 50_000  # a larger manifest is refused whole (a fake one must not flood the catch-up)
MAX_MANIFEST_BYTES = 12 * MAX_MANIFEST_IDS + 256
MAX_CATCH_UP_IDS = 256  # ids in one catch-up request (one in flight per robot), and accepted in one query
CATCH_UP_TIMEOUT_S = 10.0
BACKLOG_BUDGET_S = 0.2  # s of backlog matching between two looks at the inbox (at least one keyframe)
IDS_SELECTOR = re.compile(rf"[0-9]{{1,10}}(?:,[0-9]{{1,10}}){{0,{MAX_CATCH_UP_IDS - 1}}}")


def keyframe_key(robot: str, keyframe_id: int) -> str:
    return f"{PREFIX}/{robot}/keyframes/{keyframe_id}"


def zenoh_config(mode: str | None = None, listen=None, connect=None, file=None) -> zenoh.Config:
    """The session's Zenoh configuration. Without ``file``: peer mode, ``DEFAULT_LISTEN``, no connect
    endpoint and multicast scouting off, so only the given endpoints are used. With ``file`` (a Zenoh
    json5 configuration: TLS certificates, access control, ...), every setting is the file's except the
    mode and endpoints given here (None: keep the file's)."""
    if file is None:
        config = zenoh.Config()
        config.insert_json5("scouting/multicast/enabled", "false")
        mode, connect = mode or "peer", connect or ()
        listen = DEFAULT_LISTEN if listen is None else listen
    else:
        try:
            config = zenoh.Config.from_file(str(file))
        except Exception as exc:  # zenoh raises its own ZError on missing files and bad json5 alike
            raise AgentError(f"{file}: not a usable Zenoh configuration: {str(exc).splitlines()[0]}") from None
    if mode not in (None, "peer", "client"):
        raise AgentError(f"zenoh mode must be 'peer' or 'client', got {mode!r}")
    if mode == "client" and file is None and not connect:
        raise AgentError("client mode needs at least one --connect endpoint (a Zenoh router)")
    for endpoint in (*(listen or ()), *(connect or ())):
        if not re.fullmatch(r"(tcp|udp|quic|tls|unixsock-stream)/\S+", endpoint):
            raise AgentError(f"bad Zenoh endpoint {endpoint!r}; expected e.g. tcp/127.0.0.1:7447")
    if mode is not None:
        config.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        config.insert_json5("listen/endpoints", json.dumps(list(listen) if mode != "client" else []))
    if connect is not None:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return config


class EventLog:
    """Machine-readable JSON lines (one per event) beside the human log, for scripts and tests; Zenoh
    callback threads write to it too, so lines are written under a lock."""

    def __init__(self, path=None):
        self._file = None if path is None else open(path, "a", buffering=1, encoding="utf-8")
        self._lock = threading.Lock()

    def __call__(self, event: str, **fields) -> None:
        if self._file is not None:
            line = json.dumps({"event": event, "time": time.time(), **fields}) + "\n"
            with self._lock:
                self._file.write(line)

    def close(self) -> None:
        if self._file is not None:
            with self._lock:
                self._file.close()
                self._file = None


@dataclass(frozen=True)
class AgentOptions(Config):
    """How an agent runs (the model is passed beside it); the CLI fills it from ``findernet agent`` flags."""

    robot: str
    sequence: Path | None = None
    publish: bool = False
    detect: bool = False
    mode: str | None = None  # None, listen None, connect None: the zenoh_config file's, or findernet's defaults
    listen: tuple | None = None
    connect: tuple | None = None
    zenoh_config: Path | None = None  # Zenoh json5 configuration (TLS, access control)
    key: Path | None = None  # this robot's Ed25519 private key: sign what it publishes and serves
    trust: Path | None = None  # trust file: accept only messages signed by the robots it lists
    bits: int = wire.DEFAULT_BITS
    max_bytes: int | None = wire.DEFAULT_BUDGET  # fewer bits (down to 1) when a message would exceed it
    period: float = 0.0  # s between own keyframes (0: as fast as the front-end goes)
    every: int = 1  # one keyframe every N scans
    sync_period: float = 2.0
    catch_up_rate: float = 500.0  # keyframes per second requested from one robot at most
    duration: float | None = None  # s; None: until stopped
    state: Path | None = None  # folder of PlaceDatabases that survives restarts; None: a temporary one
    events: Path | None = None
    detection: DetectionConfig = INTER_ROBOT_DETECTION
    submap: SubmapConfig = SubmapConfig()  # own keyframes from several scans (findernet.submap)
    dyt_prior: bool = True
    max_closures: int = 3  # closures tried per keyframe, best distances first

    @property
    def keyframe_lag(self) -> float:
        """Seconds from a scan's arrival to its keyframe: a centred submap waits for its last scan
        (``findernet.submap.scans_after``), ``every`` scans per ``period``; 0 for trailing ones."""
        return scans_after(self.submap) / max(1, self.every) * self.period


class Agent:
    """One robot on the Zenoh network: publishes its keyframes, serves catch-up queries, detects loops."""

    def __init__(self, options: AgentOptions, model):
        self.options = options
        self.robot = wire.check_robot_id(options.robot)
        self.model = model
        config = model.config
        self._latent_shape = (config.latent_channels, config.latent_size, config.latent_size)
        self.signer = None if options.key is None else load_signer(options.key, self.robot)
        self.trust = None if options.trust is None else load_trust(options.trust)
        if self.signer and self.trust and self.trust.public_key(self.robot) not in (None, self.signer.public_key):
            raise KeyFileError(
                f"{options.trust}: robot {self.robot!r} is listed with another public key than the one of {options.key}"
            )
        self.events = EventLog(options.events)
        self._temporary = None if options.state else tempfile.mkdtemp(prefix=f"findernet-{self.robot}-")
        state = Path(options.state or self._temporary)
        self.detector = InterRobotDetector(
            model, self.robot, state, options.detection, dyt_prior=options.dyt_prior, max_closures=options.max_closures
        )
        self.model_tag = self.detector.model_tag
        self._inbox: queue.Queue = queue.Queue()
        self._own: dict[int, tuple[bytes, bytes | None]] = {}  # id -> (message, signature)
        self._loops: list[dict] = []
        self._live: dict[str, str] = {}  # robot -> liveliness token
        self._wanted: dict[str, list[int]] = {}  # robot -> ids of its last manifest not yet requested
        self._in_flight: dict[str, list[int]] = {}  # robot -> ids of its catch-up request in flight
        self._next_request: dict[str, float] = {}  # robot -> earliest time of its next request (rate limit)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.session = None
        self.sequence = None
        self.rejected = 0
        self.conflicts = 0
        for robot in self.detector.robots():
            self.events("restored", robot=robot, ids=sorted(self.detector.known(robot)))
        for keyframe in self.detector.keyframes(self.robot):
            message = self._encode(keyframe)
            self._own[keyframe.keyframe_id] = (
                message,
                self._sign(keyframe_key(self.robot, keyframe.keyframe_id), message),
            )

    def _encode(self, keyframe: wire.KeyframeMessage) -> bytes:
        """The wire message of an own keyframe: ``bits`` wide, or narrower to fit ``max_bytes``."""
        if self.options.max_bytes is None:
            return wire.encode(keyframe, self.options.bits)
        return wire.encode_within(keyframe, self.options.max_bytes, max_bits=self.options.bits)[0]

    def _sign(self, key: str, payload: bytes) -> bytes | None:
        """This robot's signature of (key, payload), the attachment of what it sends; None without a key."""
        return None if self.signer is None else self.signer.sign(key, payload)

    def _unverified(self, robot: str, key: str, payload: bytes, signature: bytes | None) -> str | None:
        """Why a message claiming to be ``robot``'s must be refused (None: verified, or no trust list)."""
        if self.trust is None:
            return None
        try:
            self.trust.verify(robot, key, payload, signature)
        except SignatureError as exc:
            return str(exc)
        return None

    @property
    def own_ids(self) -> list[int]:
        """Ids of this robot's keyframes (published or restored)."""
        with self._lock:
            return sorted(self._own)

    @property
    def loops(self) -> list[dict]:
        """Every verified loop found so far, as published on findernet/<robot>/loops."""
        with self._lock:
            return list(self._loops)

    # --- set-up ----------------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the session and declare every entity; subscriptions first, so nothing falls in a gap."""
        options = self.options
        config = zenoh_config(options.mode, options.listen, options.connect, options.zenoh_config)
        self.session = zenoh.open(config)
        self.token = f"{time.time_ns()}_{self.session.zid()}"
        guard = self._guard
        if options.detect:
            self._subscriber = self.session.declare_subscriber(
                f"{PREFIX}/*/keyframes/*",
                guard("keyframe subscriber", lambda s: self._incoming("subscriber", s)),
                allowed_origin=zenoh.Locality.REMOTE,
            )
        self._queryables = [
            self.session.declare_queryable(
                f"{PREFIX}/{self.robot}/keyframes/*", guard("keyframe queryable", self._serve_keyframes)
            ),
            self.session.declare_queryable(
                f"{PREFIX}/{self.robot}/manifest", guard("manifest queryable", self._serve_manifest)
            ),
            self.session.declare_queryable(f"{PREFIX}/{self.robot}/loops", guard("loops queryable", self._serve_loops)),
        ]
        self._liveliness = self.session.liveliness().declare_subscriber(
            f"{PREFIX}/*/alive/*",
            guard("liveliness", lambda s: self._inbox.put(("alive", s.kind, str(s.key_expr)))),
            history=True,
        )
        self._token = self.session.liveliness().declare_token(f"{PREFIX}/{self.robot}/alive/{self.token}")
        endpoints = {name: json.loads(config.get_json(f"{name}/endpoints")) for name in ("listen", "connect")}
        self.events(
            "started",
            robot=self.robot,
            zid=str(self.session.zid()),
            publish=options.publish,
            detect=options.detect,
            signed=self.signer is not None,
            verified=self.trust is not None,
            keyframe_lag_s=options.keyframe_lag,
            **endpoints,
        )
        if self.trust is None:
            self._insecure(
                "unauthenticated",
                "no trust list (--trust): keyframes from any peer are accepted, and any peer can claim any robot id",
            )
        if self.signer is None:
            self._insecure(
                "unsigned",
                "no private key (--key): this robot's messages are unsigned, so agents with a trust list refuse them",
            )
        log.info("agent %s up (zenoh id %s), endpoints %s", self.robot, self.session.zid(), endpoints)

    def _insecure(self, event: str, reason: str) -> None:
        log.warning("%s: %s", self.robot, reason)
        self.events(event, robot=self.robot, reason=reason)

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None
        self.detector.close_stores()
        self.events.close()
        if self._temporary:
            shutil.rmtree(self._temporary, ignore_errors=True)

    # --- zenoh callbacks (zenoh threads: only queue work for the main loop) ---------------------------
    def _guard(self, name: str, callback):
        """``callback`` that logs, never raises: an exception escaping into Zenoh would kill its thread."""

        def guarded(argument) -> None:
            try:
                callback(argument)
            except Exception as exc:  # whatever went wrong, the Zenoh thread must survive
                log.error("%s callback failed: %r", name, exc)
                self.events("callback_error", callback=name, error=repr(exc))

        return guarded

    def _incoming(self, via: str, sample) -> None:
        size = len(sample.payload)
        if size > wire.MAX_MESSAGE_BYTES:  # dropped before it is even copied out of Zenoh
            self._put_reject(
                str(sample.key_expr), size, f"oversized message: {size} bytes > limit {wire.MAX_MESSAGE_BYTES}"
            )
            return
        self._inbox.put(("keyframe", via, str(sample.key_expr), sample.payload.to_bytes(), _attachment(sample)))

    def _put_reject(self, source: str, size: int, reason: str) -> None:
        """Refuse a message from a Zenoh callback: the reason is logged and counted on the agent's own thread."""
        self._inbox.put(("reject", source, size, reason))

    def _reply(self, reply) -> None:
        if reply.ok is not None:
            self._incoming("query", reply.ok)

    def _serve_keyframes(self, query) -> None:
        wanted = query.parameters.get("ids")
        if wanted is not None and not IDS_SELECTOR.fullmatch(wanted):
            self._put_reject(
                str(query.selector)[:200],
                len(wanted),
                f"catch-up query: ids must be 1 to {MAX_CATCH_UP_IDS} comma-separated decimal keyframe ids",
            )
            return
        with self._lock:
            ids = self._own.keys() if wanted is None else {int(i) for i in wanted.split(",")} & self._own.keys()
            ids = sorted(ids)
            own = [(keyframe_id, *self._own[keyframe_id]) for keyframe_id in ids]
        for keyframe_id, message, signature in own:
            key = keyframe_key(self.robot, keyframe_id)
            if query.key_expr.intersects(zenoh.KeyExpr(key)):
                query.reply(key, message, attachment=signature)

    def _serve_manifest(self, query) -> None:
        with self._lock:
            ids = sorted(self._own)
        key = f"{PREFIX}/{self.robot}/manifest"
        payload = json.dumps({"robot": self.robot, "ids": ids}).encode()
        query.reply(key, payload, attachment=self._sign(key, payload))

    def _serve_loops(self, query) -> None:
        with self._lock:
            loops = list(self._loops)
        key = f"{PREFIX}/{self.robot}/loops"
        payload = json.dumps(loops).encode()
        query.reply(key, payload, attachment=self._sign(key, payload))

    # --- main loop ------------------------------------------------------------------------------------
    def _own_scans(self) -> list[int]:
        if self.options.sequence is None:
            return []
        self.sequence = Sequence.open(self.options.sequence)
        if self.options.submap.scans > 1 and self.sequence.poses is None:
            raise AgentError(
                f"{self.options.sequence}: --submap-scans {self.options.submap.scans} needs the "
                "robot's poses (poses.txt) to merge its scans"
            )
        known = self.detector.known(self.robot)
        indices = range(0, len(self.sequence), max(1, self.options.every))
        return [k for k in indices if int(self.sequence.frame_ids[k]) not in known]

    def run(self) -> None:
        """Serve until stopped or ``duration`` elapsed; own scans are processed one per ``period``, each keyframe
        ``options.keyframe_lag`` after its scan."""
        started = time.monotonic()
        pending = self._own_scans()
        next_sync = started
        next_scan = started + self.options.keyframe_lag
        while not self._stop.is_set():
            now = time.monotonic()
            if self.options.duration is not None and now - started >= self.options.duration:
                break
            if pending and now >= next_scan:
                self._own_keyframe(pending.pop(0))
                next_scan = now + self.options.period
                if not pending:
                    self.events("own_done", robot=self.robot, keyframes=len(self._own))
            if now >= next_sync:
                self._sync()
                next_sync = now + self.options.sync_period
            self._request_due(now)
            busy = (pending and next_scan <= time.monotonic()) or self.detector.backlog
            self._drain(0.0 if busy else 0.05)
            if self.detector.backlog and self._inbox.empty():
                self._detected(self.detector.detect_backlog(BACKLOG_BUDGET_S))
                if not self.detector.backlog:
                    self.events("backlog", robot=self.robot, pending=0)

    def _drain(self, wait: float) -> None:
        """Handle what the Zenoh callbacks queued, until the queue is empty or MAX_CATCH_UP_IDS keyframes
        are checked; those are then stored together."""
        try:
            item = self._inbox.get(timeout=wait) if wait > 0 else self._inbox.get_nowait()
        except queue.Empty:
            return
        batch: dict[tuple[str, int], tuple[wire.KeyframeMessage, str, int]] = {}
        while True:
            if item[0] == "keyframe":
                self._check(*item[1:], batch)
            else:
                self._handle(item)
            if len(batch) >= MAX_CATCH_UP_IDS:
                break
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                break
        self._store(batch)

    def _handle(self, item) -> None:
        kind = item[0]
        if kind == "fetched":
            self._in_flight.pop(item[1], None)
        elif kind == "reject":
            self._reject(*item[1:])
        elif kind == "alive":
            self._alive(*item[1:])
        elif kind == "manifest":
            self._manifest(*item[1:])

    def _own_keyframe(self, index: int) -> None:
        frame_id = int(self.sequence.frame_ids[index])
        poses, times, gravity = self.sequence.poses, self.sequence.times, self.sequence.gravity
        try:
            keyframe = self.detector.make_keyframe(
                submap_scan(self.sequence, index, self.options.submap),
                frame_id,
                None if poses is None else poses[index],
                float(times[index]) if times is not None else float(frame_id),
                gravity=None if gravity is None else gravity[index],
            )
        except Exception as exc:  # a scan the front-end cannot use is skipped, the agent keeps running
            log.warning("%s: scan %d skipped: %s", self.robot, frame_id, exc)
            self.events("skipped", robot=self.robot, keyframe=frame_id, reason=str(exc))
            return
        try:
            message = self._encode(to_wire(keyframe, self.robot, self.model_tag))
        except WireFormatError as exc:
            log.warning("%s: keyframe %d not sent: %s", self.robot, frame_id, exc)
            self.events("skipped", robot=self.robot, keyframe=frame_id, reason=str(exc))
            return
        decoded = wire.decode(message)
        key = keyframe_key(self.robot, frame_id)
        signature = self._sign(key, message)
        with self._lock:
            self._own[frame_id] = (message, signature)
        if self.options.publish:
            self.session.put(key, message, attachment=signature)
            self.events("published", robot=self.robot, keyframe=frame_id, bytes=len(message))
        self._detected(self.detector.add(decoded))

    def _check(self, via: str, key: str, message: bytes, signature: bytes | None, batch: dict) -> None:
        """Check a received keyframe (key, signature before anything is decoded, format, model) and add it
        to ``batch``, keyed by (robot, id); a copy of one held or already in the batch is not added again."""
        match = KEYFRAME_KEY.fullmatch(key)
        if match is None:
            self._reject(key, len(message), "key expression is not findernet/<robot>/keyframes/<id>")
            return
        robot, keyframe_id = match.group(1), int(match.group(2))
        if robot == self.robot:
            self._reject(key, len(message), f"another agent publishes keyframes as robot {robot!r} (this one)")
            return
        reason = self._unverified(robot, key, message, signature)
        if reason:
            self._reject(key, len(message), reason)
            return
        try:
            keyframe = wire.decode(message)
        except WireFormatError as exc:
            self._reject(key, len(message), str(exc))
            return
        if (keyframe.robot, keyframe.keyframe_id) != (robot, keyframe_id):
            self._reject(
                key, len(message), f"message is keyframe {keyframe.robot}/{keyframe.keyframe_id}, published under {key}"
            )
            return
        held = batch[robot, keyframe_id][0] if (robot, keyframe_id) in batch else self.detector.get(robot, keyframe_id)
        if held is not None:
            self._conflict(key, via, wire.differences(held, keyframe))
            return
        if keyframe.model_tag != self.model_tag:
            self._reject(
                key,
                len(message),
                f"latent from another model (tag {keyframe.model_tag:08x}, this robot runs {self.model_tag:08x})",
            )
            return
        if keyframe.latent.shape != self._latent_shape:
            self._reject(
                key, len(message), f"latent shape {keyframe.latent.shape}, this robot's model uses {self._latent_shape}"
            )
            return
        batch[robot, keyframe_id] = (keyframe, via, len(message))

    def _store(self, batch: dict) -> None:
        """Store checked keyframes together; if that fails, one by one, refusing those that cannot be stored."""
        if not batch:
            return
        entries = list(batch.values())
        try:
            self.detector.store([keyframe for keyframe, _, _ in entries])
            stored = entries
        except FinderNetError:
            stored = []
            for entry in entries:
                keyframe, _, size = entry
                try:
                    if not self.detector.holds(keyframe.robot, keyframe.keyframe_id):  # a chunk may have gone in
                        self.detector.store([keyframe])
                    stored.append(entry)
                except FinderNetError as exc:  # a keyframe the pipeline cannot use must not stop the agent
                    self._reject(
                        keyframe_key(keyframe.robot, keyframe.keyframe_id),
                        size,
                        f"keyframe could not be processed: {exc}",
                    )
        for keyframe, via, size in stored:
            self.events("keyframe", robot=keyframe.robot, keyframe=keyframe.keyframe_id, via=via, bytes=size)
        log.debug("stored %d keyframes; %d to match", len(stored), self.detector.backlog)

    def _conflict(self, key: str, via: str, fields: list[str]) -> None:
        """A second copy of a held keyframe: the same one again is dropped; a different one is logged (the
        first copy stays: with a trust list both are signed by their robot, without one either may be forged)."""
        if not fields:
            return
        self.conflicts += 1
        log.warning(
            "conflicting copy of %s via %s (differs in %s): the first copy is kept", key, via, ", ".join(fields)
        )
        self.events("conflict", key=key, via=via, fields=fields)

    def _reject(self, key: str, size: int, reason: str) -> None:
        self.rejected += 1
        log.warning("rejected message on %s (%d bytes): %s", key, size, reason)
        self.events("rejected", key=key, bytes=size, reason=reason)

    def _detected(self, loops) -> None:
        key = f"{PREFIX}/{self.robot}/loops"
        for loop in loops:
            record = {"robot": self.robot, **loop.to_dict()}
            with self._lock:
                self._loops.append(record)
            payload = json.dumps(record).encode()
            self.session.put(key, payload, attachment=self._sign(key, payload))
            self.events("loop", **record)
            log.info(
                "loop: %s/%d <-> %s/%d, distance %.3f, t = %s m",
                record["query_robot"],
                record["query_keyframe"],
                record["match_robot"],
                record["match_keyframe"],
                loop.distance,
                np.round(loop.closure.T[:3, 3], 2).tolist(),
            )

    # --- catch-up and duplicate ids ---------------------------------------------------------------------
    def _alive(self, kind, key: str) -> None:
        match = ALIVE_KEY.fullmatch(key)
        if match is None:
            return
        robot, token = match.group(1), f"{match.group(2)}_{match.group(3)}"
        if kind == zenoh.SampleKind.DELETE:
            if self._live.get(robot) == token:
                del self._live[robot]
                self._wanted.pop(robot, None)
            return
        if robot == self.robot:
            if token != self.token:
                self._duplicate(token)
            return
        if self.trust is not None and robot not in self.trust.keys:
            return  # nothing it sends would be accepted: no manifest to ask
        self._live[robot] = token
        self.events("peer", robot=robot)
        if self.options.detect:
            self._ask_manifest(robot)

    def _duplicate(self, other: str) -> None:
        """Two agents claim one robot id: without a trust list the one that started later stops with an error.
        With one, a liveliness token proves nothing (any peer may declare one), so it is only logged."""
        mine, theirs = self.token.split("_"), other.split("_")
        if self.trust is not None:
            log.warning(
                "a peer (zenoh id %s) declares robot id %r too; not stopping: with a trust list only "
                "signed messages count",
                theirs[1],
                self.robot,
            )
            self.events("duplicate_robot", robot=self.robot, other=other, advisory=True)
            return
        if (int(theirs[0]), theirs[1]) < (int(mine[0]), mine[1]):
            self.events("duplicate_robot", robot=self.robot, other=other)
            raise AgentError(
                f"robot id {self.robot!r} is already used by another agent on this Zenoh network "
                f"(zenoh id {theirs[1]}); give every robot a unique --robot"
            )
        log.error("another agent (zenoh id %s) started later with robot id %r; it will stop", theirs[1], self.robot)

    def _sync(self) -> None:
        if self.options.detect:
            for robot in list(self._live):
                self._ask_manifest(robot)
        if self.detector.backlog:
            self.events("backlog", robot=self.robot, pending=self.detector.backlog)

    def _ask_manifest(self, robot: str) -> None:
        def on_reply(reply):
            if reply.ok is None:
                return
            sample, size = reply.ok, len(reply.ok.payload)
            if size > MAX_MANIFEST_BYTES:
                self._put_reject(
                    str(sample.key_expr), size, f"oversized manifest: {size} bytes > limit {MAX_MANIFEST_BYTES}"
                )
                return
            self._inbox.put(("manifest", robot, str(sample.key_expr), sample.payload.to_bytes(), _attachment(sample)))

        self.session.get(f"{PREFIX}/{robot}/manifest", self._guard("manifest reply", on_reply), timeout=5.0)

    def _manifest(self, robot: str, key: str, payload: bytes, signature: bytes | None) -> None:
        """Note the keyframes of ``robot``'s (verified, bounded) manifest this agent lacks, for ``_request``."""
        reason = None if key == f"{PREFIX}/{robot}/manifest" else f"manifest reply for robot {robot!r} on {key}"
        reason = reason or self._unverified(robot, key, payload, signature)
        try:
            manifest = json.loads(payload)
            ids = manifest["ids"]
            if (
                manifest["robot"] != robot
                or not isinstance(ids, list)
                or len(ids) > MAX_MANIFEST_IDS
                or not all(type(i) is int and 0 <= i < 2**32 for i in ids)
            ):
                raise ValueError(f"not robot {robot!r}'s list of at most {MAX_MANIFEST_IDS} 32-bit ids")
        except (ValueError, KeyError, TypeError) as exc:
            reason = reason or f"malformed manifest: {exc}"
        if reason:
            self._reject(key, len(payload), reason)
            return
        self._wanted[robot] = sorted(set(ids) - self.detector.known(robot) - set(self._in_flight.get(robot, ())))

    def _request_due(self, now: float) -> None:
        for robot in list(self._wanted):
            if robot not in self._in_flight and now >= self._next_request.get(robot, 0.0):
                self._request(robot, now)

    def _request(self, robot: str, now: float) -> None:
        """Ask ``robot``'s queryable for the next keyframes it lacks (at most MAX_CATCH_UP_IDS and a second's
        worth at ``catch_up_rate``; the next request no sooner than that many at that rate later). Its replies
        are queued, then ("fetched", robot) once the query is over; an id that did not come is asked again
        only once a newer manifest lists it."""
        wanted = [i for i in self._wanted.pop(robot) if not self.detector.holds(robot, i)]
        size = max(1, min(MAX_CATCH_UP_IDS, int(self.options.catch_up_rate)))  # at most a second's worth
        ids, rest = wanted[:size], wanted[size:]
        if rest:
            self._wanted[robot] = rest
        if not ids:
            return
        self._in_flight[robot] = ids
        self._next_request[robot] = now + len(ids) / self.options.catch_up_rate
        self.events("catch_up", robot=robot, missing=ids)
        log.debug("catching up on %d keyframes of robot %s", len(ids), robot)
        self.session.get(
            f"{PREFIX}/{robot}/keyframes/*?ids={','.join(map(str, ids))}",
            zenoh.handlers.Callback(
                self._guard("keyframe reply", self._reply), lambda: self._inbox.put(("fetched", robot))
            ),
            timeout=CATCH_UP_TIMEOUT_S,
        )


def _attachment(sample) -> bytes | None:
    """A sample's attachment (the sender's signature) as bytes, None when it has none."""
    return None if sample.attachment is None else sample.attachment.to_bytes()


def run_agent(options: AgentOptions, model) -> Agent:
    """Start an agent, serve until stopped (SIGINT/SIGTERM) or ``duration`` elapses, and close it."""
    import signal

    agent = Agent(options, model)
    previous = signal.signal(signal.SIGTERM, lambda *_: agent.stop())
    try:
        agent.start()
        agent.run()
    finally:
        signal.signal(signal.SIGTERM, previous)
        agent.close()
    return agent
