"""LiDAR SLAM with FinderNet loop closures (seed 7.3, the LIO-SAM integration) on a GTSAM iSAM2 graph.

``SlamPipeline.step(points, timestamp)`` runs one scan through: odometry -> keyframe decision ->
loop candidates near the current estimate -> learned place distance -> closure -> verification ->
robust loop factor -> iSAM2. Loop detection and closure are injected (``LoopProposer`` and
``LoopCloser``) so the back-end can be tested with ground-truth loops and planted false ones, and the
FinderNet ones plugged in by ``findernet_loops``.

Frames: every pose is a sensor pose in the odometry / map frame; a loop measurement ``T_ab`` maps
points of keyframe b into keyframe a (``geometry.relative_pose`` convention), the
``BetweenFactorPose3(a, b, T_ab)`` measurement.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from findernet.config import _Config
from findernet.errors import ConfigError
from findernet.geometry import pose_error, relative_pose, rpy_matrix, se3, se3_inverse

KERNELS = ("cauchy", "dcs", "none")
CHI2_6DOF_999 = 22.458  # 99.9% quantile of chi-square with 6 degrees of freedom


@dataclass(frozen=True)
class SlamConfig(_Config):
    """Keyframing, loop search, noise models and robust verification of the pose graph."""

    keyframe_distance: float = 2.0  # m travelled since the last keyframe
    keyframe_yaw_deg: float = 20.0  # or this much rotation
    loop_radius: float = 15.0  # m around the current estimate (seed 7.3)
    loop_exclusion_m: float = 40.0  # keyframes less than this much path behind are "recent"
    distance_threshold: float | None = None  # place distance below which a candidate is closed;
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

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise ConfigError(f"SlamConfig: kernel must be one of {KERNELS}, got {self.kernel!r}")
        positive = ("keyframe_distance", "loop_radius", "loop_sigma_m", "loop_sigma_deg", "kernel_scale",
                    "gate_chi2", "inlier_chi2", "odometry_sigma_floor_m", "odometry_sigma_floor_deg")
        bad = [name for name in positive if not getattr(self, name) > 0]
        if bad:
            raise ConfigError(f"SlamConfig: {bad} must be positive")
        if self.max_closures < 1 or self.loop_iterations < 0:
            raise ConfigError("SlamConfig: max_closures >= 1 and loop_iterations >= 0 required")


@dataclass
class Keyframe:
    """One node of the pose graph: a scan kept for loop detection and closure."""

    id: int
    frame: int  # index of the scan in the input stream
    timestamp: float
    points: np.ndarray  # N x 4, sensor frame
    odometry_pose: np.ndarray  # 4 x 4 in the odometry frame
    path_length: float  # m travelled (odometry) from the first scan


@dataclass
class Closure:
    """What a loop closer returns: T_ab (frame-b points into frame a) and its quality in [0, 1]."""

    transform: np.ndarray
    fitness: float
    stage: str = ""


@dataclass
class LoopRecord:
    """A loop measurement offered to the graph and what the verification made of it."""

    a: int  # keyframe id of the older place
    b: int  # keyframe id of the query
    transform: np.ndarray  # T_ab
    fitness: float
    place_distance: float
    status: str  # accepted | rejected_fitness | rejected_gate | rejected_residual
    gate_chi2: float = float("nan")
    factor_index: int = -1


class LoopProposer(Protocol):
    """Learned place recognition: describes keyframes and scores query-candidate pairs."""

    threshold: float  # default decision threshold: a distance below it proposes a loop

    def add(self, keyframe: Keyframe) -> None:
        """Describe a new keyframe (it becomes a candidate for later queries)."""

    def distances(self, query: Keyframe, candidates: list[Keyframe]) -> np.ndarray:
        """Place distance of the query to each candidate (small = same place)."""


class LoopCloser(Protocol):
    """Relative pose between two keyframes of the same place, or None when closure fails."""

    def __call__(self, a: Keyframe, b: Keyframe, guess: np.ndarray) -> Closure | None: ...


class SlamPipeline:
    """KISS-ICP-style top-level object: feed scans to ``step``; read ``trajectory()`` and ``loops``."""

    def __init__(self, odometry, proposer: LoopProposer | None = None, closer: LoopCloser | None = None,
                 config: SlamConfig = SlamConfig()):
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
        self._frame_keyframe: list[int] = []  # keyframe each scan hangs from
        self._path_length = 0.0
        self._gtsam = gtsam
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        self._estimate = np.zeros((0, 4, 4))  # optimised keyframe poses

    # ------------------------------------------------------------------ the algorithm, one scan
    def step(self, points: np.ndarray, timestamp: float) -> np.ndarray:
        """Process one scan; returns its current best pose estimate in the map frame."""
        # 1. Odometry: the scan's pose in the odometry frame.
        pose = self.odometry.step(points, timestamp)
        if self.odometry_poses:
            self._path_length += float(np.linalg.norm(pose[:3, 3] - self.odometry_poses[-1][:3, 3]))
        self.odometry_poses.append(pose)

        # 2. Keyframe decision: enough motion since the last keyframe (or the very first scan).
        if not self._is_keyframe(pose):
            self._frame_keyframe.append(self.keyframes[-1].id)
            return self._map_pose(len(self.odometry_poses) - 1)
        keyframe = Keyframe(len(self.keyframes), len(self.odometry_poses) - 1, float(timestamp),
                            np.asarray(points), pose, self._path_length)
        started = time.perf_counter()
        self._add_keyframe(keyframe)
        backend = time.perf_counter() - started
        self._frame_keyframe.append(keyframe.id)

        loop_work = 0.0
        if self.proposer is not None:
            started = time.perf_counter()
            self.proposer.add(keyframe)
            # 3. Loop candidates: old keyframes within loop_radius of the current estimate, recent ones excluded.
            candidates = self.candidates(keyframe)
            # 4. Learned place distance below the threshold, best first.
            proposals = []
            if candidates:
                distances = np.asarray(self.proposer.distances(keyframe, candidates), dtype=np.float64)
                order = np.argsort(distances)
                proposals = [(candidates[i], float(distances[i])) for i in order if distances[i] < self.threshold]
            # 5. Closure: relative pose from the two scans, seeded with the current estimate.
            closures = []
            for candidate, place_distance in proposals[: self.config.max_closures]:
                guess = relative_pose(self._estimate[candidate.id], self._estimate[keyframe.id])
                closure = self.closer(candidate, keyframe, guess)
                if closure is not None:
                    closures.append((candidate, place_distance, closure))
            loop_work = time.perf_counter() - started
            # 6. Verified, robust loop BetweenFactorPose3 factors, then 7. iSAM2 update.
            started = time.perf_counter()
            for candidate, place_distance, closure in closures:
                self.add_loop(candidate.id, keyframe.id, closure.transform, closure.fitness, place_distance,
                              optimise=False)
            if closures:
                self._optimise_loops()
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
        key = gtsam.symbol("x", keyframe.id)
        if keyframe.id == 0:
            initial = keyframe.odometry_pose
            prior = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
            graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(initial), prior))
        else:
            previous = self.keyframes[-1]
            increment = relative_pose(previous.odometry_pose, keyframe.odometry_pose)
            length = keyframe.path_length - previous.path_length
            graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", previous.id), key, gtsam.Pose3(increment),
                                               self._odometry_noise(length)))
            initial = self._estimate[previous.id] @ increment
        values.insert(key, gtsam.Pose3(initial))
        self._isam.update(graph, values)
        self.keyframes.append(keyframe)
        self._refresh_estimate()

    def _odometry_noise(self, length: float):
        """Diagonal noise of an odometry increment: a random walk, variance proportional to length."""
        c = self.config
        root = np.sqrt(max(length, 0.0))
        rotation = np.radians(max(c.odometry_sigma_deg * root, c.odometry_sigma_floor_deg))
        translation = max(c.odometry_sigma_m * root, c.odometry_sigma_floor_m)
        return self._gtsam.noiseModel.Diagonal.Sigmas(np.array([rotation] * 3 + [translation] * 3))

    def candidates(self, query: Keyframe) -> list[Keyframe]:
        """Keyframes within loop_radius of the query's current estimate, excluding the recent ones."""
        old = [k for k in self.keyframes[: query.id]
               if query.path_length - k.path_length >= self.config.loop_exclusion_m]
        if not old:
            return []
        positions = self._estimate[[k.id for k in old], :3, 3]
        near = np.linalg.norm(positions - self._estimate[query.id, :3, 3], axis=1) < self.config.loop_radius
        return [k for k, keep in zip(old, near, strict=True) if keep]

    def add_loop(self, a: int, b: int, transform: np.ndarray, fitness: float = 1.0,
                 place_distance: float = float("nan"), optimise: bool = True) -> LoopRecord:
        """Verify a loop measurement T_ab between keyframes a and b and add it as a robust factor.

        Verification: the closer's fitness, then a chi-square gate of the innovation (the measurement
        against the current estimate) under the graph's marginal covariance of a and b plus the loop
        noise. Accepted loops enter as BetweenFactorPose3 with a Cauchy or DCS kernel; after the
        update, loops whose residual stays above ``inlier_chi2`` are removed again.
        """
        gtsam = self._gtsam
        record = LoopRecord(a, b, np.asarray(transform, dtype=np.float64), float(fitness), place_distance,
                            "accepted")
        self.loops.append(record)
        if fitness < self.config.min_fitness:
            record.status = "rejected_fitness"
            return record
        record.gate_chi2 = self._innovation_chi2(a, b, record.transform)
        if not record.gate_chi2 < self.config.gate_chi2:
            record.status = "rejected_gate"
            return record
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.BetweenFactorPose3(gtsam.symbol("x", a), gtsam.symbol("x", b),
                                           gtsam.Pose3(record.transform), self._loop_noise()))
        result = self._isam.update(graph, gtsam.Values())
        record.factor_index = int(result.getNewFactorsIndices()[0])
        if optimise:
            self._optimise_loops()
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
                      + np.diag(self._loop_sigmas() ** 2))
        return float(innovation @ np.linalg.solve(covariance, innovation))

    def _optimise_loops(self) -> None:
        """Relinearise a few times, then drop loop factors the optimum does not agree with."""
        for _ in range(self.config.loop_iterations):
            self._isam.update()
        self._refresh_estimate()
        outliers = [r for r in self.loops if r.status == "accepted" and self._residual_chi2(r) > self.config.inlier_chi2]
        if outliers:
            for record in outliers:
                record.status = "rejected_residual"
            self._isam.update(self._gtsam.NonlinearFactorGraph(), self._gtsam.Values(),
                              [r.factor_index for r in outliers])
            for _ in range(self.config.loop_iterations):
                self._isam.update()
            self._refresh_estimate()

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


