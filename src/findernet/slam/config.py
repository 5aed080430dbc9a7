"""The pose graph's configuration and records: SlamConfig, its nodes (GraphKeyframe), closures and loop records,
and the two interfaces loop detection and closure are injected through (LoopProposer, PairCloser)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from findernet.config import Config
from findernet.errors import ConfigError

KERNELS = ("cauchy", "dcs", "none")
CHI2_6DOF_999 = 22.458  # 99.9% quantile of chi-square with 6 degrees of freedom
DRIFT_BOUND_SIGMAS = 3.0  # the drift-grown search region is a 3-sigma bound of the unmodelled drift


@dataclass(frozen=True)
class SlamConfig(Config):
    """Keyframing, loop search, noise models and robust verification of the pose graph."""

    keyframe_distance: float = 2.0  # m travelled since the last keyframe
    keyframe_yaw_deg: float = 20.0  # or this much rotation
    loop_radius: float = 15.0  # m around the current estimate (seed 7.3), right after a loop
    # The region grows with the drift since the last accepted loop, d m travelled: loop_radius + growth * d, at
    # most loop_radius_max. 0.1 covers a 5 % drift: on KITTI 07's path (694 m) the revisit is found at 83 m.
    loop_radius_growth: float = 0.1  # m of radius per m travelled since the last accepted loop
    loop_radius_max: float = 100.0  # m: beyond this the estimate says little; the descriptor search decides
    # The chi-square gate adds the same unmodelled drift to the innovation covariance, each axis, as a
    # DRIFT_BOUND_SIGMAS bound: (loop_radius_growth * d) m and (loop_rotation_growth_deg * d) deg, so a correct
    # loop far from the drifted estimate passes and one beyond the bound does not; 0.1 deg/m bounds the
    # 0.06 deg/m heading bias of a 5 % drift (the graph's own odometry noise holds a random walk, no bias).
    loop_rotation_growth_deg: float = 0.1
    # In a grown region the nearest candidates by estimate need not hold the place: the best this many by
    # global descriptor (FinderNet's yaw-invariant one) are added, from the region or, when it holds no
    # keyframe, from every old keyframe (the fallback). 0: none.
    descriptor_candidates: int = 10
    loop_exclusion_m: float = 40.0  # keyframes less than this much path behind are "recent"
    max_candidates: int = 10  # the nearest this many (by current estimate) are scored by the network
    distance_threshold: float | None = None  # place distance at or below which a candidate is closed;
    # None: the proposer's own calibrated threshold
    max_closures: int = 3  # closure attempts per keyframe, best place distance first
    min_fitness: float = 0.3  # closure verification: minimum fitness the closer reports
    odometry_sigma_m: float = 0.1  # m per sqrt(m) travelled between keyframes (random walk)
    odometry_sigma_deg: float = 0.2  # deg per sqrt(m)
    odometry_sigma_floor_m: float = 0.01
    odometry_sigma_floor_deg: float = 0.05
    loop_sigma_m: float = 0.2  # m, each axis
    loop_sigma_deg: float = 2.0  # deg, each axis
    kernel: str = "cauchy"  # robust kernel of loop factors: cauchy | dcs | none
    kernel_scale: float = 1.0  # in whitened (sigma) units
    gate_chi2: float = CHI2_6DOF_999  # Mahalanobis gate of a loop's innovation vs graph + loop covariance
    inlier_chi2: float = CHI2_6DOF_999  # after optimization, loop residuals above (in loop sigmas) are removed
    loop_iterations: int = 3  # extra iSAM2 relinearisation passes after adding loops
    keep_points: bool = False  # keyframes keep their scan after the proposer described it (memory!)

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise ConfigError(f"SlamConfig: kernel must be one of {KERNELS}, got {self.kernel!r}")
        positive = (
            "keyframe_distance",
            "loop_radius",
            "loop_radius_max",
            "loop_sigma_m",
            "loop_sigma_deg",
            "kernel_scale",
            "gate_chi2",
            "inlier_chi2",
            "odometry_sigma_floor_m",
            "odometry_sigma_floor_deg",
        )
        bad = [name for name in positive if not getattr(self, name) > 0]
        if bad:
            raise ConfigError(f"SlamConfig: {bad} must be positive")
        if self.max_closures < 1 or self.max_candidates < 1 or self.loop_iterations < 0:
            raise ConfigError("SlamConfig: max_closures >= 1, max_candidates >= 1 and loop_iterations >= 0 required")
        negative = [
            name
            for name in ("loop_radius_growth", "loop_rotation_growth_deg", "descriptor_candidates")
            if not getattr(self, name) >= 0
        ]
        if negative or self.loop_radius_max < self.loop_radius:
            raise ConfigError(
                f"SlamConfig: {negative or 'loop_radius_max'} must be >= 0 (loop_radius_max >= "
                f"loop_radius), got {self.loop_radius_growth}, {self.loop_rotation_growth_deg}, "
                f"{self.descriptor_candidates}, {self.loop_radius_max}"
            )


@dataclass
class GraphKeyframe:
    """One node of the pose graph: a scan kept for loop detection and closure (not the place database's record)."""

    id: int
    frame: int  # index of the scan in the input stream
    timestamp: float
    points: np.ndarray  # N x 4, sensor frame (emptied once described unless SlamConfig.keep_points)
    odometry_pose: np.ndarray  # 4 x 4 in the odometry frame
    path_length: float  # m travelled (odometry) from the first scan
    gravity: np.ndarray | None = None  # the IMU's up direction in the sensor frame, when the source has one


@dataclass
class Closure:
    """What a loop closer returns: T_ab (frame-b points into frame a), its quality in [0, 1], and
    whether the closer's own verification passed."""

    transform: np.ndarray
    fitness: float
    stage: str = ""
    accepted: bool = True


@dataclass
class LoopRecord:
    """A loop measurement offered to the graph and what the verification made of it."""

    a: int  # keyframe id of the older place
    b: int  # keyframe id of the query
    transform: np.ndarray  # T_ab
    fitness: float
    place_distance: float
    status: str  # accepted | rejected_closure | rejected_gate | rejected_residual | rejected_solver
    gate_chi2: float = float("nan")
    factor_index: int = -1
    search_radius: float = float("nan")  # m, the candidate region of the query (NaN: added directly)
    source: str = ""  # how a was found: radius | descriptor | fallback ("" when added directly)
    robust: bool = True  # its factor has the robust kernel (False: gated far from the estimate, see add_loop)


@dataclass
class CandidateSearch:
    """Loop candidates of a query: each keyframe with how it was found (``LoopRecord.source``)."""

    radius: float
    keyframes: list[GraphKeyframe]
    sources: list[str]


class LoopProposer(Protocol):
    """Learned place recognition: describes keyframes and scores query-candidate pairs."""

    threshold: float  # default decision threshold: a distance below it proposes a loop

    def add(self, keyframe: GraphKeyframe) -> None:
        """Describe a new keyframe (it becomes a candidate for later queries)."""

    def distances(self, query: GraphKeyframe, candidates: list[GraphKeyframe]) -> np.ndarray:
        """Place distance of the query to each candidate (small = same place)."""

    def similarities(self, query: GraphKeyframe, candidates: list[GraphKeyframe]) -> np.ndarray:
        """Cheap global-descriptor similarity of the query to each candidate (large = same place; -inf: none)."""


class PairCloser(Protocol):
    """Relative pose between two keyframes of the same place, or None when closure fails."""

    def __call__(self, a: GraphKeyframe, b: GraphKeyframe, guess: np.ndarray) -> Closure | None: ...
