"""Inter-robot loop detection and closure on wire keyframes (seed 7.5.3).

A robot only ever receives another robot's wire keyframe (canonicalisation + quantised latent). Every
robot's keyframes go into their own ``PlaceDatabase`` (one SQLite file per robot under a state folder,
so a restarted agent keeps what it had received) searched by a ``LoopDetector``: candidates from the
yaw-invariant global descriptor, re-ranked by DYT + Difference-CNN distance. A candidate within the
threshold is closed on the *decoded* DEMs plus the two canonicalisations, and kept when the closure's
verification accepts it.
"""

from __future__ import annotations

import logging
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from findernet.closure import ClosureConfig, LoopClosure, close
from findernet.config import SubmapConfig
from findernet.database import Keyframe, PlaceDatabase
from findernet.dem import dem_from_points
from findernet.detect import DetectionConfig, LoopDetector, Match
from findernet.errors import ClosureError, InvalidScanError, NoGroundPlaneError
from findernet.models import FinderNet, ModelConfig, decode_latents, encode_dems, load_model, weights_path
from findernet.multirobot import wire
from findernet.submap import submap_scan

log = logging.getLogger("findernet.multirobot")

# Between robots there is no shared pose prior and the viewpoints differ more than along one robot's
# drive (another platform, another altitude), so the learned stages rank the true place lower: more
# descriptor candidates go to the network, and more of those to DEM verification, than within one robot.
# The hand-made global descriptor is the weak stage between drones (true place in its top 100 of 300 for
# 89 % of one flight's queries) while the network still ranks it among its best 60 for all of them, so
# up to 300 candidates are re-ranked (a 300-keyframe database whole, about 2 ms each) and 60 verified
# (about 8 ms each).
# The learned distance is no loop test for drones (it was trained on cars); the verification score is:
# 0.75 keeps every detected loop correct on a held-out two-drone flight (simulate --trajectory multi
# --robots 2 --platforms drone,drone --drone-altitude 3,12 --drone-tilt 30 --frames 300 --seed 6).
INTER_ROBOT_DETECTION = DetectionConfig(top_k=300, verify=60, verified_threshold=0.75)


DECODED_CACHE = 256  # decoded DEMs kept for closure (cpu: 160 kB each, 41 MB in all)


def get_model(name: str = "cpu", weights=None, device: str = "cpu", seed: int = 0) -> FinderNet:
    """The shipped model ``name`` (or ``weights``); while no weights ship, a seeded random model, with a warning."""
    if weights is None and not weights_path(name).is_file():
        log.warning("no shipped weights for the %r model (%s): using a randomly initialised model (seed %d)",
                    name, weights_path(name), seed)
        torch.manual_seed(seed)
        return FinderNet(ModelConfig.named(name)).to(device).eval()
    return load_model(name, device=device, weights=weights)


def model_fingerprint(model: FinderNet) -> int:
    """CRC32 of the autoencoder weights and DEM geometry: robots must share them to compare latents."""
    crc = zlib.crc32(repr(sorted(model.config.dem.to_dict().items())).encode())
    for key, value in sorted(model.state_dict().items()):
        if key.startswith("autoencoder."):
            crc = zlib.crc32(value.detach().cpu().contiguous().numpy().tobytes(), zlib.crc32(key.encode(), crc))
    return crc


def to_wire(keyframe: Keyframe, robot: str, model_tag: int, covariance=None) -> wire.Keyframe:
    """A database keyframe (from ``LoopDetector.make_keyframe``) as the message another robot receives."""
    return wire.Keyframe(
        robot=robot, keyframe_id=int(keyframe.id), timestamp=float(keyframe.timestamp or 0.0),
        latent=np.asarray(keyframe.latent, np.float32), roll_deg=keyframe.roll_deg, pitch_deg=keyframe.pitch_deg,
        plane=np.zeros(4, np.float32) if keyframe.plane is None else np.asarray(keyframe.plane, np.float32),
        sensor_height=keyframe.sensor_height, pose=keyframe.pose_prior,
        covariance=None if keyframe.pose_prior is None else covariance, model_tag=model_tag)


