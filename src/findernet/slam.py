"""LiDAR SLAM with FinderNet loop closures (seed 7.3, the LIO-SAM integration) on a GTSAM iSAM2 graph.

``SlamPipeline.step(points, timestamp)`` runs one scan through: odometry -> keyframe decision ->
loop candidates near the current estimate -> learned place distance -> closure -> verification ->
robust loop factor -> iSAM2. Loop detection and closure are injected (``LoopProposer`` and
``PairCloser``) so the back-end can be tested with ground-truth loops and planted false ones, and the
FinderNet ones plugged in by ``FinderNetLoops``. The odometry is KISS-ICP, the user's own trajectory
(``--odometry FILE``, KITTI or TUM) or drifted ground truth (``make_odometry``); the per-frame API over
this pipeline is ``findernet.loop_closer.LoopCloser``.

Frames: every pose is a sensor pose in the odometry / map frame; a loop measurement ``T_ab`` maps
points of keyframe b into keyframe a (``geometry.relative_pose`` convention), the
``BetweenFactorPose3(a, b, T_ab)`` measurement.

Odometry health: every step is checked against ``OdometryHealthConfig`` (speed, turn rate, KISS-ICP's
registration residual) and suspect steps are grouped into segments for the report. A GTSAM failure
(RuntimeError from iSAM2) never escapes: the loop that caused it is dropped and the graph rebuilt from
its factors, or, when even that fails, a ``SlamError`` stops the run (``slam`` writes the outputs so far).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from findernet.config import Config
from findernet.errors import ConfigError, FinderNetError, InvalidScanError, ScanReadError, SlamError
from findernet.geometry import pose_error, relative_pose, rpy_matrix, se3, se3_inverse
from findernet.odometry import KissOdometryConfig, OdometryHealthConfig, check_pose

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
    inlier_chi2: float = CHI2_6DOF_999  # after optimisation, loop residuals above (in loop sigmas) are removed
    loop_iterations: int = 3  # extra iSAM2 relinearisation passes after adding loops
    keep_points: bool = False  # keyframes keep their scan after the proposer described it (memory!)

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise ConfigError(f"SlamConfig: kernel must be one of {KERNELS}, got {self.kernel!r}")
        positive = ("keyframe_distance", "loop_radius", "loop_radius_max", "loop_sigma_m", "loop_sigma_deg",
                    "kernel_scale", "gate_chi2", "inlier_chi2", "odometry_sigma_floor_m", "odometry_sigma_floor_deg")
        bad = [name for name in positive if not getattr(self, name) > 0]
        if bad:
            raise ConfigError(f"SlamConfig: {bad} must be positive")
        if self.max_closures < 1 or self.max_candidates < 1 or self.loop_iterations < 0:
            raise ConfigError("SlamConfig: max_closures >= 1, max_candidates >= 1 and loop_iterations >= 0 required")
        negative = [name for name in ("loop_radius_growth", "loop_rotation_growth_deg", "descriptor_candidates")
                    if not getattr(self, name) >= 0]
        if negative or self.loop_radius_max < self.loop_radius:
            raise ConfigError(f"SlamConfig: {negative or 'loop_radius_max'} must be >= 0 (loop_radius_max >= "
                              f"loop_radius), got {self.loop_radius_growth}, {self.loop_rotation_growth_deg}, "
                              f"{self.descriptor_candidates}, {self.loop_radius_max}")


@dataclass
class Keyframe:
    """One node of the pose graph: a scan kept for loop detection and closure."""

    id: int
    frame: int  # index of the scan in the input stream
    timestamp: float
    points: np.ndarray  # N x 4, sensor frame (emptied once described unless SlamConfig.keep_points)
    odometry_pose: np.ndarray  # 4 x 4 in the odometry frame
    path_length: float  # m travelled (odometry) from the first scan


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
    keyframes: list[Keyframe]
    sources: list[str]


class OdometryHealth:
    """Checks each odometry step against an ``OdometryHealthConfig`` and groups suspect steps into segments."""

    def __init__(self, config: OdometryHealthConfig = OdometryHealthConfig()):
        self.config = config
        self.suspect: list[dict] = []  # one per suspect step: frame, reasons and the measured values

    def check(self, frame: int, previous: np.ndarray, pose: np.ndarray, dt: float, residual_m: float | None) -> None:
        """Record the step from ``previous`` to ``pose`` (frame ``frame``, ``dt`` seconds) if it is suspect."""
        c = self.config
        step_m, turn_deg = pose_error(pose, previous)
        speed, turn_rate = (step_m / dt, turn_deg / dt) if dt > 0 else (None, None)
        reasons = [name for name, value, bound in (("speed", speed, c.max_speed_mps),
                                                   ("turn_rate", turn_rate, c.max_turn_rate_dps),
                                                   ("residual", residual_m, c.max_residual_m))
                   if value is not None and value > bound]
        if reasons:
            self.suspect.append({"frame": frame, "reasons": reasons, "step_m": step_m, "speed_mps": speed,
                                 "turn_rate_dps": turn_rate, "residual_m": residual_m})

    def segments(self) -> list[dict]:
        """Suspect steps at most ``merge_gap`` frames apart, as segments; residual-only segments need
        ``min_residual_steps`` steps (one large residual can be a view change)."""
        groups: list[list[dict]] = []
        for step in self.suspect:
            if groups and step["frame"] - groups[-1][-1]["frame"] <= self.config.merge_gap:
                groups[-1].append(step)
            else:
                groups.append([step])
        segments = []
        for steps in groups:
            reasons = sorted({r for s in steps for r in s["reasons"]})
            if reasons == ["residual"] and len(steps) < self.config.min_residual_steps:
                continue
            segments.append({"first_frame": steps[0]["frame"], "last_frame": steps[-1]["frame"], "reasons": reasons,
                             "n_steps": len(steps),
                             **{f"max_{key}": max((s[key] for s in steps if s[key] is not None), default=None)
                                for key in ("step_m", "speed_mps", "turn_rate_dps", "residual_m")}})
        return segments

    def report(self) -> dict:
        """The report.json ``odometry_health`` entry."""
        segments = self.segments()
        return {"status": "degraded" if segments else "ok", "n_suspect_steps": sum(s["n_steps"] for s in segments),
                "suspect_segments": segments, "bounds": self.config.to_dict(),
                "convention": "a step (frame k-1 -> k) is suspect beyond a bound; frames are scan indices"}


class LoopProposer(Protocol):
    """Learned place recognition: describes keyframes and scores query-candidate pairs."""

    threshold: float  # default decision threshold: a distance below it proposes a loop

    def add(self, keyframe: Keyframe) -> None:
        """Describe a new keyframe (it becomes a candidate for later queries)."""

    def distances(self, query: Keyframe, candidates: list[Keyframe]) -> np.ndarray:
        """Place distance of the query to each candidate (small = same place)."""

    def similarities(self, query: Keyframe, candidates: list[Keyframe]) -> np.ndarray:
        """Cheap global-descriptor similarity of the query to each candidate (large = same place; -inf: none)."""


class PairCloser(Protocol):
    """Relative pose between two keyframes of the same place, or None when closure fails."""

    def __call__(self, a: Keyframe, b: Keyframe, guess: np.ndarray) -> Closure | None: ...


class SlamPipeline:
    """KISS-ICP-style top-level object: feed scans to ``step``; read ``trajectory()`` and ``loops``."""

    def __init__(self, odometry, proposer: LoopProposer | None = None, closer: PairCloser | None = None,
                 config: SlamConfig = SlamConfig(), health: OdometryHealthConfig = OdometryHealthConfig()):
        import gtsam

        if (proposer is None) != (closer is None):
            raise ConfigError("SlamPipeline: give both a loop proposer and a closer, or neither")
        self.odometry = odometry
        self.proposer = proposer
        self.closer = closer
        self.config = config
        self.threshold = config.distance_threshold if config.distance_threshold is not None else (
            proposer.threshold if proposer is not None else float("inf"))
        self.keyframes: list[Keyframe] = []
        self.loops: list[LoopRecord] = []
        self.backend_ms: list[float] = []  # graph work (gating, iSAM2 updates) per keyframe
        self.loop_ms: list[float] = []  # place distances and closures per keyframe
        self.odometry_poses: list[np.ndarray] = []  # one per scan
        self.health = OdometryHealth(health)
        self._last_timestamp = float("nan")
        self._frame_keyframe: list[int] = []  # keyframe each scan hangs from
        self._path_length = 0.0
        self._last_loop_path = 0.0  # path length of the last query keyframe with an accepted loop
        self._gtsam = gtsam
        self._params = gtsam.ISAM2Params()
        self._params.setRelinearizeThreshold(0.01)
        self._params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(self._params)
        self._estimate = np.zeros((0, 4, 4))  # optimised keyframe poses

    # ------------------------------------------------------------------ the algorithm, one scan
    def step(self, points: np.ndarray | None, timestamp: float) -> np.ndarray:
        """Process one scan; returns its current best pose estimate in the map frame. ``points`` None: a scan
        that could not be read, posed by the odometry's prediction alone and never a keyframe."""
        # 1. Odometry: the scan's pose in the odometry frame, its step checked for divergence.
        frame = len(self.odometry_poses)
        if points is None and not self.keyframes:
            raise SlamError(f"scan {frame} (t={timestamp}) cannot be read, and the map starts at a readable scan")
        pose = check_pose(self.odometry.step(points, timestamp), f"odometry at frame {frame} (t={timestamp})")
        path_before = self._path_length
        if self.odometry_poses:
            self.health.check(frame, self.odometry_poses[-1], pose, float(timestamp) - self._last_timestamp,
                              getattr(self.odometry, "residual_m", None))
            self._path_length += float(np.linalg.norm(pose[:3, 3] - self.odometry_poses[-1][:3, 3]))
        self.odometry_poses.append(pose)
        self._last_timestamp = float(timestamp)

        # 2. Keyframe decision: enough motion since the last keyframe (or the very first scan).
        if points is None or not self._is_keyframe(pose):
            self._frame_keyframe.append(self.keyframes[-1].id)
            return self._map_pose(len(self.odometry_poses) - 1)
        keyframe = Keyframe(len(self.keyframes), len(self.odometry_poses) - 1, float(timestamp),
                            np.asarray(points), pose, self._path_length)
        started = time.perf_counter()
        try:
            self._add_keyframe(keyframe)
        except SlamError:  # the scan is dropped, so the state stays that of the scans before
            self.odometry_poses.pop()
            self._path_length = path_before
            raise
        backend = time.perf_counter() - started
        self._frame_keyframe.append(keyframe.id)

        loop_work = 0.0
        if self.proposer is not None:
            started = time.perf_counter()
            self.proposer.add(keyframe)
            if not self.config.keep_points:
                keyframe.points = keyframe.points[:0]
            # 3. Loop candidates: old keyframes within the (drift-grown) radius of the current estimate, plus the
            # best by global descriptor when the region is grown, recent ones excluded.
            search = self.candidates(keyframe)
            candidates = search.keyframes
            # 4. Learned place distance at or below the threshold, best first (inf: not describable).
            proposals = []
            if candidates:
                distances = np.asarray(self.proposer.distances(keyframe, candidates), dtype=np.float64)
                order = np.argsort(distances, kind="stable")
                proposals = [(candidates[i], float(distances[i]), search.sources[i]) for i in order
                             if np.isfinite(distances[i]) and distances[i] <= self.threshold]
            # 5. Closure: relative pose from the two scans, seeded with the current estimate.
            closures = []
            for candidate, place_distance, source in proposals[: self.config.max_closures]:
                guess = relative_pose(self._estimate[candidate.id], self._estimate[keyframe.id])
                closure = self.closer(candidate, keyframe, guess)
                if closure is not None:
                    closures.append((candidate, place_distance, source, closure))
            loop_work = time.perf_counter() - started
            # 6. Verified, robust loop BetweenFactorPose3 factors, then 7. iSAM2 update.
            started = time.perf_counter()
            records = []
            for candidate, place_distance, source, closure in closures:
                record = self.add_loop(candidate.id, keyframe.id, closure.transform, closure.fitness, place_distance,
                                       verified=closure.accepted, optimise=False)
                record.search_radius, record.source = search.radius, source
                records.append(record)
            if any(r.status == "accepted" for r in records):
                self._optimise_loops(records)
                if any(r.status == "accepted" for r in records):  # the optimum kept one: the drift is reset
                    self._last_loop_path = keyframe.path_length
            backend += time.perf_counter() - started
        self.backend_ms.append(backend * 1e3)
        self.loop_ms.append(loop_work * 1e3)
        return self._map_pose(len(self.odometry_poses) - 1)

    # ------------------------------------------------------------------ stages
    def _is_keyframe(self, pose: np.ndarray) -> bool:
        if not self.keyframes:
            return True
        motion = relative_pose(self.keyframes[-1].odometry_pose, pose)
        yaw = np.degrees(abs(np.arctan2(motion[1, 0], motion[0, 0])))
        return bool(np.linalg.norm(motion[:3, 3]) >= self.config.keyframe_distance
                    or yaw >= self.config.keyframe_yaw_deg)

    def _add_keyframe(self, keyframe: Keyframe) -> None:
        """A new node: a prior on the first, an odometry BetweenFactorPose3 from the previous one after."""
        gtsam = self._gtsam
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        previous = self.keyframes[-1] if self.keyframes else None
        self._add_odometry_factor(graph, previous, keyframe)
        initial = keyframe.odometry_pose if previous is None else (
            self._estimate[previous.id] @ relative_pose(previous.odometry_pose, keyframe.odometry_pose))
        values.insert(gtsam.symbol("x", keyframe.id), gtsam.Pose3(initial))
        self.keyframes.append(keyframe)
        try:
            self._isam.update(graph, values)
            self._refresh_estimate()
        except RuntimeError:  # GTSAM's exceptions, e.g. IndeterminateLinearSystem: solve afresh
            try:
                self._rebuild(np.concatenate([self._estimate[: keyframe.id], initial[None]]))
            except SlamError:
                self.keyframes.pop()
                raise

    def _add_odometry_factor(self, graph, previous: Keyframe | None, keyframe: Keyframe) -> None:
        """The first keyframe's prior, or the odometry BetweenFactorPose3 from the previous keyframe."""
        gtsam = self._gtsam
        key = gtsam.symbol("x", keyframe.id)
        if previous is None:
            prior = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
            graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(keyframe.odometry_pose), prior))
            return
        increment = relative_pose(previous.odometry_pose, keyframe.odometry_pose)
        graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", previous.id), key, gtsam.Pose3(increment),
                                           self._odometry_noise(keyframe.path_length - previous.path_length)))

    def _loop_factor(self, record: LoopRecord):
        gtsam = self._gtsam
        noise = self._loop_noise() if record.robust else gtsam.noiseModel.Diagonal.Sigmas(self._loop_sigmas())
        return gtsam.BetweenFactorPose3(gtsam.symbol("x", record.a), gtsam.symbol("x", record.b),
                                        gtsam.Pose3(record.transform), noise)

    def _rebuild(self, initial: np.ndarray) -> None:
        """A fresh iSAM2 holding every keyframe's factor and the accepted loops, started at ``initial``
        (one pose per keyframe): recovers from an update GTSAM could not solve; SlamError if this fails too."""
        gtsam = self._gtsam
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for previous, keyframe in zip([None, *self.keyframes[:-1]], self.keyframes, strict=True):
            self._add_odometry_factor(graph, previous, keyframe)
            values.insert(gtsam.symbol("x", keyframe.id), gtsam.Pose3(initial[keyframe.id]))
        loops = self.accepted_loops()
        for record in loops:
            graph.add(self._loop_factor(record))
        try:
            self._isam = gtsam.ISAM2(self._params)
            indices = self._isam.update(graph, values).getNewFactorsIndices()
            for _ in range(self.config.loop_iterations):
                self._isam.update()
            self._refresh_estimate()
        except RuntimeError as exc:
            raise SlamError(f"the pose graph cannot be solved at keyframe {self.keyframes[-1].id} "
                            f"(frame {self.keyframes[-1].frame}): {exc}") from exc
        for record, index in zip(loops, list(indices)[len(self.keyframes):], strict=True):
            record.factor_index = int(index)

    def _odometry_noise(self, length: float):
        """Diagonal noise of an odometry increment: a random walk, variance proportional to length."""
        c = self.config
        root = np.sqrt(max(length, 0.0))
        rotation = np.radians(max(c.odometry_sigma_deg * root, c.odometry_sigma_floor_deg))
        translation = max(c.odometry_sigma_m * root, c.odometry_sigma_floor_m)
        return self._gtsam.noiseModel.Diagonal.Sigmas(np.array([rotation] * 3 + [translation] * 3))

    def drift_since_loop(self, keyframe: Keyframe) -> float:
        """Metres the odometry travelled to ``keyframe`` since the last accepted loop (from the start before one)."""
        return max(keyframe.path_length - self._last_loop_path, 0.0)

    def search_radius(self, query: Keyframe) -> float:
        """The candidate region's radius: loop_radius grown by loop_radius_growth per metre of drift_since_loop."""
        c = self.config
        return min(c.loop_radius + c.loop_radius_growth * self.drift_since_loop(query), c.loop_radius_max)

    def candidates(self, query: Keyframe) -> CandidateSearch:
        """Loop candidates of the query, recent keyframes excluded: the max_candidates nearest within
        ``search_radius`` of its current estimate, nearest first ("radius"); when the region is grown, then
        the descriptor_candidates best by global descriptor in it ("descriptor"), or among every old keyframe
        when the region holds none ("fallback")."""
        c = self.config
        radius = self.search_radius(query)
        old = [k for k in self.keyframes[: query.id] if query.path_length - k.path_length >= c.loop_exclusion_m]
        if not old:
            return CandidateSearch(radius, [], [])
        positions = self._estimate[[k.id for k in old], :3, 3]
        gaps = np.linalg.norm(positions - self._estimate[query.id, :3, 3], axis=1)
        inside = np.flatnonzero(gaps < radius)
        picked = [int(i) for i in inside[np.argsort(gaps[inside], kind="stable")][: c.max_candidates]]
        sources = ["radius"] * len(picked)
        if radius > c.loop_radius and c.descriptor_candidates:
            pool, source = (inside, "descriptor") if len(inside) else (np.arange(len(old)), "fallback")
            similarity = np.asarray(self.proposer.similarities(query, [old[i] for i in pool]), dtype=np.float64)
            best = [int(pool[i]) for i in np.argsort(-similarity, kind="stable")[: c.descriptor_candidates]
                    if np.isfinite(similarity[i])]
            new = [i for i in best if i not in picked]
            picked += new
            sources += [source] * len(new)
        return CandidateSearch(radius, [old[i] for i in picked], sources)

    def add_loop(self, a: int, b: int, transform: np.ndarray, fitness: float = 1.0,
                 place_distance: float = float("nan"), verified: bool = True, optimise: bool = True) -> LoopRecord:
        """Verify a loop measurement T_ab between keyframes a and b and add it as a robust factor.

        Verification: the closer's own check (``verified``) and fitness, then a chi-square gate of the
        innovation (the measurement against the current estimate) under the graph's marginal covariance
        of a and b plus the loop noise plus the unmodelled drift since the last loop (``_drift_sigmas``).
        Accepted loops enter as BetweenFactorPose3 with a Cauchy or DCS kernel; after the update, loops whose
        residual stays above ``inlier_chi2`` are removed again. A gated loop whose residual is already above
        ``inlier_chi2`` (far from the drifted estimate) is Gaussian (``LoopRecord.robust`` False): the kernel
        would all but ignore it, and hold it short of the optimum against the odometry's unmodelled bias.
        """
        gtsam = self._gtsam
        record = LoopRecord(a, b, np.asarray(transform, dtype=np.float64), float(fitness), place_distance,
                            "accepted")
        self.loops.append(record)
        if not verified or fitness < self.config.min_fitness:
            record.status = "rejected_closure"
            return record
        try:
            record.gate_chi2 = self._innovation_chi2(a, b, record.transform)
        except RuntimeError:  # no marginal covariance: the graph cannot judge this loop
            record.status = "rejected_solver"
            return record
        if not record.gate_chi2 < self.config.gate_chi2:
            record.status = "rejected_gate"
            return record
        record.robust = self._residual_chi2(record) <= self.config.inlier_chi2
        graph = gtsam.NonlinearFactorGraph()
        graph.add(self._loop_factor(record))
        try:
            record.factor_index = int(self._isam.update(graph, gtsam.Values()).getNewFactorsIndices()[0])
        except RuntimeError:
            record.status = "rejected_solver"
            self._rebuild(self._estimate)
            return record
        if optimise:
            self._optimise_loops([record])
        return record

    def _loop_noise(self):
        gtsam = self._gtsam
        c = self.config
        base = gtsam.noiseModel.Diagonal.Sigmas(self._loop_sigmas())
        if c.kernel == "none":
            return base
        estimator = (gtsam.noiseModel.mEstimator.Cauchy.Create(c.kernel_scale) if c.kernel == "cauchy"
                     else gtsam.noiseModel.mEstimator.DCS.Create(c.kernel_scale))
        return gtsam.noiseModel.Robust.Create(estimator, base)

    def _loop_sigmas(self) -> np.ndarray:
        c = self.config
        return np.array([np.radians(c.loop_sigma_deg)] * 3 + [c.loop_sigma_m] * 3)

    def _drift_sigmas(self, b: int) -> np.ndarray:
        """Sigmas of the odometry drift the graph's noise model does not hold (a heading bias), up to query b:
        the radius's growth in metres and loop_rotation_growth_deg per metre of drift_since_loop, each axis
        a DRIFT_BOUND_SIGMAS bound."""
        c = self.config
        query = self.keyframes[b]
        metres = self.search_radius(query) - c.loop_radius
        degrees = c.loop_rotation_growth_deg * self.drift_since_loop(query)
        return np.array([np.radians(degrees)] * 3 + [metres] * 3) / DRIFT_BOUND_SIGMAS

    def _innovation_chi2(self, a: int, b: int, transform: np.ndarray) -> float:
        """Squared Mahalanobis distance of the loop's innovation (tangent space, rotation first)."""
        gtsam = self._gtsam
        estimate_ab = relative_pose(self._estimate[a], self._estimate[b])
        innovation = gtsam.Pose3.Logmap(gtsam.Pose3(se3_inverse(transform) @ estimate_ab))
        key_a, key_b = gtsam.symbol("x", a), gtsam.symbol("x", b)
        joint = self._isam.jointMarginalCovariance([key_a, key_b])
        adjoint = gtsam.Pose3(se3_inverse(estimate_ab)).AdjointMap()
        jacobian_a, jacobian_b = -adjoint, np.eye(6)
        covariance = (jacobian_a @ joint.at(key_a, key_a) @ jacobian_a.T
                      + jacobian_a @ joint.at(key_a, key_b) @ jacobian_b.T
                      + jacobian_b @ joint.at(key_b, key_a) @ jacobian_a.T
                      + joint.at(key_b, key_b)
                      + np.diag(self._loop_sigmas() ** 2 + self._drift_sigmas(b) ** 2))
        return float(innovation @ np.linalg.solve(covariance, innovation))

    def _optimise_loops(self, new: list[LoopRecord]) -> None:
        """Relinearise a few times, then drop loop factors the optimum does not agree with; if GTSAM fails,
        the ``new`` loops are dropped and the graph rebuilt from the estimate before them."""
        before = self._estimate
        try:
            for _ in range(self.config.loop_iterations):
                self._isam.update()
            self._refresh_estimate()
            outliers = [r for r in self.accepted_loops() if self._residual_chi2(r) > self.config.inlier_chi2]
            if outliers:
                for record in outliers:
                    record.status = "rejected_residual"
                self._isam.update(self._gtsam.NonlinearFactorGraph(), self._gtsam.Values(),
                                  [r.factor_index for r in outliers])
                for _ in range(self.config.loop_iterations):
                    self._isam.update()
                self._refresh_estimate()
        except RuntimeError:
            for record in new:
                if record.status == "accepted":
                    record.status = "rejected_solver"
            self._rebuild(before)

    def _residual_chi2(self, record: LoopRecord) -> float:
        estimate_ab = relative_pose(self._estimate[record.a], self._estimate[record.b])
        error = self._gtsam.Pose3.Logmap(self._gtsam.Pose3(se3_inverse(record.transform) @ estimate_ab))
        return float(np.sum((error / self._loop_sigmas()) ** 2))

    def _refresh_estimate(self) -> None:
        values = self._isam.calculateEstimate()
        self._estimate = np.stack([values.atPose3(self._gtsam.symbol("x", k.id)).matrix() for k in self.keyframes])

    def _map_pose(self, frame: int) -> np.ndarray:
        keyframe = self.keyframes[self._frame_keyframe[frame]]
        return self._estimate[keyframe.id] @ relative_pose(keyframe.odometry_pose, self.odometry_poses[frame])

    # ------------------------------------------------------------------ results
    def trajectory(self) -> np.ndarray:
        """Optimised sensor pose of every scan so far: each rides on its keyframe's optimised pose."""
        return np.stack([self._map_pose(frame) for frame in range(len(self.odometry_poses))])

    def keyframe_poses(self) -> np.ndarray:
        return self._estimate.copy()

    def accepted_loops(self) -> list[LoopRecord]:
        return [r for r in self.loops if r.status == "accepted"]

    def graph_edges(self):
        """(i, j, T_ij, information 6 x 6 in g2o's translation-first order) of odometry and accepted loops."""
        for previous, keyframe in zip(self.keyframes, self.keyframes[1:], strict=False):
            sigmas = self._odometry_noise(keyframe.path_length - previous.path_length).sigmas()
            yield (previous.id, keyframe.id, relative_pose(previous.odometry_pose, keyframe.odometry_pose),
                   _g2o_information(sigmas))
        for record in self.accepted_loops():
            yield record.a, record.b, record.transform, _g2o_information(self._loop_sigmas())


