"""Loop closure on top of the odometry a robot already runs, fed frame by frame.

``LoopCloser.add(points, odometry_pose, stamp)`` takes each scan with the pose the user's odometry
(FAST-LIO2, LIO-SAM, KISS-ICP, a wheel/IMU filter) gave it, in any frame, and returns the loops accepted at
that frame; ``optimized_poses()`` is every frame's corrected pose. It is ``slam.SlamPipeline`` with an
odometry adapter that returns the given pose, so keyframing, FinderNet loops, verification and iSAM2 are
those of ``findernet slam --odometry FILE``. See docs/odometry.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from findernet.odometry import OdometryHealthConfig
from findernet.slam import FinderNetLoops, LoopRecord, SlamConfig, SlamPipeline


@dataclass(frozen=True)
class Loop:
    """A loop accepted into the pose graph: this frame is back at ``matched_frame``.

    ``transform`` maps points of ``frame`` into the sensor frame of ``matched_frame`` (T_matched,frame,
    ``geometry.relative_pose`` convention); ``fitness`` is the closure's quality in [0, 1] and
    ``place_distance`` the network's distance of the two places (small = same place).
    """

    frame: int
    matched_frame: int
    transform: np.ndarray
    fitness: float
    place_distance: float


class _GivenPose:
    """Odometry adapter: returns the pose the caller handed to ``LoopCloser.add`` for this scan."""

    residual_m = None  # registers nothing: the residual health check is skipped
    pose: np.ndarray

    def step(self, points: np.ndarray | None, timestamp: float) -> np.ndarray:
        return self.pose


class LoopCloser:
    """FinderNet loop closures over your own odometry, one scan at a time.

    ``model``: a shipped configuration (``cpu`` | ``paper``) or a loaded FinderNet; ``threshold``: place
    distance of a loop (default the detector's calibrated one); ``config`` / ``health``: as ``findernet slam``.
    """

    def __init__(
        self,
        model="cpu",
        config: SlamConfig = SlamConfig(),
        health: OdometryHealthConfig = OdometryHealthConfig(),
        device: str = "cpu",
        threshold: float | None = None,
        closure_dem: str = "raw",
        dyt_yaw: bool = True,
    ):
        if isinstance(model, str):
            from findernet.models import load_model

            model = load_model(model, device=device)
        loops = FinderNetLoops(model, threshold, closure_dem=closure_dem, dyt_yaw=dyt_yaw)
        self._odometry = _GivenPose()
        self.pipeline = SlamPipeline(self._odometry, loops, loops, config=config, health=health)

    def add(self, points: np.ndarray | None, odometry_pose: np.ndarray, stamp: float, gravity=None) -> list[Loop]:
        """Add one scan (N x 4 sensor-frame points; None: a scan that could not be read, posed by the odometry
        alone) with its odometry pose (4 x 4, any fixed frame) and time in seconds, and optionally its IMU's up
        direction in the sensor frame (levelling then never takes a wall for the ground); returns the loops this
        frame closed. SlamError for a pose that is not a finite rigid motion, as ``findernet slam``."""
        self._odometry.pose = odometry_pose
        before = len(self.pipeline.loops)
        self.pipeline.step(points, stamp, gravity)
        return [self._loop(r) for r in self.pipeline.loops[before:] if r.status == "accepted"]

    def optimized_poses(self) -> np.ndarray:
        """K x 4 x 4: every frame added so far, corrected by the loops, in the odometry's frame."""
        return self.pipeline.trajectory() if self.pipeline.odometry_poses else np.zeros((0, 4, 4))

    def loops(self) -> list[Loop]:
        """Every loop still in the graph (a later frame's optimum can drop an earlier one as an outlier)."""
        return [self._loop(r) for r in self.pipeline.accepted_loops()]

    def _loop(self, record: LoopRecord) -> Loop:
        keyframes = self.pipeline.keyframes
        return Loop(
            keyframes[record.b].frame,
            keyframes[record.a].frame,
            record.transform.copy(),
            record.fitness,
            record.place_distance,
        )