def to_database(model: FinderNet, keyframe: wire.Keyframe) -> Keyframe:
    """A received keyframe as a database keyframe; the descriptor is recomputed (it is not sent)."""
    with torch.inference_mode():
        latent = torch.from_numpy(keyframe.latent)[None].to(model.device)
        descriptor = model.global_descriptor(latent)[0].cpu().numpy()
    return Keyframe(id=keyframe.keyframe_id, latent=keyframe.latent, descriptor=descriptor,
                    roll_deg=keyframe.roll_deg, pitch_deg=keyframe.pitch_deg, plane=keyframe.plane,
                    sensor_height=keyframe.sensor_height, timestamp=keyframe.timestamp, pose_prior=keyframe.pose,
                    source=keyframe.robot)


def make_wire_keyframes(model: FinderNet, sequence, indices, robot: str, bits: int = wire.DEFAULT_BITS,
                        progress: bool = True, submap: SubmapConfig = SubmapConfig()
                        ) -> tuple[list[wire.Keyframe], list[int]]:
    """A robot's scans (or submaps, ``findernet.submap``) as the other robots decode them (front-end, then
    the wire round trip). Scans without a usable ground plane are skipped; returns (keyframes, indices kept)."""
    from tqdm import tqdm

    tag = model_fingerprint(model)
    keyframes, kept = [], []
    times = sequence.times
    for k in tqdm(indices, desc=f"robot {robot}: front-end + wire", unit="scan", disable=not progress):
        try:
            canonical, dem = dem_from_points(submap_scan(sequence, k, submap), model.config.dem)
        except (NoGroundPlaneError, InvalidScanError) as exc:
            log.warning("robot %s, scan %d skipped: %s", robot, k, exc)
            continue
        latent = encode_dems(model, [dem])[0]
        keyframe = wire.Keyframe(robot, int(sequence.frame_ids[k]), float(times[k]) if times is not None else 0.0,
                                 latent, canonical.roll_deg, canonical.pitch_deg,
                                 np.asarray(canonical.plane, np.float32), canonical.sensor_height, model_tag=tag)
        keyframes.append(wire.decode(wire.encode(keyframe, bits)))  # what the other robots see
        kept.append(k)
    return keyframes, kept


@dataclass(frozen=True)
class InterRobotLoop:
    """A verified loop: ``T`` maps points of the match's scan into the query's sensor frame."""

    query: wire.Keyframe
    match: wire.Keyframe
    distance: float
    closure: LoopClosure

    def to_dict(self) -> dict:
        return {"query_robot": self.query.robot, "query_keyframe": self.query.keyframe_id,
                "match_robot": self.match.robot, "match_keyframe": self.match.keyframe_id,
                "distance": self.distance, "T": np.round(self.closure.T, 9).tolist(),
                "closure": self.closure.to_dict()}