def _g2o_information(sigmas: np.ndarray) -> np.ndarray:
    """GTSAM's (rotation, translation) sigmas as a g2o (translation, rotation) information matrix."""
    return np.diag(1.0 / np.concatenate([sigmas[3:], sigmas[:3]]) ** 2)


# ---------------------------------------------------------------------- ground-truth loop sources
class GroundTruthProposer:
    """Place distance = ground-truth distance in metres between the two scans (an oracle detector)."""

    threshold = 4.0  # m, the SPEC's revisit radius

    def __init__(self, poses: np.ndarray):
        self.poses = np.asarray(poses)

    def add(self, keyframe: Keyframe) -> None:
        """Nothing to describe: the oracle reads the ground truth."""

    def distances(self, query: Keyframe, candidates: list[Keyframe]) -> np.ndarray:
        frames = [k.frame for k in candidates]
        return np.linalg.norm(self.poses[frames, :3, 3] - self.poses[query.frame, :3, 3], axis=1)

    def similarities(self, query: Keyframe, candidates: list[Keyframe]) -> np.ndarray:
        """The oracle's descriptor: nearer in the ground truth is more similar."""
        return -self.distances(query, candidates)


class GroundTruthCloser:
    """T_ab from the ground truth, with seeded Gaussian noise (m and deg per axis) like a real closer."""

    def __init__(self, poses: np.ndarray, noise_m: float = 0.02, noise_deg: float = 0.1, seed: int = 0):
        self.poses = np.asarray(poses)
        self.noise_m, self.noise_deg = noise_m, noise_deg
        self._rng = np.random.default_rng(seed)

    def __call__(self, a: Keyframe, b: Keyframe, guess: np.ndarray) -> Closure:
        truth = relative_pose(self.poses[a.frame], self.poses[b.frame])
        noise = se3(rpy_matrix(*np.radians(self._rng.normal(0, self.noise_deg, 3))),
                    self._rng.normal(0, self.noise_m, 3))
        return Closure(truth @ noise, 1.0, "ground_truth")


