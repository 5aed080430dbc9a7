"""Inter-robot loop detection and closure on wire keyframes (seed 7.5.3).

A robot only ever receives another robot's wire keyframe (canonicalization + quantized latent). Every
robot's keyframes go into their own ``PlaceDatabase`` (one SQLite file per robot under a state folder,
so a restarted agent keeps what it had received) searched by a ``LoopDetector``: candidates from the
yaw-invariant global descriptor, re-ranked by DYT + Difference-CNN distance. A candidate within the
threshold is closed on the *decoded* DEMs plus the two canonicalizations, and kept when the closure's
verification accepts it.
"""

from __future__ import annotations

import logging
import time
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from findernet.closure import ClosureConfig, LoopClosure, close
from findernet.config import SubmapConfig
from findernet.database import PlaceDatabase, PlaceRecord
from findernet.dem import dem_from_points
from findernet.detect import DetectionConfig, LoopDetector, Match
from findernet.errors import AgentError, ClosureError, FinderNetError, InvalidScanError, NoGroundPlaneError
from findernet.lru import LruCache
from findernet.models import FinderNet, ModelConfig, decode_latents, encode_dems, load_model, weights_path
from findernet.multirobot import wire
from findernet.odometry import merge_poses
from findernet.submap import submap_scan

log = logging.getLogger(__name__)

# Between robots there is no shared pose prior and the viewpoints differ more than along one robot's
# drive (another platform, another altitude), so the learned stages rank the true place lower: more
# descriptor candidates go to the network, and more of those to DEM verification, than within one robot.
# The global descriptor is the weak stage between drones. The hand-made one found the true place in its top 100
# of 300 for 89 % of one flight's queries; the shipped learned head (docs/models.md) does better but not enough
# for single-robot settings: on a development flight (two drones, seed 10, 20-scan submaps) its recall@10 / @50
# is 0.69 / 0.88 (hand-made 0.36 / 0.75), and P1 AP with 10 / 20 / 50 candidates re-ranked (3 / 5 / 10 verified)
# 0.69 / 0.76 / 0.83, below the 0.96-1.00 of this setting. So up to 300 candidates are looked at (a 300-keyframe
# database whole) and 30 verified (below).
# Against a larger map (that flight's 300 keyframes + 2,998 of ten other flights) the head's ranking is what keeps
# this setting working: P1 AP 0.906, against 0.447 with the hand-made descriptor on the same latents.
# Centred submaps help the descriptor on some worlds (that flight: recall@10 1.000) but not on all: at 10 / 3 P1 AP
# on development pairs 10-16 is 0.25-1.00, the 0.250 of pair 13 against 0.779 with this setting (README).
# The learned distance is no loop test for drones (it was trained on cars); the verification score is:
# 0.75 keeps every detected loop correct on a held-out two-drone flight (simulate --trajectory multi
# --robots 2 --platforms drone,drone --drone-altitude 3,12 --drone-tilt 30 --frames 300 --seed 6).
# Nor is it needed to pick the 60 to verify: the search DYT's correlation peak (rerank "dyt", no distance head)
# picks them as well on development pairs 10 and 11 (P1 AP 0.983 and 1.000 either way, 2026-12-21) at about
# two thirds of the search time (README). Nor need all 300 be searched: the search's coarse stage alone screens
# them down to the 60 searched (screen 300, top_k 60), P1 AP on pairs 10 and 11 0.983 / 1.000 unchanged (30 kept:
# 0.999 / 0.972), 466 -> 317 ms per received keyframe in lockstep on pair 10; and of those 60 the 30 with the best
# search peak are verified: 0.9997 / 1.000, 322 -> 277 ms (2026-12-22, README). The screen runs on the "fast" grid
# (models.dyt.SCREEN_GRIDS; the search then computes its own coarse stage for the 60): 0.9991 / 1.000, 288 -> 189 ms
# in lockstep; verifying 20 instead of 30 lost pair 11 (0.986).
INTER_ROBOT_DETECTION = DetectionConfig(
    top_k=60, screen=300, screen_grid="fast", verify=30, verified_threshold=0.75, rerank="dyt"
)


DECODED_CACHE_BYTES = 40 << 20  # decoded DEMs kept for closure (cpu: 160 kB each, 262 of them)
STORE_CHUNK = 64  # received keyframes per store transaction (one fsync each)
DETECTED_META = "inter_robot_matched"  # meta of another robot's store: how many of its keyframes were matched


