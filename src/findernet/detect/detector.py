"""Two-stage loop detection against a PlaceDatabase: cheap candidates first, learned re-ranking second.

Stage (a) picks candidates: the keyframes whose pose prior lies within ``radius`` of the query's prior
(the seed's 15 m factor-graph search, 7.3), or, without a prior, the ``screen`` nearest global
descriptors in a FAISS inner-product index (descriptors are L2-normalized and yaw-invariant, so this
is cosine similarity; exact up to ``IndexConfig.flat_max`` keyframes, an inverted file above), of which the
``top_k`` most alike by the search DYT's coarse stage go on. Stage (b) re-ranks the candidates, in batches, by DYT
alignment followed by the Difference-CNN distance; a match at or below ``threshold`` is a loop.  Stage (c) verifies
the ``verify`` best of them geometrically: their DEMs, decoded from the stored latents, are registered to the query's
(the closure's DEM stage, DYT's yaw as prior); the structure agreement (fitness), less a penalty per
metre of registered offset (of two candidates that register alike, the nearer place is the better loop),
orders them, and a loop must also pass the closure's own check.  The per-query cost is therefore one
encoder pass, one FAISS search, ``screen`` coarse DYT passes, ``top_k`` network passes and ``verify`` DEM
registrations, whatever the database size.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import faiss
import numpy as np
import torch

from findernet.canonical import canonicalize
from findernet.closure import ClosureConfig, decoded_config
from findernet.config import CanonicalConfig
from findernet.database import PlaceDatabase, PlaceRecord
from findernet.dem import rasterize
from findernet.detect.config import DetectionConfig, Match, QueryTimings
from findernet.detect.index import INDEX_FILE, unit_rows, write_index
from findernet.detect.verification import register_candidates
from findernet.errors import (
    ConfigError,
    DatabaseError,
    NoGroundPlaneError,
)
from findernet.io import as_xyzi, read_scan
from findernet.lru import LruCache
from findernet.models import decode_latents

log = logging.getLogger(__name__)

# What a detector keeps of recently used keyframes (an agent has one detector per robot): their latents (cpu: 40 kB
# each, 800 in 32 MiB; between robots every query screens a few hundred of the same ones) and the decoded DEMs of
# those verified (cpu: 160 kB each, 200).
LATENT_CACHE_BYTES = 32 << 20
DECODED_CACHE_BYTES = 32 << 20


class LoopDetector:
    """Front-end (canonicalize -> DEM -> encode) plus two-stage search over a PlaceDatabase.

    The FAISS index mirrors the database (its type by ``config.index``); keyframes added through the detector go
    into both.  An inverted file is saved beside the store (``<db>.ivf``, verified by the SHA-256 the store
    records) whenever opening or adding leaves ``save_every`` keyframes (or a tenth of the saved ones) unsaved, and
    by ``save_index``; creating a detector loads it and adds only the keyframes stored since (a flat index, or a
    saved one that does not verify, is rebuilt from the store's descriptors, streamed).
    """

    def __init__(
        self,
        model,
        database: PlaceDatabase,
        config: DetectionConfig | None = None,
        canonical_config: CanonicalConfig | None = None,
        closure: ClosureConfig | None = None,
        save_every: int = 10_000,
    ):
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
        self._latents = LruCache(LATENT_CACHE_BYTES)  # candidates' latents by id
        self._dems = LruCache(DECODED_CACHE_BYTES)  # verified candidates' decoded DEMs by id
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
        expected = (
            isinstance(index, faiss.IndexIVFFlat)
            and index.ntotal == rows
            and index.nlist == self.config.index.nlist
            and index.metric_type == faiss.METRIC_INNER_PRODUCT
        )
        if not expected:
            log.warning(
                "%s: not the index recorded (%s of %d vectors); rebuilding it", path, type(index).__name__, index.ntotal
            )
            return None
        return index

    def save_index(self) -> None:
        """Save the inverted file beside the store so that the next detector loads it instead of training and
        filling a new one (a flat index is not saved: rebuilding it costs what reading it would); DatabaseError
        if it cannot be written."""
        if isinstance(self.index, faiss.IndexIVF):
            self.database.save_derived(
                INDEX_FILE, partial(write_index, self.index), self.index.ntotal, self._index_settings()
            )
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
    def make_keyframe(
        self, points, keyframe_id: int, pose_prior=None, timestamp=None, source: str = "", gravity=None
    ) -> PlaceRecord:
        """Canonicalize (by an IMU's up direction in the sensor frame, if given), rasterize and encode one scan
        (an N x 3/4 array or a point-cloud file)."""
        timings = self.timings = QueryTimings()
        started = time.perf_counter()
        if isinstance(points, (str, Path)):
            source = source or str(points)
            points = read_scan(points)
        else:
            points = as_xyzi(points, source or "array")
        try:
            canonical = canonicalize(points, self.canonical_config, gravity)
        except NoGroundPlaneError as exc:  # the same type (AmbiguousGroundError stays one), the scan named
            raise type(exc)(f"{source or 'scan'}: {exc}") from exc
        started = timings.add("canonicalise", started)
        dem = rasterize(canonical, self.model.config.dem)
        started = timings.add("dem", started)
        with torch.inference_mode():
            heights = torch.from_numpy(dem.heights)[None, None].to(self.model.device)
            latent = self.model.encode(heights)
            descriptor = self.model.global_descriptor(latent)
        keyframe = PlaceRecord(
            id=int(keyframe_id),
            latent=latent[0].cpu().numpy(),
            descriptor=descriptor[0].cpu().numpy(),
            roll_deg=canonical.roll_deg,
            pitch_deg=canonical.pitch_deg,
            plane=np.asarray(canonical.plane),
            sensor_height=canonical.sensor_height,
            timestamp=timestamp,
            pose_prior=None if pose_prior is None else np.asarray(pose_prior, dtype=np.float64),
            source=source,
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
        rows = unit_rows(descriptors)
        self.index = self.config.index.grown(self.index, rows)
        self.index.add(rows)

    def add_scan(
        self, points, pose_prior=None, timestamp=None, keyframe_id: int | None = None, source: str = ""
    ) -> PlaceRecord:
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
        similarity = prior_distance = coarse = latents = None
        if exhaustive:
            positions = np.arange(eligible)
        elif prior is not None:
            positions, prior_distance = self._near_prior(np.asarray(prior, dtype=np.float64), eligible)
        else:
            positions, similarity = self.nearest_descriptors(keyframe.descriptor, eligible)
        started = timings.add("candidates", started)
        if similarity is not None and len(positions) > self.config.top_k:
            positions, similarity, coarse, latents = self._screened(keyframe, positions, similarity)
            started = timings.add("screen", started)
        if latents is None and len(positions):
            latents = self._candidate_latents(self.database.ids[positions])
        query_id = None if keyframe.id < 0 else keyframe.id
        matches = self._rerank(keyframe, positions, latents, similarity, prior_distance, query_id, coarse)
        started = timings.add("rerank", started)
        if self.config.verify and matches:
            by_id = dict(zip(self.database.ids[positions].tolist(), latents, strict=True))
            matches = self._verify(keyframe, matches, by_id)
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
        """Stage (a) without a prior: the ``config.depth`` keyframe positions (insertion order) nearest by cosine
        similarity among the first ``eligible``, and their similarities."""
        k = min(self.config.depth, eligible)
        scores, found = self.config.index.search(self.index, unit_rows(descriptor), k, eligible)
        keep = found[0] >= 0
        return found[0][keep], scores[0][keep]

    def _screened(self, keyframe: PlaceRecord, positions, similarity):
        """The ``top_k`` of the descriptor's candidates the search DYT's coarse stage finds most alike the query:
        their positions, similarities, coarse peaks (on the "search" grid, for the search not to compute them again;
        else None) and latents."""
        latents = self._candidate_latents(self.database.ids[positions])
        with torch.inference_mode():
            keep, coarse = self.model.screen(
                _latent_tensor(keyframe, self.model.device),
                torch.from_numpy(latents).to(self.model.device),
                self.config.top_k,
                self.config.screen_grid,
            )
        keep = keep.cpu().numpy()
        return positions[keep], similarity[keep], coarse, latents[keep]

    def _rerank(
        self, keyframe: PlaceRecord, positions, latents, similarity, prior_distance, query_id, coarse=None
    ) -> list[Match]:
        """The re-ranking distance (``config.rerank``: DYT + Difference-CNN distance less half the DYT's peak, that
        distance alone, or minus the peak) of the query against each candidate (``latents``: theirs), in batches; best
        first. ``coarse``: the screen's peaks of these candidates,
        if it has them."""
        if len(positions) == 0:
            return []
        ids = self.database.ids[positions]
        query_latent = _latent_tensor(keyframe, self.model.device)
        distances, yaws = [], []
        # the search DYT batches its candidates itself, the query's turns computed once for all of them
        step = len(ids) if self.config.rerank == "dyt" else self.config.batch_size
        with torch.inference_mode():
            for start in range(0, len(ids), step):
                batch = torch.from_numpy(latents[start : start + step]).to(self.model.device)
                peaks = None if coarse is None else coarse[:, start : start + step]
                yaw, distance = self.model.rank_pairs(query_latent, batch, self.config.rerank, peaks)
                distances.append(distance.float().cpu().numpy())
                yaws.append(yaw.float().cpu().numpy())
        distances, yaws = np.concatenate(distances), np.concatenate(yaws)
        order = np.argsort(distances, kind="stable")
        nan = np.full(len(ids), math.nan)
        similarity = nan if similarity is None else similarity
        prior_distance = nan if prior_distance is None else prior_distance
        threshold = self.config.threshold
        return [
            Match(
                query_id,
                int(ids[k]),
                float(distances[k]),
                float(yaws[k]),
                bool(distances[k] <= threshold),
                float(similarity[k]),
                float(prior_distance[k]),
            )
            for k in order
        ]

    def _candidate_latents(self, ids: np.ndarray) -> np.ndarray:
        """The latents of these keyframes (B x C x h x w), those read recently from memory: between robots every
        query screens a few hundred of the same keyframes."""
        return np.stack(self._latents.get_many(ids.tolist(), lambda missing: self.database.latents(np.array(missing))))

    def _verify(self, keyframe: PlaceRecord, matches: list[Match], latents: dict) -> list[Match]:
        """Stage (c): register the decoded DEMs of the query and of its ``verify`` best candidates (``latents``: by
        keyframe id; the DEMs of candidates verified recently are kept), with DYT's yaw as prior; those re-ordered by
        Verification.score first, then the unverified rest (never a loop)."""
        head, rest = matches[: self.config.verify], matches[self.config.verify :]
        query_dem = decode_latents(self.model, np.asarray(keyframe.latent, dtype=np.float32)[None])[0]
        dems = self._dems.get_many(
            [m.candidate_id for m in head],
            lambda missing: decode_latents(self.model, np.stack([latents[i] for i in missing])),
        )
        registrations = register_candidates(
            query_dem, dems, [m.yaw for m in head], self.model.config.dem.resolution, self.registration_config
        )
        weight, threshold = self.config.offset_weight, self.config.verified_threshold
        verified = []
        for match, check in zip(head, registrations, strict=True):
            score = check.score(weight)
            decided = match.is_loop if threshold is None else score <= threshold
            verified.append(
                replace(
                    match,
                    fitness=check.fitness,
                    psr=check.psr,
                    offset=check.offset,
                    verification=score,
                    is_loop=check.accepted and decided,
                )
            )
        verified.sort(key=lambda m: m.score)
        return verified + [replace(m, is_loop=False) for m in rest]


def _latent_tensor(keyframe: PlaceRecord, device) -> torch.Tensor:
    """A keyframe's latent as a 1 x C x n x n float32 tensor on ``device``."""
    return torch.from_numpy(np.asarray(keyframe.latent, dtype=np.float32))[None].to(device)