class InterRobotDetector:
    """This robot's keyframes against every other robot's, each robot in its own PlaceDatabase."""

    def __init__(self, model: FinderNet, robot: str, state_dir, detection: DetectionConfig | None = None,
                 closure: ClosureConfig | None = None, dyt_prior: bool = True, max_closures: int = 3):
        self.model = model
        self.robot = wire.check_robot_id(robot)
        self.state_dir = Path(state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.detection = detection or INTER_ROBOT_DETECTION
        self.closure_config = closure or ClosureConfig(icp=False)
        self.dyt_prior = dyt_prior
        self.max_closures = max_closures
        self._detectors: dict[str, LoopDetector] = {}
        self._keyframes: dict[tuple[str, int], wire.Keyframe] = {}
        self._dems: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()  # the DECODED_CACHE last used
        for path in sorted(self.state_dir.glob("*.sqlite")):
            self._detector(path.stem)

    def _detector(self, robot: str) -> LoopDetector:
        """The robot's detector; opening its store restores what an earlier run had received."""
        if robot not in self._detectors:
            database = PlaceDatabase(self.state_dir / f"{wire.check_robot_id(robot)}.sqlite")
            self._detectors[robot] = LoopDetector(self.model, database, self.detection, closure=self.closure_config)
            tag = model_fingerprint(self.model)
            for stored in database.get_many(database.ids):
                self._keyframes[robot, stored.id] = to_wire(stored, robot, tag)
        return self._detectors[robot]

    def make_keyframe(self, points, keyframe_id: int, pose=None, timestamp=None) -> Keyframe:
        """This robot's front-end: canonicalise, rasterise and encode one of its own scans."""
        return self._detector(self.robot).make_keyframe(points, keyframe_id, pose, timestamp)

    def known(self, robot: str) -> set[int]:
        """Keyframe ids of ``robot`` already held (received, or restored from the state folder)."""
        return {keyframe_id for r, keyframe_id in self._keyframes if r == robot}

    def robots(self) -> list[str]:
        return sorted(self._detectors)

    def get(self, robot: str, keyframe_id: int) -> wire.Keyframe | None:
        """The keyframe held for (robot, id), or None."""
        return self._keyframes.get((robot, keyframe_id))

    def keyframes(self, robot: str) -> list[wire.Keyframe]:
        return [kf for (r, _), kf in sorted(self._keyframes.items()) if r == robot]

    def add(self, keyframe: wire.Keyframe) -> list[InterRobotLoop]:
        """Store a keyframe (this robot's or another's) and return the loops it closes with the other side:
        own keyframes are matched against every other robot, others' against this robot's."""
        key = (keyframe.robot, keyframe.keyframe_id)
        if key in self._keyframes:
            return []
        database_keyframe = to_database(self.model, keyframe)
        if keyframe.robot == self.robot:
            others = [self._detectors[r] for r in self.robots() if r != self.robot]
        else:
            others = [self._detector(self.robot)]
        loops = []
        for detector in others:
            if len(detector.database):
                matches = detector.query(database_keyframe)
                loops += self._verify(keyframe, detector.database.path.stem, matches)
        self._detector(keyframe.robot).add(database_keyframe)
        self._keyframes[key] = keyframe
        return loops

    def decoded_dem(self, keyframe: wire.Keyframe) -> np.ndarray:
        """The DEM reconstructed from the latent (heights >= 0, like a rasterised DEM)."""
        key = (keyframe.robot, keyframe.keyframe_id)
        if key in self._dems:
            self._dems.move_to_end(key)
        else:
            self._dems[key] = decode_latents(self.model, keyframe.latent[None])[0]
            if len(self._dems) > DECODED_CACHE:
                self._dems.popitem(last=False)
        return self._dems[key]

    def close(self, query: wire.Keyframe, match: wire.Keyframe, yaw: float | None) -> LoopClosure:
        """T mapping the match's points into the query's frame, from the decoded DEMs (seed 7.5.3)."""
        return close(query, match, self.decoded_dem(query), self.decoded_dem(match),
                     yaw_prior=yaw if self.dyt_prior else None, config=self.closure_config,
                     resolution=self.model.config.dem.resolution, decoded=True,
                     decoder_offset=self.model.config.decoder_offset)

    def _verify(self, query: wire.Keyframe, robot: str, matches: list[Match]) -> list[InterRobotLoop]:
        loops = []
        for match in [m for m in matches if m.is_loop][: self.max_closures]:
            candidate = self._keyframes[robot, match.candidate_id]
            try:
                closure = self.close(query, candidate, match.yaw)
            except ClosureError as exc:
                log.info("%s/%d vs %s/%d: no closure (%s)", query.robot, query.keyframe_id, robot,
                         match.candidate_id, exc)
                continue
            if closure.accepted:
                loops.append(InterRobotLoop(query, candidate, match.distance, closure))
        return loops

    def close_stores(self) -> None:
        for detector in self._detectors.values():
            detector.database.close()