def get_model(
    name: str = "cpu", weights=None, device: str = "cpu", seed: int = 0, precision: str = "float32"
) -> FinderNet:
    """The shipped model ``name`` (or ``weights``); while no weights ship, a seeded random model, with a warning."""
    if weights is None and not weights_path(name).is_file():
        log.warning(
            "no shipped weights for the %r model (%s): using a randomly initialized model (seed %d)",
            name,
            weights_path(name),
            seed,
        )
        torch.manual_seed(seed)
        return FinderNet(ModelConfig.named(name)).to(device).eval().set_precision(precision)
    return load_model(name, device=device, weights=weights, precision=precision)


def model_fingerprint(model: FinderNet) -> int:
    """CRC32 of the autoencoder weights and DEM geometry: robots must share them to compare latents."""
    crc = zlib.crc32(repr(sorted(model.config.dem.to_dict().items())).encode())
    for key, value in sorted(model.state_dict().items()):
        if key.startswith("autoencoder."):
            crc = zlib.crc32(value.detach().cpu().contiguous().numpy().tobytes(), zlib.crc32(key.encode(), crc))
    return crc


def to_wire(keyframe: PlaceRecord, robot: str, model_tag: int, covariance=None) -> wire.KeyframeMessage:
    """A database keyframe (from ``LoopDetector.make_keyframe``) as the message another robot receives."""
    return wire.KeyframeMessage(
        robot=robot,
        keyframe_id=int(keyframe.id),
        timestamp=float(keyframe.timestamp or 0.0),
        latent=np.asarray(keyframe.latent, np.float32),
        roll_deg=keyframe.roll_deg,
        pitch_deg=keyframe.pitch_deg,
        plane=np.zeros(4, np.float32) if keyframe.plane is None else np.asarray(keyframe.plane, np.float32),
        sensor_height=keyframe.sensor_height,
        pose=keyframe.pose_prior,
        covariance=None if keyframe.pose_prior is None else covariance,
        model_tag=model_tag,
    )


def to_database(model: FinderNet, keyframe: wire.KeyframeMessage) -> PlaceRecord:
    """A received keyframe as a database keyframe; the descriptor is recomputed (it is not sent)."""
    with torch.inference_mode():
        latent = torch.from_numpy(keyframe.latent)[None].to(model.device)
        descriptor = model.global_descriptor(latent)[0].cpu().numpy()
    return PlaceRecord(
        id=keyframe.keyframe_id,
        latent=keyframe.latent,
        descriptor=descriptor,
        roll_deg=keyframe.roll_deg,
        pitch_deg=keyframe.pitch_deg,
        plane=keyframe.plane,
        sensor_height=keyframe.sensor_height,
        timestamp=keyframe.timestamp,
        pose_prior=keyframe.pose,
        source=keyframe.robot,
    )


def make_wire_keyframes(
    model: FinderNet,
    sequence,
    indices,
    robot: str,
    bits: int = wire.DEFAULT_BITS,
    progress: bool = True,
    submap: SubmapConfig = SubmapConfig(),
) -> tuple[list[wire.KeyframeMessage], list[int]]:
    """A robot's scans (or submaps, ``findernet.submap``) as the other robots decode them (front-end, then
    the wire round trip). Scans without a usable ground plane are skipped; returns (keyframes, indices kept)."""
    from tqdm import tqdm

    tag = model_fingerprint(model)
    keyframes, kept = [], []
    times = sequence.times
    merged_by = merge_poses(sequence, submap)
    for k in tqdm(indices, desc=f"robot {robot}: front-end + wire", unit="scan", disable=not progress):
        try:
            up = None if sequence.gravity is None else sequence.gravity[k]
            points = submap_scan(sequence, k, submap, merged_by)
            canonical, dem = dem_from_points(points, model.config.dem, gravity=up)
        except (NoGroundPlaneError, InvalidScanError) as exc:
            log.warning("robot %s, scan %d skipped: %s", robot, k, exc)
            continue
        latent = encode_dems(model, [dem])[0]
        keyframe = wire.KeyframeMessage(
            robot,
            int(sequence.frame_ids[k]),
            float(times[k]) if times is not None else 0.0,
            latent,
            canonical.roll_deg,
            canonical.pitch_deg,
            np.asarray(canonical.plane, np.float32),
            canonical.sensor_height,
            model_tag=tag,
        )
        keyframes.append(wire.decode(wire.encode(keyframe, bits)))  # what the other robots see
        kept.append(k)
    return keyframes, kept


@dataclass(frozen=True)
class InterRobotLoop:
    """A verified loop: ``T`` maps points of the match's scan into the query's sensor frame."""

    query: wire.KeyframeMessage
    match: wire.KeyframeMessage
    distance: float
    closure: LoopClosure

    def to_dict(self) -> dict:
        return {
            "query_robot": self.query.robot,
            "query_keyframe": self.query.keyframe_id,
            "match_robot": self.match.robot,
            "match_keyframe": self.match.keyframe_id,
            "distance": self.distance,
            "T": np.round(self.closure.T, 9).tolist(),
            "closure": self.closure.to_dict(),
        }