class FinderNetLoops:
    """FinderNet as the pipeline's LoopProposer and LoopCloser (seed 7.3).

    Each keyframe is canonicalised, rasterised and encoded once (``closure.prepare_scan``); the place
    distance of a query to its candidates is DYT alignment + Difference-CNN distance, batched; the
    closure (``closure.close_inputs``) registers the two DEMs around DYT's yaw (``dyt_yaw``; else a
    Fourier-Mellin search over all yaws), refines with GICP and verifies. ``closure_dem="decoded"``
    registers the autoencoder's reconstructions as the seed does (7.5.3), ``"raw"`` the rasterised
    DEMs. The similarity is the cosine of the model's global descriptors (``FinderNet.global_descriptor``,
    unit norm, the detector's FAISS key); a scan without a ground plane is never a candidate.
    """

    def __init__(self, model, threshold: float | None = None, closure_config=None, canonical_config=None,
                 closure_dem: str = "raw", dyt_yaw: bool = True, batch_size: int = 16):
        from findernet.closure import ClosureConfig
        from findernet.config import CanonicalConfig
        from findernet.detect import DetectionConfig

        if closure_dem not in ("raw", "decoded"):
            raise ConfigError(f"FinderNetLoops: closure_dem must be 'raw' or 'decoded', got {closure_dem!r}")
        self.model = model.eval()
        self.threshold = DetectionConfig().threshold if threshold is None else float(threshold)
        self.closure_config = closure_config or ClosureConfig()
        self.canonical_config = canonical_config or CanonicalConfig()
        self.closure_dem = closure_dem
        self.dyt_yaw = dyt_yaw
        self.batch_size = batch_size
        self._places: dict = {}  # keyframe id -> closure.ClosureInput (with its latent)
        self._descriptors: dict[int, np.ndarray] = {}  # keyframe id -> global descriptor (D, unit norm)

    def add(self, keyframe: Keyframe) -> None:
        import dataclasses

        import torch

        from findernet.closure import prepare_scan
        from findernet.errors import InvalidScanError, NoGroundPlaneError

        decoded = self.closure_dem == "decoded"
        try:
            place = prepare_scan(keyframe.points, self.model if decoded else None, self.closure_config,
                                 self.model.config.dem, self.canonical_config, name=f"keyframe {keyframe.id}")
        except (NoGroundPlaneError, InvalidScanError):
            return
        latent = place.latent
        if latent is None:
            with torch.inference_mode():
                heights = torch.from_numpy(np.ascontiguousarray(place.heights, dtype=np.float32))[None, None]
                latent = self.model.encode(heights.to(self.model.device))
        with torch.inference_mode():
            self._descriptors[keyframe.id] = self.model.global_descriptor(latent)[0].float().cpu().numpy()
        # Closure needs the canonicalisation's transform and the prepared cloud, not the raw points.
        canonical = dataclasses.replace(place.canonical, points=place.canonical.points[:0])
        self._places[keyframe.id] = dataclasses.replace(place, canonical=canonical, latent=latent)

    def distances(self, query: Keyframe, candidates: list[Keyframe]) -> np.ndarray:
        import torch

        distances = np.full(len(candidates), np.inf)
        if query.id not in self._places:
            return distances
        known = [i for i, k in enumerate(candidates) if k.id in self._places]
        query_latent = self._places[query.id].latent
        with torch.inference_mode():
            for start in range(0, len(known), self.batch_size):
                chunk = known[start:start + self.batch_size]
                batch = torch.cat([self._places[candidates[i].id].latent for i in chunk])
                _, rotated = self.model.align(query_latent, batch)
                distances[chunk] = self.model.distance_aligned(rotated, batch).float().cpu().numpy()
        return distances

    def similarities(self, query: Keyframe, candidates: list[Keyframe]) -> np.ndarray:
        similarity = np.full(len(candidates), -np.inf)
        known = [i for i, k in enumerate(candidates) if k.id in self._descriptors]
        if query.id in self._descriptors and known:
            rows = np.stack([self._descriptors[candidates[i].id] for i in known])
            similarity[known] = rows @ self._descriptors[query.id]
        return similarity

    def __call__(self, a: Keyframe, b: Keyframe, guess: np.ndarray) -> Closure | None:
        """Close candidate a with query b; ``guess`` is not needed (the DEM registration is global)."""
        from findernet.closure import close_inputs
        from findernet.errors import ClosureError, InvalidScanError

        try:
            closure = close_inputs(self._places[a.id], self._places[b.id], self.model if self.dyt_yaw else None,
                                   self.closure_config)
        except (ClosureError, InvalidScanError):
            return None
        return Closure(np.asarray(closure.T, dtype=np.float64), float(closure.fitness), closure.stage,
                       bool(closure.accepted))


