"""Two-stage loop detection against a PlaceDatabase (the package front): ``LoopDetector`` with its index and
configuration, and ``detect_sequence``, which runs a whole sequence through one, resumably."""

from findernet.detect.config import FRONT_END, STAGES, DetectionConfig, Match, QueryTimings
from findernet.detect.detector import LoopDetector
from findernet.detect.index import INDEX_FILE, IndexConfig
from findernet.detect.sequence import SKIPPABLE, SequenceRun, SkippedScan, detect_sequence, detection_settings
from findernet.detect.verification import Verification, pick_verified, verify_candidates

__all__ = [
    "FRONT_END",
    "INDEX_FILE",
    "SKIPPABLE",
    "STAGES",
    "DetectionConfig",
    "IndexConfig",
    "LoopDetector",
    "Match",
    "QueryTimings",
    "SequenceRun",
    "SkippedScan",
    "Verification",
    "detect_sequence",
    "detection_settings",
    "pick_verified",
    "verify_candidates",
]
