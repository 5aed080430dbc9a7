"""Two-stage loop detection against a PlaceDatabase: cheap candidates first, learned re-ranking second.

Stage (a) picks candidates: the keyframes whose pose prior lies within ``radius`` of the query's prior
(the seed's 15 m factor-graph search, 7.3), or, without a prior, the ``top_k`` nearest global
descriptors in a FAISS inner-product index (descriptors are L2-normalized and yaw-invariant, so this
is cosine similarity; exact up to ``IndexConfig.flat_max`` keyframes, an inverted file above). Stage (b) re-ranks the
candidates, in batches, by DYT alignment followed by the Difference-CNN distance; a match at or below
``threshold`` is a loop.  Stage (c) verifies the ``verify``
best of them geometrically: their DEMs, decoded from the stored latents, are registered to the query's
(the closure's DEM stage, DYT's yaw as prior); the structure agreement (fitness), less a penalty per
metre of registered offset (of two candidates that register alike, the nearer place is the better loop),
orders them, and a loop must also pass the closure's own check.  The per-query cost is therefore one
encoder pass, one FAISS search, ``top_k`` network passes and ``verify`` DEM registrations, whatever the
database size.

``detect_sequence`` stores each scan's keyframe together with what its query found (a database note, one
transaction), and a scan it skips as a note alone, so a run killed at any point resumes from its last
commit and ends with the results of an uninterrupted run.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import faiss
import numpy as np
import torch

from findernet.canonical import canonicalize
from findernet.closure import ClosureConfig, decoded_config, register_dems, registration_verified
from findernet.config import CanonicalConfig, Config
from findernet.database import PlaceDatabase, PlaceRecord
from findernet.dem import rasterize
from findernet.errors import (
    ClosureError,
    ConfigError,
    DatabaseError,
    InvalidScanError,
    NoGroundPlaneError,
    ScanReadError,
)
from findernet.io import as_xyzi, read_scan

FRONT_END = ("canonicalise", "dem", "encode")
STAGES = (*FRONT_END, "candidates", "rerank", "verify", "total")
SKIPPABLE = (ScanReadError, InvalidScanError, NoGroundPlaneError)  # a scan that cannot be read or levelled
SETTINGS_KEY = "detect_settings"  # database metadata: what a run's results depend on besides the scans
INDEX_FILE = "ivf"  # the inverted file saved beside a store: <db>.ivf

log = logging.getLogger(__name__)


def _unit_rows(descriptors) -> np.ndarray:
    """Float32 rows scaled to unit L2 norm, so that FAISS inner products are cosine similarities."""
    rows = np.array(descriptors, dtype=np.float32, copy=True).reshape(-1, np.shape(descriptors)[-1])
    faiss.normalize_L2(rows)
    return rows


def _write_index(index, path: Path) -> None:
    """``faiss.write_index`` with its I/O failures as OSError."""
    try:
        faiss.write_index(index, str(path))
    except RuntimeError as exc:
        raise OSError(str(exc).splitlines()[0]) from exc


@dataclass(frozen=True)
class IndexConfig(Config):
    """The FAISS index over the (D = 512) descriptors, chosen by size.

    Up to ``flat_max`` keyframes an exact flat index (search cost linear in size: ~1 ms at 10^4); above, an
    inverted file (``IndexIVFFlat``): ``nlist`` k-means cells, trained on the descriptors at hand when the flat
    index is outgrown (at least 39 and at most 64 a cell), a search scanning the ``nprobe`` cells nearest the
    query with exact inner products; D x 4 + 8 bytes a keyframe.  Chosen over HNSW for queries from real scans,
    which sit apart from the dense clusters of stored copies, where HNSW's greedy walk stops early: on the
    development store (benchmarks/query.py's generator, seed 1, 10^5 keyframes) HNSW M 32 / efConstruction 80 /
    efSearch 128 found 0.72 of the exact top-10 of 120 such queries (0.99 only at efConstruction 200 / efSearch
    1024, with a 3.5-minute build), this index 0.998 (and 0.995 of perturbed-latent queries, whose misses are all
    exact ties).  Measured then on the seed-0 store: recall 0.9996 at 10^5 (real-scan queries 0.990), 2.0 ms a
    search (exact flat 12.2 ms), built in 2.4 s; 0.9994 at 10^6, 16 ms a search (exact 106 ms), built in 17 s,
    2.1 GB.  A search whose exclusion window leaves at most ``flat_max`` keyframes eligible is exact whatever the
    index.
    """

    flat_max: int = 10_000
    nlist: int = 256
    nprobe: int = 32

    def __post_init__(self):
        if self.nlist < 1 or not 1 <= self.nprobe <= self.nlist or self.flat_max < 39 * self.nlist:
            raise ConfigError(f"IndexConfig: nlist >= 1, 1 <= nprobe <= nlist and flat_max >= 39 x nlist (k-means "
                              f"training points) required, got flat_max {self.flat_max}, nlist {self.nlist}, nprobe "
                              f"{self.nprobe}")

    def grown(self, index, rows: np.ndarray):
        """The index to add ``rows`` to: a new flat one, the same one, or an inverted file trained on the flat
        index's vectors and ``rows`` and holding the former, once the total passes ``flat_max``."""
        if index is None:
            index = faiss.IndexFlatIP(rows.shape[1])
        if isinstance(index, faiss.IndexFlat) and index.ntotal + len(rows) > self.flat_max:
            held = index.reconstruct_n(0, index.ntotal)
            cells = faiss.IndexIVFFlat(faiss.IndexFlatIP(index.d), index.d, self.nlist, faiss.METRIC_INNER_PRODUCT)
            cells.cp.max_points_per_centroid = 64  # k-means on a sample: seconds, whatever the store's size
            cells.train(np.concatenate([held, rows]))
            cells.add(held)
            index = cells
        return index

    def search(self, index, rows: np.ndarray, k: int, eligible: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k (scores, positions) among the first ``eligible`` vectors of the index; exact when at most
        ``flat_max`` are eligible (an inverted file then scans every cell), else ``nprobe`` cells, scaled up by the
        share the window excludes (the excluded recent keyframes crowd the cells nearest the query)."""
        selector = faiss.IDSelectorRange(0, eligible) if eligible < index.ntotal else None
        if isinstance(index, faiss.IndexIVF):
            probes = index.nlist
            if eligible > self.flat_max:
                probes = min(probes, math.ceil(self.nprobe * index.ntotal / eligible))
            return index.search(rows, k, params=faiss.SearchParametersIVF(sel=selector, nprobe=probes))
        return index.search(rows, k, params=faiss.SearchParameters(sel=selector))


@dataclass(frozen=True)
class DetectionConfig(Config):
    """Candidate search and re-ranking settings of ``LoopDetector``."""

    radius: float = 15.0  # m, pose-prior search radius (seed 7.3)
    top_k: int = 10  # FAISS candidates re-ranked when there is no pose prior
    max_radius_candidates: int = 32  # the closest this many keyframes inside the radius are re-ranked
    # learned distance at or below which a match is a loop: shipped cpu weights, held-out simulated town
    # (seed 0, every 4th of 1000 scans): P1 precision 0.99 / recall 0.68 here, max F1 0.90 at 4.38
    threshold: float = 3.5
    batch_size: int = 16  # candidate pairs per network pass
    verify: int = 3  # best re-ranked candidates verified by DEM registration (0: the network's order only)
    # verification score per metre of registered offset: 20 m weighs as much as all the structure agreement
    offset_weight: float = 0.05
    # with verification, a loop is a match the closure's check accepts and whose Verification.score is at or
    # below this, whatever its learned distance; None: the learned distance's threshold decides as well
    verified_threshold: float | None = None
    index: IndexConfig = IndexConfig()  # FAISS index policy (flat, then inverted file); a dict becomes one

    def __post_init__(self):
        if isinstance(self.index, dict):
            object.__setattr__(self, "index", IndexConfig.from_dict(self.index))
        if self.radius <= 0 or self.top_k < 1 or self.max_radius_candidates < 1 or self.batch_size < 1:
            raise ConfigError("DetectionConfig: radius > 0, top_k >= 1, max_radius_candidates >= 1 and "
                              "batch_size >= 1 required")
        if self.verify < 0 or self.offset_weight < 0:
            raise ConfigError(f"DetectionConfig: verify and offset_weight must be >= 0, got {self.verify} and "
                              f"{self.offset_weight}")
        if self.verified_threshold is not None and not math.isfinite(self.verified_threshold):
            raise ConfigError(f"DetectionConfig: verified_threshold must be finite or None, got "
                              f"{self.verified_threshold}")


@dataclass(frozen=True)
class Match:
    """A re-ranked candidate: ``yaw`` (radians) is the yaw of relative_pose(pose_query, pose_candidate),
    i.e. of the transform mapping the candidate's canonical frame into the query's."""

    query_id: int | None
    candidate_id: int
    distance: float
    yaw: float
    is_loop: bool
    similarity: float = math.nan  # descriptor cosine similarity (FAISS stage), NaN when not computed
    prior_distance: float = math.nan  # m between the pose priors, NaN without priors
    fitness: float = math.nan  # DEM structure agreement of the verification stage, NaN when not verified
    psr: float = math.nan  # its correlation peak-to-sidelobe ratio
    offset: float = math.nan  # m, the registered planar offset between the two canonical frames
    verification: float = math.nan  # Verification.score, NaN when not verified

    @property
    def yaw_deg(self) -> float:
        return math.degrees(self.yaw)

    @property
    def score(self) -> float:
        """What matches are ranked by, small = confident: the verification score when verified, else the
        distance."""
        return self.verification if math.isfinite(self.verification) else self.distance


@dataclass(frozen=True)
class Verification:
    """Stage (c) for one candidate: its decoded DEM's registration to the query's."""

    fitness: float  # structure agreement, 0 when the registration failed
    psr: float
    offset: float  # m, registered planar offset of the candidate's canonical frame, 0 when it failed
    accepted: bool  # the closure's DEM check passed

    def score(self, offset_weight: float) -> float:
        """Small = confident: 1 - fitness, plus ``offset_weight`` per metre of offset, plus 1 when the
        closure's check rejects the registration (so accepted ones come first)."""
        return 1.0 - self.fitness + offset_weight * self.offset + (0.0 if self.accepted else 1.0)


def verify_candidates(model, query_latent, candidate_latents, yaws, config: ClosureConfig) -> list[Verification]:
    """Decode the query's and the candidates' latents (C x h x w, B x C x h x w) and register each
    candidate DEM to the query's with its DYT yaw (of T_query,candidate) as prior; ``config`` should
    come from ``closure.decoded_config``."""
    from findernet.models import decode_latents

    dems = decode_latents(model, np.concatenate([np.asarray(query_latent, dtype=np.float32)[None],
                                                 np.asarray(candidate_latents, dtype=np.float32)]))
    results = []
    for dem, yaw in zip(dems[1:], yaws, strict=True):
        try:
            registration = register_dems(dems[0], dem, model.config.dem.resolution, float(yaw), config)
        except ClosureError:
            results.append(Verification(0.0, 0.0, 0.0, False))
            continue
        results.append(Verification(float(registration.fitness), float(registration.psr),
                                    float(np.hypot(*registration.translation)),
                                    registration_verified(registration, config)))
    return results


def pick_verified(model, query_latent, candidate_latents, yaws, distances, verify: int, config: ClosureConfig,
                  offset_weight: float = DetectionConfig.offset_weight) -> tuple[int, float]:
    """Stage (c) for a query of the evaluation code: of the ``verify`` candidates nearest by learned
    distance, the one whose decoded DEM verifies best; returns (its position, its Verification.score)."""
    head = np.argsort(distances, kind="stable")[:verify]
    checks = verify_candidates(model, query_latent, np.asarray(candidate_latents)[head], np.asarray(yaws)[head],
                               config)
    scores = [c.score(offset_weight) for c in checks]
    best = int(np.argmin(scores))
    return int(head[best]), scores[best]


@dataclass
class QueryTimings:
    """Seconds spent per stage by the last query (or add_scan) of a LoopDetector."""

    seconds: dict = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))

    def add(self, stage: str, started: float) -> float:
        now = time.perf_counter()
        self.seconds[stage] += now - started
        return now