# ---------------------------------------------------------------------- running a whole sequence
@dataclass
class SlamResult:
    """Everything a SLAM run produced, per scan (trajectories) and per keyframe (graph)."""

    odometry: np.ndarray  # K x 4 x 4, per scan
    optimized: np.ndarray  # K x 4 x 4, per scan
    times: np.ndarray
    keyframe_frames: np.ndarray
    loops: list[LoopRecord]
    backend_ms: np.ndarray
    loop_ms: np.ndarray
    pipeline: SlamPipeline
    ground_truth: np.ndarray | None = None
    loop_correct: list[bool] = field(default_factory=list)  # per loop, vs ground truth (empty without)
    stopped: str | None = None  # why the run stopped before the last scan (a findernet error), None if it did not
    skipped: list[dict] = field(default_factory=list)  # scans posed by odometry alone: {frame, error, reason}

    def ate(self) -> tuple[float, float]:
        """(ATE odometry, ATE optimised) in metres after SE(3) alignment; NaN without ground truth."""
        from findernet.eval.trajectory import ate_rmse

        if self.ground_truth is None or len(self.odometry) < 3:
            return float("nan"), float("nan")
        return ate_rmse(self.odometry, self.ground_truth), ate_rmse(self.optimized, self.ground_truth)


def loop_is_correct(record: LoopRecord, keyframe_frames: np.ndarray, ground_truth: np.ndarray,
                    max_m: float = 2.0, max_deg: float = 5.0) -> bool:
    """A loop measurement agrees with the ground truth (the SPEC's closure success: < 2 m and < 5 deg)."""
    truth = relative_pose(ground_truth[keyframe_frames[record.a]], ground_truth[keyframe_frames[record.b]])
    metres, degrees = pose_error(record.transform, truth)
    return bool(metres < max_m and degrees < max_deg)


