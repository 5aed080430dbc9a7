"""What a LoopDetector is set up with and what one query gives back: its configuration, matches and timings."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from findernet.config import Config
from findernet.detect.index import IndexConfig
from findernet.errors import (
    ConfigError,
)
from findernet.models.dyt import SCREEN_GRIDS
from findernet.models.finder import RANKINGS

FRONT_END = ("canonicalise", "dem", "encode")
STAGES = (*FRONT_END, "candidates", "screen", "rerank", "verify", "total")


@dataclass(frozen=True)
class DetectionConfig(Config):
    """Candidate search and re-ranking settings of ``LoopDetector``."""

    radius: float = 15.0  # m, pose-prior search radius (seed 7.3)
    top_k: int = 10  # FAISS candidates re-ranked when there is no pose prior
    # without a prior, the FAISS search goes this deep and the search DYT's coarse stage (FinderNet.screen: yaw and
    # offset invariant, ~0.5 ms a candidate) keeps the best top_k of those (0, or <= top_k: no screening); on nine
    # simulated development drives 30 lifts the top 10's recall from 0.926 to 0.977
    screen: int = 30
    # the screen's grid (models.dyt.SCREEN_GRIDS): "search", the search's own coarse stage, its peaks reused by the
    # search of those kept; "fast", 3.5x cheaper, the search then computes its own (between robots: 300 screened)
    screen_grid: str = "search"
    max_radius_candidates: int = 32  # the closest this many keyframes inside the radius are re-ranked
    # re-ranking distance (``rerank``, "combined") at or below which a match is a loop: the shipped cpu weights'
    # network-alone P1 precision 0.99 on their recipe's validation and calibration sets (simulated, never trained
    # on), as their model card says; for rerank "distance" pass that distance's own threshold
    threshold: float = -4.875
    batch_size: int = 16  # candidate pairs per network pass (re-ranking by distance; the DYT batches its own)
    # best re-ranked candidates verified by DEM registration (0: the network's order only); 10 since verification
    # became 1.6x cheaper: on nine simulated development drives P1 AP 0.882 -> 0.901 against 3, for 1.19x the query
    # time of 3 before (benchmarks/versions.py, 4,500 keyframes)
    verify: int = 10
    # verification score per metre of registered offset: 20 m weighs as much as all the structure agreement
    offset_weight: float = 0.05
    # with verification, a loop is a match the closure's check accepts and whose Verification.score is at or
    # below this, whatever its re-ranking distance; None: that distance's threshold decides as well
    verified_threshold: float | None = None
    # what re-ranks the candidates: "combined", the learned distance less half the search DYT's correlation peak
    # (models.finder.PEAK_WEIGHT; on nine simulated development drives the network alone's P1 AP 0.809 -> 0.881
    # against the learned distance alone, no extra cost); "distance", the learned distance; "dyt", the search DYT's
    # peak (no distance head: between drones, where the head is no loop test, verification decides; needs verify and
    # verified_threshold)
    rerank: str = "combined"
    index: IndexConfig = IndexConfig()  # FAISS index policy (flat, then inverted file)

    def __post_init__(self):
        if self.radius <= 0 or self.top_k < 1 or self.max_radius_candidates < 1 or self.batch_size < 1:
            raise ConfigError(
                "DetectionConfig: radius > 0, top_k >= 1, max_radius_candidates >= 1 and batch_size >= 1 required"
            )
        if self.screen < 0:
            raise ConfigError(f"DetectionConfig: screen must be >= 0 (0: no screening), got {self.screen}")
        if self.screen_grid not in SCREEN_GRIDS:
            raise ConfigError(f"DetectionConfig: screen_grid is one of {tuple(SCREEN_GRIDS)}, got {self.screen_grid!r}")
        if self.verify < 0 or self.offset_weight < 0:
            raise ConfigError(
                f"DetectionConfig: verify and offset_weight must be >= 0, got {self.verify} and {self.offset_weight}"
            )
        if self.verified_threshold is not None and not math.isfinite(self.verified_threshold):
            raise ConfigError(
                f"DetectionConfig: verified_threshold must be finite or None, got {self.verified_threshold}"
            )
        if self.rerank not in RANKINGS:
            raise ConfigError(f"DetectionConfig: rerank is one of {RANKINGS}, got {self.rerank!r}")
        if self.rerank == "dyt" and (not self.verify or self.verified_threshold is None):
            raise ConfigError("DetectionConfig: rerank 'dyt' needs verify > 0 and a verified_threshold (no distance)")

    @property
    def depth(self) -> int:
        """How many nearest descriptors the FAISS search returns without a prior: top_k, or screen when deeper."""
        return max(self.top_k, self.screen)


@dataclass(frozen=True)
class Match:
    """A re-ranked candidate: ``yaw`` (radians) is the yaw of relative_pose(pose_query, pose_candidate),
    i.e. of the transform mapping the candidate's canonical frame into the query's."""

    query_id: int | None
    candidate_id: int
    distance: float  # the re-ranking distance (DetectionConfig.rerank): learned, less the DYT's peak, or minus it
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


@dataclass
class QueryTimings:
    """Seconds spent per stage by the last query (or add_scan) of a LoopDetector."""

    seconds: dict = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))

    def add(self, stage: str, started: float) -> float:
        now = time.perf_counter()
        self.seconds[stage] += now - started
        return now
