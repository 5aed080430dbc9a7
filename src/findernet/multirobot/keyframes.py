"""Scans -> wire keyframes, and inter-robot matching of keyframes (seed 7.5.3).

A robot only ever receives another robot's wire keyframe (canonicalisation + quantised latent), so
everything here works from that: candidates by the yaw-invariant global descriptor, re-ranking by the
learned DYT + Difference-CNN distance, and closure on the *decoded* DEMs plus the two canonicalisations.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass

import numpy as np
import torch

from findernet.canonical import canonicalize
from findernet.closure import ClosureConfig, LoopClosure, close
from findernet.dem import rasterize
from findernet.errors import CheckpointError
from findernet.models import FinderNet, ModelConfig, encode_dems, load_model, weights_path
from findernet.multirobot import wire

log = logging.getLogger("findernet.multirobot")


def get_model(name: str = "cpu", weights=None, device: str = "cpu", seed: int = 0) -> FinderNet:
    """The shipped model ``name`` (or ``weights``); while no weights ship, a seeded random model, with a warning."""
    if weights is None and not weights_path(name).is_file():
        log.warning("no shipped weights for the %r model (%s): using a randomly initialised model (seed %d)",
                    name, weights_path(name), seed)
        torch.manual_seed(seed)
        return FinderNet(ModelConfig.named(name)).to(device).eval()
    return load_model(name, device=device, weights=weights)


def model_fingerprint(model: FinderNet) -> int:
    """CRC32 of the encoder/decoder weights and the DEM geometry: robots must share them to compare latents."""
    crc = zlib.crc32(repr(model.config.dem.to_dict()).encode())
    for key, value in sorted(model.state_dict().items()):
        if key.startswith("autoencoder."):
            crc = zlib.crc32(value.detach().cpu().contiguous().numpy().tobytes(), zlib.crc32(key.encode(), crc))
    return crc


def make_keyframe(model: FinderNet, points: np.ndarray, robot: str, keyframe_id: int, timestamp: float,
                  pose: np.ndarray | None = None, covariance: np.ndarray | None = None,
                  model_tag: int | None = None) -> wire.Keyframe:
    """Canonicalise a scan, rasterise it at the model's DEM geometry, encode it: a keyframe ready to send."""
    canonical = canonicalize(points)
    dem = rasterize(canonical, model.config.dem)
    latent = encode_dems(model, [dem])[0]
    return wire.Keyframe(
        robot=robot, keyframe_id=int(keyframe_id), timestamp=float(timestamp), latent=latent,
        roll_deg=canonical.roll_deg, pitch_deg=canonical.pitch_deg, plane=np.asarray(canonical.plane, np.float32),
        sensor_height=canonical.sensor_height, pose=pose, covariance=covariance,
        model_tag=model_fingerprint(model) if model_tag is None else model_tag)


@dataclass(frozen=True)
class Candidate:
    """One scored pair: database keyframe ``a`` (another robot's) against query keyframe ``b``."""

    a: wire.Keyframe
    b: wire.Keyframe
    distance: float
    yaw: float  # radians, DYT yaw of T_ab


@dataclass(frozen=True)
class InterRobotLoop:
    """An accepted loop between two robots: T_ab maps points of b's scan into a's sensor frame."""

    candidate: Candidate
    closure: LoopClosure

    def to_dict(self) -> dict:
        c = self.candidate
        return {"robot_a": c.a.robot, "keyframe_a": c.a.keyframe_id, "robot_b": c.b.robot,
                "keyframe_b": c.b.keyframe_id, "distance": c.distance, "dyt_yaw_deg": float(np.degrees(c.yaw)),
                "closure": self.closure.to_dict()}


class KeyframeMatcher:
    """Scores query keyframes against a growing set of another robot's keyframes, and closes loops."""

    def __init__(self, model: FinderNet, top_k: int = 5, threshold: float | None = None,
                 closure_config: ClosureConfig = ClosureConfig(icp=False), dyt_prior: bool = True):
        self.model = model
        self.dyt_prior = dyt_prior
        self.top_k = top_k
        self.threshold = threshold
        self.closure_config = closure_config
        self._descriptors: dict[tuple[str, int], np.ndarray] = {}
        self._dems: dict[tuple[str, int], np.ndarray] = {}

    @staticmethod
    def _key(keyframe: wire.Keyframe) -> tuple[str, int]:
        return keyframe.robot, keyframe.keyframe_id

    def _tensor(self, keyframes) -> torch.Tensor:
        return torch.from_numpy(np.stack([k.latent for k in keyframes])).to(self.model.device)

    def descriptor(self, keyframe: wire.Keyframe) -> np.ndarray:
        key = self._key(keyframe)
        if key not in self._descriptors:
            with torch.no_grad():
                self._descriptors[key] = self.model.global_descriptor(self._tensor([keyframe]))[0].cpu().numpy()
        return self._descriptors[key]

    def decoded_dem(self, keyframe: wire.Keyframe) -> np.ndarray:
        """The DEM the receiver reconstructs from the latent (heights >= 0, as rasterised DEMs)."""
        key = self._key(keyframe)
        if key not in self._dems:
            with torch.no_grad():
                dem = self.model.decode(self._tensor([keyframe]))[0, 0].cpu().numpy()
            self._dems[key] = np.clip(dem, 0.0, None).astype(np.float32)
        return self._dems[key]

    def score(self, database: list[wire.Keyframe], query: wire.Keyframe) -> list[Candidate]:
        """The top-k database keyframes by descriptor, re-ranked by the learned distance (best first)."""
        if not database:
            return []
        similarity = np.stack([self.descriptor(k) for k in database]) @ self.descriptor(query)
        order = np.argsort(-similarity, kind="stable")[: self.top_k]
        chosen = [database[i] for i in order]
        with torch.no_grad():
            latent_a = self._tensor(chosen)
            latent_b = self._tensor([query]).expand(len(chosen), -1, -1, -1)
            yaw, rotated = self.model.align(latent_a, latent_b)
            distance = self.model.distance_aligned(rotated, latent_b)
        scored = [Candidate(a, query, float(d), float(y)) for a, d, y in
                  zip(chosen, distance.cpu().numpy().reshape(-1), yaw.cpu().numpy().reshape(-1), strict=True)]
        return sorted(scored, key=lambda c: c.distance)

    def close(self, candidate: Candidate) -> LoopClosure:
        """Relative pose from the decoded DEMs, seeded with the DYT yaw unless ``dyt_prior`` is off (seed 7.5.3)."""
        return close(candidate.a, candidate.b, self.decoded_dem(candidate.a), self.decoded_dem(candidate.b),
                     yaw_prior=candidate.yaw if self.dyt_prior else None, config=self.closure_config,
                     resolution=self.model.config.dem.resolution)

    def loops(self, database: list[wire.Keyframe], query: wire.Keyframe) -> list[InterRobotLoop]:
        """Candidates within the distance threshold (all top-k when there is none) that pass closure
        verification; each is a loop."""
        found = []
        for candidate in self.score(database, query):
            if self.threshold is not None and candidate.distance > self.threshold:
                continue
            closure = self.close(candidate)
            if closure.accepted:
                found.append(InterRobotLoop(candidate, closure))
        return found