def run_slam(scans: Iterable[tuple[float, np.ndarray | FinderNetError]], pipeline: SlamPipeline,
             ground_truth: np.ndarray | None = None, total: int | None = None,
             progress: bool = True, partial: bool = False, skip_invalid: bool = False) -> SlamResult:
    """Feed ``(timestamp, points)`` scans through the pipeline with a live progress bar.

    With ground truth (one pose per scan) the bar shows the current ATE and every loop is checked.
    A scan given as the ScanReadError of reading it, or with too few points, stops the run, or with
    ``skip_invalid`` is posed by the odometry's prediction alone (so trajectories keep one pose per scan)
    and listed in ``skipped``. A findernet error is raised, or with ``partial`` the result of the scans
    before it is returned with ``stopped`` set (so the caller can write it).
    """
    from tqdm import tqdm

    from findernet.eval.trajectory import ate_rmse

    times, skipped = [], []
    stopped = None
    bar = tqdm(scans, total=total, desc="slam", unit="scan", disable=not progress)
    for timestamp, points in bar:
        keyframes_before = len(pipeline.keyframes)
        try:
            try:
                if isinstance(points, FinderNetError):
                    raise points
                pipeline.step(points, timestamp)
            except (ScanReadError, InvalidScanError) as exc:
                if not skip_invalid:
                    raise
                skipped.append({"frame": len(times), "error": type(exc).__name__, "reason": str(exc)})
                pipeline.step(None, timestamp)
        except FinderNetError as exc:
            if not partial or not pipeline.keyframes:
                raise
            stopped = f"{type(exc).__name__}: {exc}"
            break
        times.append(timestamp)
        if progress and len(pipeline.keyframes) != keyframes_before:
            postfix = {"keyframes": len(pipeline.keyframes), "loops": len(pipeline.accepted_loops())}
            if ground_truth is not None and len(times) >= 3:
                postfix["ATE"] = f"{ate_rmse(pipeline.trajectory(), ground_truth[: len(times)]):.2f}m"
            bar.set_postfix(postfix)
    bar.close()
    if ground_truth is not None and stopped is None and len(ground_truth) != len(times):
        raise ConfigError(f"run_slam: {len(ground_truth)} ground-truth poses for {len(times)} scans")
    if ground_truth is not None:
        ground_truth = ground_truth[: len(times)]
    keyframe_frames = np.array([k.frame for k in pipeline.keyframes], dtype=np.int64)
    result = SlamResult(np.stack(pipeline.odometry_poses), pipeline.trajectory(), np.asarray(times, np.float64),
                        keyframe_frames, list(pipeline.loops), np.asarray(pipeline.backend_ms),
                        np.asarray(pipeline.loop_ms), pipeline, ground_truth, stopped=stopped, skipped=skipped)
    if ground_truth is not None:
        result.loop_correct = [loop_is_correct(r, keyframe_frames, ground_truth) for r in result.loops]
    return result