class LoopDetector:
    """Front-end (canonicalize -> DEM -> encode) plus two-stage search over a PlaceDatabase.

    The FAISS index mirrors the database (its type by ``config.index``); keyframes added through the detector go
    into both.  An inverted file is saved beside the store (``<db>.ivf``, verified by the SHA-256 the store
    records) whenever opening or adding leaves ``save_every`` keyframes (or a tenth of the saved ones) unsaved, and
    by ``save_index``; creating a detector loads it and adds only the keyframes stored since (a flat index, or a
    saved one that does not verify, is rebuilt from the store's descriptors, streamed).
    """

    def __init__(self, model, database: PlaceDatabase, config: DetectionConfig | None = None,
                 canonical_config: CanonicalConfig | None = None, closure: ClosureConfig | None = None,
                 save_every: int = 10_000):
        self.model = model.eval()
        self.database = database
        self.config = config or DetectionConfig()
        self.canonical_config = canonical_config or CanonicalConfig()
        self.registration_config = decoded_config(closure or ClosureConfig(icp=False))
        model_config = model.config
        expected = (model_config.latent_channels, model_config.latent_size, model_config.latent_size)
        if database.latent_shape is not None and database.latent_shape != expected:
            raise DatabaseError(
                f"{database.path}: holds latents of shape {database.latent_shape}, the {model_config.name!r} "
                f"model makes {expected}; use the configuration the database was built with"
            )
        self.save_every = save_every
        self.index = self._saved_index()
        self.index_loaded = 0 if self.index is None else self.index.ntotal  # keyframes the saved index held
        self._saved_rows = self.index_loaded
        for descriptors in database.descriptor_batches(start=self.index_loaded):
            self._index_rows(descriptors)
        self._save_when_due()
        self.timings = QueryTimings()

    # --- the saved index ---------------------------------------------------------------------------
    def _index_settings(self) -> dict:
        """What a saved index must have been built with to be used: its cell count and the descriptor size."""
        return {"nlist": self.config.index.nlist, "descriptor_dim": self.database.meta.get("descriptor_dim")}

    def _saved_index(self):
        """The inverted file saved beside the store, if the store has outgrown the flat index and the file
        verifies (hash, size, row count, settings: checked before FAISS parses it); else None."""
        if len(self.database) <= self.config.index.flat_max:
            return None
        found = self.database.derived(INDEX_FILE, self._index_settings())
        if found is None:
            return None
        path, rows = found
        try:
            index = faiss.read_index(str(path))
        except RuntimeError as exc:
            log.warning("%s: not readable by this FAISS (%s); rebuilding it", path, str(exc).splitlines()[0])
            return None
        expected = (isinstance(index, faiss.IndexIVFFlat) and index.ntotal == rows
                    and index.nlist == self.config.index.nlist and index.metric_type == faiss.METRIC_INNER_PRODUCT)
        if not expected:
            log.warning("%s: not the index recorded (%s of %d vectors); rebuilding it", path, type(index).__name__,
                        index.ntotal)
            return None
        return index

    def save_index(self) -> None:
        """Save the inverted file beside the store so that the next detector loads it instead of training and
        filling a new one (a flat index is not saved: rebuilding it costs what reading it would); DatabaseError
        if it cannot be written."""
        if isinstance(self.index, faiss.IndexIVF):
            self.database.save_derived(INDEX_FILE, partial(_write_index, self.index), self.index.ntotal,
                                       self._index_settings())
            self._saved_rows = self.index.ntotal

    def _save_when_due(self) -> None:
        """Save the index once ``save_every`` keyframes, or a tenth of those saved if more, are not in the saved
        one (rewriting 2 GB at 10^6 then costs < 0.1 ms an add); a failure is only a warning (the next open adds
        what is missing)."""
        unsaved = 0 if self.index is None else self.index.ntotal - self._saved_rows
        if isinstance(self.index, faiss.IndexIVF) and unsaved >= max(self.save_every, self._saved_rows // 10):
            try:
                self.save_index()
            except DatabaseError as exc:
                log.warning("%s; the next open rebuilds it", exc)

    # --- front-end ---------------------------------------------------------------------------------
    def make_keyframe(self, points, keyframe_id: int, pose_prior=None, timestamp=None, source: str = "") -> PlaceRecord:
        """Canonicalize, rasterize and encode one scan (an N x 3/4 array or a point-cloud file)."""
        timings = self.timings = QueryTimings()
        started = time.perf_counter()
        if isinstance(points, (str, Path)):
            source = source or str(points)
            points = read_scan(points)
        else:
            points = as_xyzi(points, source or "array")
        try:
            canonical = canonicalize(points, self.canonical_config)
        except NoGroundPlaneError as exc:
            raise NoGroundPlaneError(f"{source or 'scan'}: {exc}") from exc
        started = timings.add("canonicalise", started)
        dem = rasterize(canonical, self.model.config.dem)
        started = timings.add("dem", started)
        with torch.inference_mode():
            heights = torch.from_numpy(dem.heights)[None, None].to(self.model.device)
            latent = self.model.encode(heights)
            descriptor = self.model.global_descriptor(latent)
        keyframe = PlaceRecord(
            id=int(keyframe_id), latent=latent[0].cpu().numpy(), descriptor=descriptor[0].cpu().numpy(),
            roll_deg=canonical.roll_deg, pitch_deg=canonical.pitch_deg, plane=np.asarray(canonical.plane),
            sensor_height=canonical.sensor_height, timestamp=timestamp,
            pose_prior=None if pose_prior is None else np.asarray(pose_prior, dtype=np.float64), source=source,
        )
        timings.add("encode", started)
        return keyframe

    def add(self, keyframe: PlaceRecord, note: dict | None = None) -> None:
        """Store a ready keyframe durably (with an optional note, in the same transaction) and index its
        descriptor."""
        self.database.add(keyframe, note)
        self._index_rows(keyframe.descriptor)
        self._save_when_due()

    def add_many(self, keyframes: list[PlaceRecord], notes: list | None = None) -> None:
        """Store keyframes in one transaction (``PlaceDatabase.add_many``) and index their descriptors."""
        if not keyframes:
            return
        self.database.add_many(keyframes, notes)
        self._index_rows(np.stack([keyframe.descriptor for keyframe in keyframes]))
        self._save_when_due()

    def _index_rows(self, descriptors) -> None:
        """Add descriptors to the index (made, or migrated to an inverted file, by the index policy)."""
        rows = _unit_rows(descriptors)
        self.index = self.config.index.grown(self.index, rows)
        self.index.add(rows)

    def add_scan(self, points, pose_prior=None, timestamp=None, keyframe_id: int | None = None,
                 source: str = "") -> PlaceRecord:
        """canonicalize -> DEM -> encode -> store; the id defaults to the next free integer."""
        if keyframe_id is None:
            keyframe_id = int(self.database.ids.max()) + 1 if len(self.database) else 0
        keyframe = self.make_keyframe(points, keyframe_id, pose_prior, timestamp, source)
        self.add(keyframe)
        return keyframe

    # --- search ------------------------------------------------------------------------------------
    def query(self, query, pose_prior=None, exclude_recent: int = 0, exhaustive: bool = False) -> list[Match]:
        """Matches of a scan (array or file) or a PlaceRecord, best first.

        ``exclude_recent``: the most recently added keyframes to leave out (a temporal exclusion window).
        ``pose_prior`` (4 x 4, in the database's frame) switches stage (a) to the radius search; a query
        PlaceRecord's own stored prior is not used implicitly (it may live in another robot's frame).
        ``exhaustive`` re-ranks every eligible keyframe instead (the reference the two stages approximate).
        """
        total_started = time.perf_counter()
        if len(self.database) == 0:
            raise DatabaseError(f"{self.database.path}: the place database is empty; add keyframes before querying")
        if exclude_recent < 0:
            raise ConfigError(f"exclude_recent must be >= 0, got {exclude_recent}")
        if isinstance(query, PlaceRecord):
            keyframe = query
            self.timings = QueryTimings()
        else:
            keyframe = self.make_keyframe(query, -1, pose_prior)
        timings = self.timings
        prior = pose_prior
        started = time.perf_counter()
        eligible = len(self.database) - int(exclude_recent)
        if eligible <= 0:
            return []
        similarity = prior_distance = None
        if exhaustive:
            positions = np.arange(eligible)
        elif prior is not None:
            positions, prior_distance = self._near_prior(np.asarray(prior, dtype=np.float64), eligible)
        else:
            positions, similarity = self.nearest_descriptors(keyframe.descriptor, eligible)
        started = timings.add("candidates", started)
        query_id = None if keyframe.id < 0 else keyframe.id
        matches = self._rerank(keyframe, positions, similarity, prior_distance, query_id)
        started = timings.add("rerank", started)
        if self.config.verify and matches:
            matches = self._verify(keyframe, matches)
            timings.add("verify", started)
        timings.seconds["total"] = time.perf_counter() - total_started
        return matches

    def best_loop(self, query, pose_prior=None, exclude_recent: int = 0) -> Match | None:
        """The best match if it is a loop (distance <= threshold, and verified when verification is on)."""
        matches = self.query(query, pose_prior, exclude_recent)
        return matches[0] if matches and matches[0].is_loop else None

    def _near_prior(self, prior: np.ndarray, eligible: int) -> tuple[np.ndarray, np.ndarray]:
        """Keyframes whose prior position is within ``radius``, closest first (at most max_radius_candidates)."""
        if prior.shape != (4, 4):
            raise ConfigError(f"pose prior must be a 4 x 4 matrix, got shape {prior.shape}")
        gaps = np.linalg.norm(self.database.positions[:eligible] - prior[:3, 3], axis=1)
        inside = np.nonzero(gaps <= self.config.radius)[0]  # NaN (no prior) is never inside
        inside = inside[np.argsort(gaps[inside], kind="stable")][: self.config.max_radius_candidates]
        return inside, gaps[inside]

    def nearest_descriptors(self, descriptor: np.ndarray, eligible: int) -> tuple[np.ndarray, np.ndarray]:
        """Stage (a) without a prior: the top-k keyframe positions (insertion order) by cosine similarity among
        the first ``eligible``, and their similarities."""
        k = min(self.config.top_k, eligible)
        scores, found = self.config.index.search(self.index, _unit_rows(descriptor), k, eligible)
        keep = found[0] >= 0
        return found[0][keep], scores[0][keep]

    def _rerank(self, keyframe: PlaceRecord, positions, similarity, prior_distance, query_id) -> list[Match]:
        """DYT + Difference-CNN distance of the query against each candidate, in batches; best first."""
        if len(positions) == 0:
            return []
        ids = self.database.ids[positions]
        query_latent = torch.from_numpy(np.asarray(keyframe.latent, dtype=np.float32))[None].to(self.model.device)
        distances, yaws = [], []
        step = self.config.batch_size
        with torch.inference_mode():
            for start in range(0, len(ids), step):
                batch = torch.from_numpy(self.database.latents(ids[start:start + step])).to(self.model.device)
                yaw, rotated = self.model.align(query_latent, batch)
                distances.append(self.model.distance_aligned(rotated, batch).float().cpu().numpy())
                yaws.append(yaw.float().cpu().numpy())
        distances, yaws = np.concatenate(distances), np.concatenate(yaws)
        order = np.argsort(distances, kind="stable")
        nan = np.full(len(ids), math.nan)
        similarity = nan if similarity is None else similarity
        prior_distance = nan if prior_distance is None else prior_distance
        threshold = self.config.threshold
        return [
            Match(query_id, int(ids[k]), float(distances[k]), float(yaws[k]), bool(distances[k] <= threshold),
                  float(similarity[k]), float(prior_distance[k]))
            for k in order
        ]

    def _verify(self, keyframe: PlaceRecord, matches: list[Match]) -> list[Match]:
        """Stage (c): register the decoded DEMs of the query and of its ``verify`` best candidates, with
        DYT's yaw as prior; those re-ordered by Verification.score first, then the unverified rest (never a
        loop)."""
        head, rest = matches[: self.config.verify], matches[self.config.verify:]
        registrations = verify_candidates(self.model, keyframe.latent,
                                          self.database.latents(np.array([m.candidate_id for m in head])),
                                          [m.yaw for m in head], self.registration_config)
        weight, threshold = self.config.offset_weight, self.config.verified_threshold
        verified = []
        for match, check in zip(head, registrations, strict=True):
            score = check.score(weight)
            decided = match.is_loop if threshold is None else score <= threshold
            verified.append(replace(match, fitness=check.fitness, psr=check.psr, offset=check.offset,
                                    verification=score, is_loop=check.accepted and decided))
        verified.sort(key=lambda m: m.score)
        return verified + [replace(m, is_loop=False) for m in rest]


@dataclass(frozen=True)
class SkippedScan:
    """A scan ``detect_sequence`` left out because it could not be read or levelled: no keyframe, no query."""

    frame: int
    file: str
    error: str  # the exception's type name
    reason: str


@dataclass
class SequenceRun:
    """What ``detect_sequence`` found, per processed scan in sequence order: its frame id and best match
    (None: no query, no candidate, or skipped), the per-query stage timings and the skipped scans; the first
    ``resumed`` scans came from the database's notes."""

    frame_ids: list = field(default_factory=list)
    best: list = field(default_factory=list)
    timings: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    resumed: int = 0

    @property
    def loops(self) -> list[Match]:
        return [m for m in self.best if m is not None and m.is_loop]

    def record(self, frame: int, match: Match | None = None, seconds: dict | None = None,
               skipped: SkippedScan | None = None) -> None:
        """Append one processed scan."""
        self.frame_ids.append(int(frame))
        self.best.append(match)
        if seconds is not None:
            self.timings.append(seconds)
        if skipped is not None:
            self.skipped.append(skipped)


def _note(match: Match | None = None, seconds: dict | None = None, skipped: SkippedScan | None = None) -> dict:
    """The database note of one processed scan, from which ``_from_note`` rebuilds its ``record`` call."""
    if skipped is not None:
        return {"skipped": {k: v for k, v in asdict(skipped).items() if k != "frame"}}
    return {"match": None if match is None else asdict(match), "seconds": seconds}


def _from_note(frame: int, note: dict) -> dict:
    if "skipped" in note:
        return {"skipped": SkippedScan(frame, **note["skipped"])}
    return {"match": None if note["match"] is None else Match(**note["match"]), "seconds": note["seconds"]}


def detection_settings(detector: LoopDetector, exclusion: int, use_poses: bool, exhaustive: bool) -> dict:
    """Everything a run's matches depend on besides the scans (JSON types): a resumed run must agree."""
    digest = hashlib.sha256()
    for key, value in sorted(detector.model.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    settings = {"model": asdict(detector.model.config), "weights_sha256": digest.hexdigest(),
                "detection": detector.config.to_dict(), "canonical": detector.canonical_config.to_dict(),
                "registration": detector.registration_config.to_dict(), "exclusion_frames": int(exclusion),
                "use_poses": bool(use_poses), "exhaustive": bool(exhaustive)}
    return json.loads(json.dumps(settings))


def _differences(old, new, prefix: str = "") -> list[str]:
    """'key: old -> new' for every leaf where two JSON trees differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [line for key in sorted(set(old) | set(new), key=str)
                for line in _differences(old.get(key), new.get(key), f"{prefix}{key}.")]
    return [] if old == new else [f"{prefix.rstrip('.')}: {old} -> {new}"]


def _check_settings(database: PlaceDatabase, settings: dict, resume: bool) -> None:
    """Record the run's settings in the database, or on resuming check that they are those it was built with."""
    stored = database.meta.get(SETTINGS_KEY)
    if resume and stored is not None:
        changed = _differences(json.loads(stored), settings)
        if changed:
            raise DatabaseError(f"{database.path}: built with other settings than this run's ({'; '.join(changed)}); "
                                "resume with the model and detection options it was made with, or start a new "
                                "database")
        return
    if resume and len(database):
        raise DatabaseError(f"{database.path}: holds {len(database)} keyframes but no detect settings (not made by "
                            "'findernet detect', or by a version that could not resume); it cannot be resumed")
    database.set_meta({SETTINGS_KEY: json.dumps(settings, sort_keys=True)})


def _resumed_run(database: PlaceDatabase, frame_ids: list[int]) -> SequenceRun:
    """The processed first scans of a sequence as the database's notes hold them (what a resumed run continues)."""
    notes = database.notes()
    done = 0
    while done < len(frame_ids) and frame_ids[done] in notes:
        done += 1
    stray = sorted(set(notes) - set(frame_ids[:done]))
    if stray:
        raise DatabaseError(f"{database.path}: holds results of frames {stray[:10]} that are not among this "
                            f"sequence's first {done} scans: made from another sequence, or scans were renamed")
    run = SequenceRun(resumed=done)
    for frame in frame_ids[:done]:
        run.record(frame, **_from_note(frame, notes[frame]))
    skipped = {s.frame for s in run.skipped}
    if database.ids.tolist() != [f for f in run.frame_ids if f not in skipped]:
        raise DatabaseError(f"{database.path}: its keyframes and its per-scan results disagree; it cannot be "
                            "resumed")
    return run


def detect_sequence(detector: LoopDetector, sequence, exclusion: int = 50, use_poses: bool = False,
                    exhaustive: bool = False, progress: bool = True, keyframes=None, skip_invalid: bool = False,
                    resume: bool = False, on_scan=None) -> SequenceRun:
    """Process a sequence in order: query each scan against the stored keyframes of scans more than
    ``exclusion`` frames (positions in the sequence) older, then store it with what it found.

    ``keyframes`` (one per scan) skips the front-end, e.g. to replay the same latents with another search
    mode.  ``skip_invalid``: a scan that cannot be read or levelled is recorded as skipped (no keyframe;
    still a frame of the window, so skips do not shift which scans the others may match) instead of raising.
    ``resume``: continue the run the database holds (its settings must match), so that the result is that of
    an uninterrupted run.  ``on_scan(run)`` is called after each scan is committed, and once at the start.
    """
    from tqdm import tqdm

    database = detector.database
    poses = sequence.require_poses() if use_poses else None
    times = sequence.times
    frame_ids = [int(f) for f in sequence.frame_ids]
    _check_settings(database, detection_settings(detector, exclusion, use_poses, exhaustive), resume)
    run = _resumed_run(database, frame_ids) if resume else SequenceRun()
    position = {frame: k for k, frame in enumerate(frame_ids)}
    # sequence position of each stored keyframe, in insertion order (keyframes from elsewhere come first)
    stored = [position[i] for i in database.ids.tolist()] if resume else [-math.inf] * len(database)
    if on_scan is not None:
        on_scan(run)
    start = len(run.frame_ids)
    for k in tqdm(range(start, len(sequence)), desc="detect", unit="scan", initial=start, total=len(sequence),
                  disable=not progress):
        frame_id = frame_ids[k]
        if keyframes is None:
            path = sequence.scan_paths[k]
            try:
                keyframe = detector.make_keyframe(path, frame_id, None if poses is None else poses[k],
                                                  None if times is None else float(times[k]), str(path))
            except SKIPPABLE as exc:
                if not skip_invalid:
                    raise
                skipped = SkippedScan(frame_id, str(path), type(exc).__name__, str(exc))
                log.warning("scan %d skipped: %s", frame_id, exc)
                database.add_note(frame_id, _note(skipped=skipped))
                run.record(frame_id, skipped=skipped)
                if on_scan is not None:
                    on_scan(run)
                continue
        else:
            keyframe = keyframes[k]
        front = {name: detector.timings.seconds[name] if keyframes is None else 0.0 for name in FRONT_END}
        match = seconds = None
        eligible = bisect.bisect_left(stored, k - exclusion)
        if eligible:
            matches = detector.query(keyframe, keyframe.pose_prior if use_poses else None,
                                     exclude_recent=len(stored) - eligible, exhaustive=exhaustive)
            match = matches[0] if matches else None
            seconds = {**detector.timings.seconds, **front}
            seconds["total"] += sum(front.values())
        detector.add(keyframe, _note(match, seconds))
        stored.append(k)
        run.record(frame_id, match, seconds)
        if on_scan is not None:
            on_scan(run)
    return run


__all__ = ["DetectionConfig", "IndexConfig", "LoopDetector", "Match", "QueryTimings", "SequenceRun", "SkippedScan",
           "Verification", "detect_sequence", "detection_settings", "pick_verified", "verify_candidates"]
