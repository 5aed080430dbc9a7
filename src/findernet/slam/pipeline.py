"""The SLAM back-end: ``SlamPipeline.step(points, timestamp)`` runs one scan through odometry -> keyframe decision ->
loop candidates near the current estimate -> learned place distance -> closure -> verification -> robust loop
factor -> iSAM2 (GTSAM).

Frames: every pose is a sensor pose in the odometry / map frame; a loop measurement ``T_ab`` maps points of
keyframe b into keyframe a (``geometry.relative_pose`` convention), the ``BetweenFactorPose3(a, b, T_ab)``
measurement. A GTSAM failure (RuntimeError from iSAM2) never escapes: the loop that caused it is dropped and the
graph rebuilt from its factors, or, when even that fails, a ``SlamError`` stops the run.

One module over 400 lines: ``SlamPipeline`` is one class over one iSAM2 graph, whose keyframing, loop gating
and rebuilds share the graph, its estimate and its noise models.
"""

from __future__ import annotations

import time

import numpy as np

from findernet.errors import ConfigError, SlamError
from findernet.geometry import relative_pose, se3_inverse
from findernet.odometry import OdometryHealthConfig, check_pose
from findernet.slam.config import (
    DRIFT_BOUND_SIGMAS,
    CandidateSearch,
    GraphKeyframe,
    LoopProposer,
    LoopRecord,
    PairCloser,
    SlamConfig,
)
from findernet.slam.health import OdometryHealth