# ---------------------------------------------------------------------- outputs
def slam_report(result: SlamResult, sequence: str, config: dict) -> dict:
    """The report.json content (SPEC section 4 keys for ``slam``)."""
    from findernet.eval.detection import json_safe
    from findernet.runtime import __version__

    ate_odometry, ate_optimized = result.ate()
    accepted = [i for i, r in enumerate(result.loops) if r.status == "accepted"]
    has_truth = result.ground_truth is not None
    correct = sum(result.loop_correct[i] for i in accepted) if has_truth else None
    backend = result.backend_ms
    reduction = 1.0 - ate_optimized / ate_odometry if has_truth and ate_odometry > 0 else float("nan")
    return json_safe({
        "sequence": sequence,
        "config": config,
        "findernet_version": __version__,
        "frames": int(len(result.odometry)),
        "keyframes": int(len(result.keyframe_frames)),
        "ate_odometry_m": ate_odometry,
        "ate_optimized_m": ate_optimized,
        "ate_reduction": reduction,
        "loops_accepted": len(accepted),
        "loops_correct": correct,
        "loops_false": None if correct is None else len(accepted) - correct,
        "loops_rejected": {status: sum(r.status == status for r in result.loops)
                           for status in ("rejected_closure", "rejected_gate", "rejected_residual", "rejected_solver")},
        "loop_search": {"radius_m_per_accepted_loop": [round(result.loops[i].search_radius, 2) for i in accepted],
                        "max_radius_m": max((r.search_radius for r in result.loops), default=None),
                        "accepted_by_source": {source: sum(result.loops[i].source == source for i in accepted)
                                               for source in ("radius", "descriptor", "fallback")},
                        "accepted_without_kernel": sum(not result.loops[i].robust for i in accepted)},
        "odometry_health": result.pipeline.health.report(),
        "stopped": result.stopped,
        "skipped": {"count": len(result.skipped), "scans": result.skipped},
        "backend_ms": {"mean": float(backend.mean()), "p95": float(np.percentile(backend, 95)),
                       "max": float(backend.max()), "per_keyframe": [round(float(v), 3) for v in backend]},
        "loop_ms": {"mean": float(result.loop_ms.mean()), "max": float(result.loop_ms.max())},
        "ate_convention": "RMSE of positions after SE(3) Umeyama alignment (no scale), every scan",
        "loop_correct_convention": "T_ab within 2 m and 5 deg of the ground-truth relative pose",
    })