class GroundTruthCloser:
    """T_ab from the ground truth, with seeded Gaussian noise (m and deg per axis) like a real closer."""

    def __init__(self, poses: np.ndarray, noise_m: float = 0.05, noise_deg: float = 0.5, seed: int = 0):
        self.poses = np.asarray(poses)
        self.noise_m, self.noise_deg = noise_m, noise_deg
        self._rng = np.random.default_rng(seed)

    def __call__(self, a: Keyframe, b: Keyframe, guess: np.ndarray) -> Closure:
        truth = relative_pose(self.poses[a.frame], self.poses[b.frame])
        noise = se3(rpy_matrix(*np.radians(self._rng.normal(0, self.noise_deg, 3))),
                    self._rng.normal(0, self.noise_m, 3))
        return Closure(truth @ noise, 1.0, "ground_truth")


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


def run_slam(scans: Iterable[tuple[float, np.ndarray]], pipeline: SlamPipeline,
             ground_truth: np.ndarray | None = None, total: int | None = None,
             progress: bool = True) -> SlamResult:
    """Feed ``(timestamp, points)`` scans through the pipeline with a live progress bar.

    With ground truth (one pose per scan) the bar shows the current ATE and every loop is checked.
    """
    from tqdm import tqdm

    from findernet.eval.trajectory import ate_rmse

    times = []
    bar = tqdm(scans, total=total, desc="slam", unit="scan", disable=not progress)
    for timestamp, points in bar:
        keyframes_before = len(pipeline.keyframes)
        pipeline.step(points, timestamp)
        times.append(timestamp)
        if progress and len(pipeline.keyframes) != keyframes_before:
            postfix = {"keyframes": len(pipeline.keyframes), "loops": len(pipeline.accepted_loops())}
            if ground_truth is not None and len(times) >= 3:
                postfix["ATE"] = f"{ate_rmse(pipeline.trajectory(), ground_truth[: len(times)]):.2f}m"
            bar.set_postfix(postfix)
    bar.close()
    if ground_truth is not None and len(ground_truth) != len(times):
        raise ConfigError(f"run_slam: {len(ground_truth)} ground-truth poses for {len(times)} scans")
    keyframe_frames = np.array([k.frame for k in pipeline.keyframes], dtype=np.int64)
    result = SlamResult(np.stack(pipeline.odometry_poses), pipeline.trajectory(), np.asarray(times, np.float64),
                        keyframe_frames, list(pipeline.loops), np.asarray(pipeline.backend_ms),
                        np.asarray(pipeline.loop_ms), pipeline, ground_truth)
    if ground_truth is not None:
        result.loop_correct = [loop_is_correct(r, keyframe_frames, ground_truth) for r in result.loops]
    return result