class InterRobotDetector:
    """This robot's keyframes against every other robot's, each robot in its own PlaceDatabase.

    Held keyframes are read back from their store on demand (only their ids stay in memory), so a fleet's
    worth of them costs disk, not memory. Another robot's keyframes are stored in batches (``store``) and
    matched against this robot's afterwards (``detect_backlog``), each against the own keyframes held when
    it was stored: an own keyframe added later is matched against it when it is added, so every pair is
    tried once. The backlog survives restarts: each stored keyframe's note records the own keyframes held
    then, and each robot's store records how many of its keyframes were matched (``DETECTED_META``).
    """

    def __init__(
        self,
        model: FinderNet,
        robot: str,
        state_dir,
        detection: DetectionConfig | None = None,
        closure: ClosureConfig | None = None,
        dyt_prior: bool = True,
        max_closures: int = 3,
    ):
        self.model = model
        self.model_tag = model_fingerprint(model)
        self.robot = wire.check_robot_id(robot)
        self.state_dir = Path(state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.detection = detection or INTER_ROBOT_DETECTION
        self.closure_config = closure or ClosureConfig(icp=False)
        self.dyt_prior = dyt_prior
        self.max_closures = max_closures
        self._detectors: dict[str, LoopDetector] = {}
        self._held: dict[str, set[int]] = {}
        self._backlog: deque[tuple[str, int, int]] = deque()  # (robot, id, own keyframes held when stored)
        self._matched: dict[str, int] = {}  # robot -> its keyframes matched so far, in insertion order
        self._dems = LruCache(DECODED_CACHE_BYTES)  # by (robot, keyframe id)
        self._descriptors = ThreadPoolExecutor(1, thread_name_prefix="descriptors")
        for path in sorted(self.state_dir.glob("*.sqlite")):
            self._detector(path.stem)

    def _detector(self, robot: str) -> LoopDetector:
        """The robot's detector; opening its store restores its ids and its keyframes still to be matched."""
        if robot not in self._detectors:
            database = PlaceDatabase(self.state_dir / f"{wire.check_robot_id(robot)}.sqlite")
            self._detectors[robot] = LoopDetector(self.model, database, self.detection, closure=self.closure_config)
            self._held[robot] = set(database.ids.tolist())
            if robot != self.robot:
                self._restore_backlog(robot, database)
        return self._detectors[robot]

    def _restore_backlog(self, robot: str, database: PlaceDatabase) -> None:
        if DETECTED_META not in database.meta:
            if len(database) == 0:
                database.set_meta({DETECTED_META: 0})
            else:  # a store written before the backlog existed: every keyframe was matched on arrival
                database.set_meta({DETECTED_META: len(database)})
        matched = self._matched[robot] = int(database.meta[DETECTED_META])
        pending = database.ids[matched:].tolist()
        if pending:
            notes = database.notes()
            self._backlog.extend((robot, i, int(notes.get(i, {}).get("own", 0))) for i in pending)

    def make_keyframe(self, points, keyframe_id: int, pose=None, timestamp=None, gravity=None) -> PlaceRecord:
        """This robot's front-end: canonicalize (by its IMU's up direction, if given), rasterize and encode one of
        its own scans."""
        return self._detector(self.robot).make_keyframe(points, keyframe_id, pose, timestamp, gravity=gravity)

    def known(self, robot: str) -> set[int]:
        """Keyframe ids of ``robot`` already held (received, or restored from the state folder)."""
        return set(self._held.get(robot, ()))

    def holds(self, robot: str, keyframe_id: int) -> bool:
        return keyframe_id in self._held.get(robot, ())

    def robots(self) -> list[str]:
        return sorted(self._detectors)

    def get(self, robot: str, keyframe_id: int) -> wire.KeyframeMessage | None:
        """The keyframe held for (robot, id), read from its store, or None."""
        if not self.holds(robot, keyframe_id):
            return None
        return to_wire(self._detectors[robot].database.get(keyframe_id), robot, self.model_tag)

    def keyframes(self, robot: str) -> list[wire.KeyframeMessage]:
        """Every keyframe held of ``robot``, by id, read from its store."""
        if robot not in self._detectors:
            return []
        database = self._detectors[robot].database
        return [to_wire(k, robot, self.model_tag) for k in database.get_many(sorted(self._held[robot]))]

    @property
    def backlog(self) -> int:
        """Other robots' stored keyframes not yet matched against this robot's."""
        return len(self._backlog)

    def add(self, keyframe: wire.KeyframeMessage) -> list[InterRobotLoop]:
        """Store one of this robot's keyframes and return the loops it closes with every other robot's."""
        if keyframe.robot != self.robot:
            raise AgentError(
                f"add takes robot {self.robot!r}'s keyframes, got robot {keyframe.robot!r}'s (store takes the others')"
            )
        if self.holds(self.robot, keyframe.keyframe_id):
            return []
        database_keyframe = to_database(self.model, keyframe)
        loops = []
        for robot in self.robots():
            detector = self._detectors[robot]
            if robot != self.robot and len(detector.database):
                loops += self._verify(keyframe, robot, detector.query(database_keyframe))
        self._detector(self.robot).add(database_keyframe)
        self._held[self.robot].add(keyframe.keyframe_id)
        return loops

    def store(self, keyframes: list[wire.KeyframeMessage]) -> None:
        """Store and index other robots' new keyframes (one transaction per robot and chunk; the next chunk's
        descriptors are computed while this one is written) and queue them for ``detect_backlog``."""
        if any(k.robot == self.robot for k in keyframes):
            raise AgentError(f"store takes the other robots' keyframes, not robot {self.robot!r}'s (add takes those)")
        own = len(self._detector(self.robot).database)
        chunks = [keyframes[i : i + STORE_CHUNK] for i in range(0, len(keyframes), STORE_CHUNK)]
        futures = [
            self._descriptors.submit(lambda c=chunk: [to_database(self.model, k) for k in c]) for chunk in chunks
        ]
        for chunk, future in zip(chunks, futures, strict=True):
            rows = future.result()
            for robot in dict.fromkeys(k.robot for k in chunk):
                mine = [row for row, k in zip(rows, chunk, strict=True) if k.robot == robot]
                self._detector(robot).add_many(mine, [{"own": own}] * len(mine))
                self._held[robot].update(int(row.id) for row in mine)
                self._backlog.extend((robot, int(row.id), own) for row in mine)

    def detect_backlog(self, budget_s: float) -> list[InterRobotLoop]:
        """Match queued keyframes of other robots against this robot's, oldest first, for about ``budget_s``
        seconds (at least one keyframe), and record how far each robot's are matched; returns the verified
        loops. A keyframe stored while this robot held none needs no search."""
        started, loops, touched = time.monotonic(), [], set()
        own_detector = self._detector(self.robot)
        while self._backlog and (time.monotonic() - started < budget_s or not touched):
            robot, keyframe_id, own = self._backlog.popleft()
            if own:  # the own keyframes added since it was stored were matched against it then
                try:
                    stored = self._detectors[robot].database.get(keyframe_id)
                    matches = own_detector.query(stored, exclude_recent=len(own_detector.database) - own)
                    loops += self._verify(to_wire(stored, robot, self.model_tag), self.robot, matches)
                except FinderNetError as exc:  # one keyframe the pipeline cannot use must not stop the others
                    log.warning("%s/%d not matched: %s", robot, keyframe_id, exc)
            self._matched[robot] += 1
            touched.add(robot)
        for robot in touched:
            self._detectors[robot].database.set_meta({DETECTED_META: self._matched[robot]})
        return loops

    def decoded_dem(self, keyframe: wire.KeyframeMessage) -> np.ndarray:
        """The DEM reconstructed from the latent (heights >= 0, like a rasterized DEM)."""
        return self._dems.get_many(
            [(keyframe.robot, keyframe.keyframe_id)], lambda _: decode_latents(self.model, keyframe.latent[None])
        )[0]

    def close(self, query: wire.KeyframeMessage, match: wire.KeyframeMessage, yaw: float | None) -> LoopClosure:
        """T mapping the match's points into the query's frame, from the decoded DEMs (seed 7.5.3)."""
        return close(
            query,
            match,
            self.decoded_dem(query),
            self.decoded_dem(match),
            yaw_prior=yaw if self.dyt_prior else None,
            config=self.closure_config,
            resolution=self.model.config.dem.resolution,
            decoded=True,
            decoder_offset=self.model.config.decoder_offset,
        )

    def _verify(self, query: wire.KeyframeMessage, robot: str, matches: list[Match]) -> list[InterRobotLoop]:
        loops = []
        for match in [m for m in matches if m.is_loop][: self.max_closures]:
            candidate = self.get(robot, match.candidate_id)
            try:
                closure = self.close(query, candidate, match.yaw)
            except ClosureError as exc:
                log.info(
                    "%s/%d vs %s/%d: no closure (%s)", query.robot, query.keyframe_id, robot, match.candidate_id, exc
                )
                continue
            if closure.accepted:
                loops.append(InterRobotLoop(query, candidate, match.distance, closure))
        return loops

    def close_stores(self) -> None:
        self._descriptors.shutdown()
        for detector in self._detectors.values():
            detector.database.close()