def write_slam_outputs(result: SlamResult, out_dir, sequence: str, config: dict) -> dict:
    """Write trajectories (KITTI, TUM), pose_graph.g2o, loops.csv, report.json and trajectory.png."""
    import json
    from pathlib import Path

    from findernet.eval.trajectory import write_g2o, write_kitti_trajectory, write_tum_trajectory

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, poses in (("optimized", result.optimized), ("odometry", result.odometry)):
        write_kitti_trajectory(out / f"{name}_kitti.txt", poses)
        write_tum_trajectory(out / f"{name}_tum.txt", poses, result.times)
    write_g2o(out / "pose_graph.g2o", result.pipeline.keyframe_poses(), result.pipeline.graph_edges())
    _write_loops_csv(out / "loops.csv", result)
    report = slam_report(result, sequence, config)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    plot_top_view(result, out / "trajectory.png", title=sequence)
    return report


def _write_loops_csv(path, result: SlamResult) -> None:
    import csv

    from findernet.geometry import matrix_rpy

    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["keyframe_a", "keyframe_b", "frame_a", "frame_b", "place_distance", "fitness",
                         "gate_chi2", "status", "correct", "tx", "ty", "tz", "yaw_deg", "search_radius", "source",
                         "robust"])
        for index, record in enumerate(result.loops):
            correct = result.loop_correct[index] if result.loop_correct else ""
            writer.writerow([record.a, record.b, result.keyframe_frames[record.a], result.keyframe_frames[record.b],
                             f"{record.place_distance:.6g}", f"{record.fitness:.4f}", f"{record.gate_chi2:.4g}",
                             record.status, correct, *(f"{v:.4f}" for v in record.transform[:3, 3]),
                             f"{np.degrees(matrix_rpy(record.transform[:3, :3])[2]):.3f}",
                             f"{record.search_radius:.2f}", record.source, record.robust])


def plot_top_view(result: SlamResult, path, title: str = "") -> None:
    """Top view (x, y) of odometry, optimised and ground-truth trajectories with accepted loop edges.

    Estimates are drawn SE(3)-aligned onto the ground truth when it is known, so drift is visible.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from findernet.eval.trajectory import align_trajectory

    odometry, optimized = result.odometry, result.optimized
    if result.ground_truth is not None and len(odometry) >= 3:
        odometry = align_trajectory(odometry, result.ground_truth)
        optimized = align_trajectory(optimized, result.ground_truth)
    figure, axes = plt.subplots(figsize=(7, 7))
    if result.ground_truth is not None:
        axes.plot(*result.ground_truth[:, :2, 3].T, color="0.55", lw=2.5, label="ground truth")
    axes.plot(*odometry[:, :2, 3].T, color="tab:red", lw=1.2, label="odometry")
    axes.plot(*optimized[:, :2, 3].T, color="tab:blue", lw=1.2, label="optimized")
    for number, segment in enumerate(result.pipeline.health.segments()):
        axes.plot(*optimized[segment["first_frame"] - 1: segment["last_frame"] + 1, :2, 3].T, color="tab:orange",
                  lw=4, alpha=0.7, label=("odometry suspect" if number == 0 else None))
    frames = result.keyframe_frames
    for number, (index, record) in enumerate((i, r) for i, r in enumerate(result.loops) if r.status == "accepted"):
        a, b = optimized[frames[record.a], :2, 3], optimized[frames[record.b], :2, 3]
        wrong = bool(result.loop_correct) and not result.loop_correct[index]
        axes.plot([a[0], b[0]], [a[1], b[1]], color="black" if wrong else "tab:green", lw=0.8,
                  label=("loop edge" if number == 0 else None))
    axes.set_aspect("equal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    ate_odometry, ate_optimized = result.ate()
    subtitle = ""
    if np.isfinite(ate_odometry):
        subtitle = f"ATE odometry {ate_odometry:.2f} m, optimized {ate_optimized:.2f} m"
    axes.set_title(f"{title}\n{subtitle}".strip())
    axes.legend(loc="best")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


# ---------------------------------------------------------------------- one call: source -> outputs
@dataclass
class SlamSource:
    """Scans to run SLAM on: a KITTI-layout folder or a ROS bag topic, with ground truth when known."""

    name: str
    scans: object  # callable returning an iterator of (timestamp s, N x 4 points, or the ScanReadError reading it)
    total: int
    ground_truth: np.ndarray | None = None
    times: np.ndarray | None = None  # the scans' recorded times (s), when the source has them (times.txt)
    scans_in_source: int | None = None  # scans before max_frames: an odometry file has one pose for each
    bag: str | None = None  # the ROS bag the scans come from: their stamps are known only as they are read


def open_source(sequence=None, bag=None, topic: str = "/points", max_frames: int | None = None) -> SlamSource:
    """A SlamSource from a sequence folder (SPEC section 2) or a ROS1/ROS2 bag's PointCloud2 topic."""
    from itertools import islice
    from pathlib import Path

    if (sequence is None) == (bag is None):
        raise ConfigError("give exactly one of a sequence folder or a bag")
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"max_frames must be >= 1, got {max_frames}")
    if bag is not None:
        from findernet.io.rosbag import count_bag_scans, read_bag_scans

        total = count_bag_scans(bag, topic)
        scans_in_source, total = total, total if max_frames is None else min(total, max_frames)
        return SlamSource(f"{Path(bag).name}:{topic}",
                          lambda: islice(read_bag_scans(bag, topic, yield_errors=True), total), total,
                          scans_in_source=scans_in_source, bag=str(bag))
    from findernet.io import Sequence

    seq = Sequence.open(sequence)
    total = len(seq) if max_frames is None else min(len(seq), max_frames)
    times = seq.times if seq.times is not None else np.arange(len(seq), dtype=np.float64) * 0.1
    truth = None if seq.poses is None else seq.poses[:total]
    return SlamSource(str(sequence), lambda: ((float(times[k]), _read_or_error(seq, k)) for k in range(total)),
                      total, truth, seq.times, len(seq))


def _read_or_error(sequence, k: int):
    """Scan ``k`` of a sequence, or the ScanReadError of reading it (run_slam decides whether to skip it)."""
    try:
        return sequence.scan(k)
    except ScanReadError as exc:
        return exc


ODOMETRY_KINDS = ("kiss", "poses")  # besides these, --odometry takes a trajectory file


