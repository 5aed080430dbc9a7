"""LiDAR SLAM with FinderNet loop closures (seed 7.3, the LIO-SAM integration) on a GTSAM iSAM2 graph.

``SlamPipeline.step(points, timestamp)`` runs one scan through: odometry -> keyframe decision -> loop candidates
near the current estimate -> learned place distance -> closure -> verification -> robust loop factor -> iSAM2
(``slam.pipeline``). Loop detection and closure are injected (``LoopProposer`` and ``PairCloser``) so the back-end
can be tested with ground-truth loops and planted false ones, and the FinderNet ones plugged in by
``FinderNetLoops`` (``slam.loops``). The odometry is KISS-ICP, the user's own trajectory (``--odometry FILE``, KITTI
or TUM) or drifted ground truth (``make_odometry``, ``slam.sources``); every step is checked by ``OdometryHealth``.
The per-frame API over this pipeline is ``findernet.loop_closer.LoopCloser``; ``findernet.apps.slam`` runs it over
a whole source and writes the outputs.
"""

from findernet.slam.config import (
    CHI2_6DOF_999,
    DRIFT_BOUND_SIGMAS,
    KERNELS,
    CandidateSearch,
    Closure,
    GraphKeyframe,
    LoopProposer,
    LoopRecord,
    PairCloser,
    SlamConfig,
)
from findernet.slam.health import OdometryHealth
from findernet.slam.loops import FinderNetLoops, GroundTruthCloser, GroundTruthProposer, make_loops
from findernet.slam.pipeline import SlamPipeline
from findernet.slam.sources import ODOMETRY_KINDS, SlamSource, make_odometry, odometry_from_file, open_source

__all__ = [
    "CHI2_6DOF_999",
    "DRIFT_BOUND_SIGMAS",
    "KERNELS",
    "ODOMETRY_KINDS",
    "CandidateSearch",
    "Closure",
    "FinderNetLoops",
    "GraphKeyframe",
    "GroundTruthCloser",
    "GroundTruthProposer",
    "LoopProposer",
    "LoopRecord",
    "OdometryHealth",
    "PairCloser",
    "SlamConfig",
    "SlamPipeline",
    "SlamSource",
    "make_loops",
    "make_odometry",
    "odometry_from_file",
    "open_source",
]