class SlamPipeline:
    """KISS-ICP-style top-level object: feed scans to ``step``; read ``trajectory()`` and ``loops``."""

    def __init__(
        self,
        odometry,
        proposer: LoopProposer | None = None,
        closer: PairCloser | None = None,
        config: SlamConfig = SlamConfig(),
        health: OdometryHealthConfig = OdometryHealthConfig(),
    ):
        import gtsam

        if (proposer is None) != (closer is None):
            raise ConfigError("SlamPipeline: give both a loop proposer and a closer, or neither")
        self.odometry = odometry
        self.proposer = proposer
        self.closer = closer
        self.config = config
        self.threshold = (
            config.distance_threshold
            if config.distance_threshold is not None
            else (proposer.threshold if proposer is not None else float("inf"))
        )
        self.keyframes: list[GraphKeyframe] = []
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
        self._estimate = np.zeros((0, 4, 4))  # optimized keyframe poses

    # ------------------------------------------------------------------ the algorithm, one scan
    def step(self, points: np.ndarray | None, timestamp: float, gravity=None) -> np.ndarray:
        """Process one scan; returns its current best pose estimate in the map frame. ``points`` None: a scan
        that could not be read, posed by the odometry's prediction alone and never a keyframe. ``gravity``: the
        IMU's up direction in the sensor frame, which the keyframe is then levelled by."""
        # 1. Odometry: the scan's pose in the odometry frame, its step checked for divergence.
        frame = len(self.odometry_poses)
        if points is None and not self.keyframes:
            raise SlamError(f"scan {frame} (t={timestamp}) cannot be read, and the map starts at a readable scan")
        pose = check_pose(self.odometry.step(points, timestamp), f"odometry at frame {frame} (t={timestamp})")
        path_before = self._path_length
        if self.odometry_poses:
            self.health.check(
                frame,
                self.odometry_poses[-1],
                pose,
                float(timestamp) - self._last_timestamp,
                getattr(self.odometry, "residual_m", None),
            )
            self._path_length += float(np.linalg.norm(pose[:3, 3] - self.odometry_poses[-1][:3, 3]))
        self.odometry_poses.append(pose)
        self._last_timestamp = float(timestamp)

        # 2. Keyframe decision: enough motion since the last keyframe (or the very first scan).
        if points is None or not self._is_keyframe(pose):
            self._frame_keyframe.append(self.keyframes[-1].id)
            return self._map_pose(len(self.odometry_poses) - 1)
        keyframe = GraphKeyframe(
            len(self.keyframes),
            len(self.odometry_poses) - 1,
            float(timestamp),
            np.asarray(points),
            pose,
            self._path_length,
            None if gravity is None else np.asarray(gravity, dtype=np.float64),
        )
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
                proposals = [
                    (candidates[i], float(distances[i]), search.sources[i])
                    for i in order
                    if np.isfinite(distances[i]) and distances[i] <= self.threshold
                ]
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
                record = self.add_loop(
                    candidate.id,
                    keyframe.id,
                    closure.transform,
                    closure.fitness,
                    place_distance,
                    verified=closure.accepted,
                    optimize=False,
                )
                record.search_radius, record.source = search.radius, source
                records.append(record)
            if any(r.status == "accepted" for r in records):
                self._optimize_loops(records)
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
        return bool(
            np.linalg.norm(motion[:3, 3]) >= self.config.keyframe_distance or yaw >= self.config.keyframe_yaw_deg
        )

    def _add_keyframe(self, keyframe: GraphKeyframe) -> None:
        """A new node: a prior on the first, an odometry BetweenFactorPose3 from the previous one after."""
        gtsam = self._gtsam
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        previous = self.keyframes[-1] if self.keyframes else None
        self._add_odometry_factor(graph, previous, keyframe)
        initial = (
            keyframe.odometry_pose
            if previous is None
            else (self._estimate[previous.id] @ relative_pose(previous.odometry_pose, keyframe.odometry_pose))
        )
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

    def _add_odometry_factor(self, graph, previous: GraphKeyframe | None, keyframe: GraphKeyframe) -> None:
        """The first keyframe's prior, or the odometry BetweenFactorPose3 from the previous keyframe."""
        gtsam = self._gtsam
        key = gtsam.symbol("x", keyframe.id)
        if previous is None:
            prior = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
            graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(keyframe.odometry_pose), prior))
            return
        increment = relative_pose(previous.odometry_pose, keyframe.odometry_pose)
        graph.add(
            gtsam.BetweenFactorPose3(
                gtsam.symbol("x", previous.id),
                key,
                gtsam.Pose3(increment),
                self._odometry_noise(keyframe.path_length - previous.path_length),
            )
        )

    def _loop_factor(self, record: LoopRecord):
        gtsam = self._gtsam
        noise = self._loop_noise() if record.robust else gtsam.noiseModel.Diagonal.Sigmas(self._loop_sigmas())
        return gtsam.BetweenFactorPose3(
            gtsam.symbol("x", record.a), gtsam.symbol("x", record.b), gtsam.Pose3(record.transform), noise
        )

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
            raise SlamError(
                f"the pose graph cannot be solved at keyframe {self.keyframes[-1].id} "
                f"(frame {self.keyframes[-1].frame}): {exc}"
            ) from exc
        for record, index in zip(loops, list(indices)[len(self.keyframes) :], strict=True):
            record.factor_index = int(index)

    def _odometry_noise(self, length: float):
        """Diagonal noise of an odometry increment: a random walk, variance proportional to length."""
        c = self.config
        root = np.sqrt(max(length, 0.0))
        rotation = np.radians(max(c.odometry_sigma_deg * root, c.odometry_sigma_floor_deg))
        translation = max(c.odometry_sigma_m * root, c.odometry_sigma_floor_m)
        return self._gtsam.noiseModel.Diagonal.Sigmas(np.array([rotation] * 3 + [translation] * 3))

    def drift_since_loop(self, keyframe: GraphKeyframe) -> float:
        """Metres the odometry travelled to ``keyframe`` since the last accepted loop (from the start before one)."""
        return max(keyframe.path_length - self._last_loop_path, 0.0)

    def search_radius(self, query: GraphKeyframe) -> float:
        """The candidate region's radius: loop_radius grown by loop_radius_growth per metre of drift_since_loop."""
        c = self.config
        return min(c.loop_radius + c.loop_radius_growth * self.drift_since_loop(query), c.loop_radius_max)

    def candidates(self, query: GraphKeyframe) -> CandidateSearch:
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
            best = [
                int(pool[i])
                for i in np.argsort(-similarity, kind="stable")[: c.descriptor_candidates]
                if np.isfinite(similarity[i])
            ]
            new = [i for i in best if i not in picked]
            picked += new
            sources += [source] * len(new)
        return CandidateSearch(radius, [old[i] for i in picked], sources)

    def add_loop(
        self,
        a: int,
        b: int,
        transform: np.ndarray,
        fitness: float = 1.0,
        place_distance: float = float("nan"),
        verified: bool = True,
        optimize: bool = True,
    ) -> LoopRecord:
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
        record = LoopRecord(a, b, np.asarray(transform, dtype=np.float64), float(fitness), place_distance, "accepted")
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
        if optimize:
            self._optimize_loops([record])
        return record

    def _loop_noise(self):
        gtsam = self._gtsam
        c = self.config
        base = gtsam.noiseModel.Diagonal.Sigmas(self._loop_sigmas())
        if c.kernel == "none":
            return base
        estimator = (
            gtsam.noiseModel.mEstimator.Cauchy.Create(c.kernel_scale)
            if c.kernel == "cauchy"
            else gtsam.noiseModel.mEstimator.DCS.Create(c.kernel_scale)
        )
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
        covariance = (
            jacobian_a @ joint.at(key_a, key_a) @ jacobian_a.T
            + jacobian_a @ joint.at(key_a, key_b) @ jacobian_b.T
            + jacobian_b @ joint.at(key_b, key_a) @ jacobian_a.T
            + joint.at(key_b, key_b)
            + np.diag(self._loop_sigmas() ** 2 + self._drift_sigmas(b) ** 2)
        )
        return float(innovation @ np.linalg.solve(covariance, innovation))

    def _optimize_loops(self, new: list[LoopRecord]) -> None:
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
                self._isam.update(
                    self._gtsam.NonlinearFactorGraph(), self._gtsam.Values(), [r.factor_index for r in outliers]
                )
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
        """Optimized sensor pose of every scan so far: each rides on its keyframe's optimized pose."""
        return np.stack([self._map_pose(frame) for frame in range(len(self.odometry_poses))])

    def keyframe_poses(self) -> np.ndarray:
        return self._estimate.copy()

    def accepted_loops(self) -> list[LoopRecord]:
        return [r for r in self.loops if r.status == "accepted"]

    def graph_edges(self):
        """(i, j, T_ij, information 6 x 6 in g2o's translation-first order) of odometry and accepted loops."""
        for previous, keyframe in zip(self.keyframes, self.keyframes[1:], strict=False):
            sigmas = self._odometry_noise(keyframe.path_length - previous.path_length).sigmas()
            yield (
                previous.id,
                keyframe.id,
                relative_pose(previous.odometry_pose, keyframe.odometry_pose),
                _g2o_information(sigmas),
            )
        for record in self.accepted_loops():
            yield record.a, record.b, record.transform, _g2o_information(self._loop_sigmas())


def _g2o_information(sigmas: np.ndarray) -> np.ndarray:
    """GTSAM's (rotation, translation) sigmas as a g2o (translation, rotation) information matrix."""
    return np.diag(1.0 / np.concatenate([sigmas[3:], sigmas[:3]]) ** 2)