def make_odometry(kind, source: SlamSource, drift: float = 0.01, seed: int = 0,
                  kiss_config: KissOdometryConfig | None = None, odometry_topic: str | None = None):
    """``kiss``: KISS-ICP on the scans; ``poses``: the ground truth with ``drift`` injected; any other value:
    a KITTI or TUM trajectory file of the user's odometry (``odometry_from_file``). ``odometry_topic``: the
    user's odometry from that Odometry / PoseStamped topic of the source's bag instead (``kind`` left at kiss),
    interpolated at each scan's stamp."""
    from pathlib import Path

    from findernet.odometry import DriftedOdometry, KissOdometry, StampedOdometry

    if odometry_topic is not None:
        if source.bag is None:
            raise ConfigError(f"{source.name}: an odometry topic is read from the scans' bag; give a bag")
        if kind != "kiss":
            raise ConfigError(f"odometry {str(kind)!r} and odometry topic {odometry_topic!r}: give one odometry")
        from findernet.eval.trajectory import Trajectory
        from findernet.io.rosbag import read_bag_poses

        msgtype, times, poses = read_bag_poses(source.bag, odometry_topic)
        return StampedOdometry(Trajectory(Path(source.bag), "tum", poses, times), f"{source.bag}: {odometry_topic}", {
            "path": source.bag, "topic": odometry_topic, "message_type": msgtype, "format": "bag",
            "matching": "by-timestamp", "poses_in_file": len(poses), "optimized": "optimized_tum.txt"})
    if kind == "kiss":
        return KissOdometry(kiss_config or KissOdometryConfig())
    if kind == "poses":
        if source.ground_truth is None:
            raise ConfigError(f"{source.name}: --odometry poses needs ground-truth poses (poses.txt)")
        return DriftedOdometry(source.ground_truth, drift, seed=seed)
    if isinstance(kind, Path) or (isinstance(kind, str) and Path(kind).is_file()):
        return odometry_from_file(kind, source)
    raise ConfigError(f"odometry must be 'kiss', 'poses' or an existing trajectory file, got {kind!r}")


def odometry_from_file(path, source: SlamSource):
    """The user's odometry from a KITTI or TUM file, one pose per scan of the source (``matching`` per-scan),
    or, for a TUM file with another count, interpolated at the scans' stamps (``by-timestamp``): times.txt,
    or a bag's PointCloud2 stamps as each scan is read.

    Scans outside a TUM file's time span (a SequenceError before any work; from a bag a SlamError at that
    scan), a KITTI file with another count, or a TUM one for scans without recorded times are errors saying
    so. ``max_frames`` keeps the first poses of a per-scan file.
    """
    from findernet.errors import SequenceError
    from findernet.eval.trajectory import interpolate_poses, read_trajectory
    from findernet.odometry import StampedOdometry, TrajectoryOdometry

    trajectory = read_trajectory(path)
    count = source.scans_in_source or source.total
    file = {"path": str(trajectory.path), "format": trajectory.format, "matching": "by-timestamp",
            "poses_in_file": len(trajectory.poses), "optimized": f"optimized_{trajectory.format}.txt"}
    if len(trajectory.poses) == count:
        poses, file["matching"] = trajectory.poses[: source.total], "per-scan"
    elif trajectory.times is not None and source.bag is not None:
        return StampedOdometry(trajectory, str(trajectory.path), file)
    elif trajectory.times is not None and source.times is not None:
        poses = interpolate_poses(trajectory, source.times[: source.total])
    else:
        need = ("times.txt beside the scans to match a TUM file's stamps" if trajectory.times is not None
                else "a TUM file (with timestamps) to interpolate at the scans' times")
        raise SequenceError(f"{trajectory.path}: {len(trajectory.poses)} poses for {count} scans of {source.name}; "
                            f"give one pose per scan, or {need}")
    return TrajectoryOdometry(poses, name=str(trajectory.path), file=file)


def make_loops(kind: str, source: SlamSource, model: str = "cpu", device: str = "cpu", seed: int = 0,
               closure_dem: str = "raw", dyt_yaw: bool = True, threshold: float | None = None):
    """(proposer, closer): ``findernet`` (shipped weights), ``ground-truth`` (oracle), or ``none``."""
    if kind == "none":
        return None, None
    if kind == "ground-truth":
        if source.ground_truth is None:
            raise ConfigError(f"{source.name}: --loops ground-truth needs ground-truth poses (poses.txt)")
        return GroundTruthProposer(source.ground_truth), GroundTruthCloser(source.ground_truth, seed=seed)
    if kind == "findernet":
        from findernet.models import load_model

        loops = FinderNetLoops(load_model(model, device=device), threshold, closure_dem=closure_dem, dyt_yaw=dyt_yaw)
        return loops, loops
    raise ConfigError(f"loops must be 'findernet', 'ground-truth' or 'none', got {kind!r}")


def slam(source: SlamSource, out_dir=None, odometry: str = "kiss", drift: float = 0.01, loops: str = "findernet",
         config: SlamConfig = SlamConfig(), model: str = "cpu", device: str = "cpu", seed: int = 0,
         closure_dem: str = "raw", dyt_yaw: bool = True, kiss_config=None,
         health: OdometryHealthConfig = OdometryHealthConfig(), progress: bool = True,
         skip_invalid: bool = True, odometry_topic: str | None = None) -> tuple[SlamResult, dict]:
    """Run the whole pipeline on a source; with ``out_dir`` write every output. Returns (result, report).
    ``skip_invalid``: a scan that cannot be read is posed by the odometry alone (``run_slam``) instead of
    stopping the run. ``odometry_topic``: the odometry from that topic of the source's bag (``make_odometry``).

    A run the pipeline cannot finish (SlamError) still writes the outputs of the scans before, then raises.
    """
    front_end = make_odometry(odometry, source, drift, seed, kiss_config, odometry_topic)
    pipeline = SlamPipeline(front_end, *make_loops(loops, source, model, device, seed, closure_dem, dyt_yaw),
                            config=config, health=health)
    result = run_slam(source.scans(), pipeline, source.ground_truth, source.total, progress, partial=True,
                      skip_invalid=skip_invalid)
    kiss = odometry == "kiss" and odometry_topic is None
    run_config = {"slam": config.to_dict(), "odometry": "topic" if odometry_topic else str(odometry),
                  "odometry_topic": odometry_topic,
                  "odometry_file": getattr(front_end, "file", None), "drift": drift if odometry == "poses" else None,
                  "loops": loops, "model": model if loops == "findernet" else None,
                  "closure_dem": closure_dem if loops == "findernet" else None,
                  "dyt_yaw": dyt_yaw if loops == "findernet" else None, "seed": seed,
                  "kiss": (kiss_config.to_dict() if kiss_config else None) if kiss else None}
    run_config["odometry_health"] = health.to_dict()
    if out_dir is not None:
        report = write_slam_outputs(result, out_dir, source.name, run_config)
    else:
        report = slam_report(result, source.name, run_config)
    if result.stopped is not None:
        where = f"; outputs of the first {len(result.odometry)} scans written to {out_dir}" if out_dir else ""
        raise SlamError(f"{source.name}: SLAM stopped: {result.stopped}{where}")
    return result, report
