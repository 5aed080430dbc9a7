"""Typed errors: every failure findernet reports on bad input is one of these."""

from __future__ import annotations


class FinderNetError(Exception):
    """Base class of all errors findernet raises on purpose."""


class ScanReadError(FinderNetError):
    """A point-cloud file could not be read: names the file and the problem."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class UnsupportedFormatError(ScanReadError):
    """No reader is registered for the file's extension."""


class SequenceError(FinderNetError):
    """A sequence folder does not follow the KITTI layout (docs/sequence-format.md)."""


class InvalidScanError(FinderNetError):
    """A cloud is empty, too small or otherwise unusable for the pipeline."""


class NoGroundPlaneError(FinderNetError):
    """Canonicalization found no plausible ground plane below the sensor."""


class AmbiguousGroundError(NoGroundPlaneError):
    """Canonicalization found a plane, but not one it can be sure is the ground (too little of the cloud on it, a
    better plane across it, or the scene spreading far from it)."""


class CheckpointError(FinderNetError):
    """Model weights are missing, truncated, mis-shaped or from another configuration."""


class DatabaseError(FinderNetError):
    """The place database is empty, corrupted or from another version."""


class WireFormatError(FinderNetError):
    """A multi-robot message is malformed, oversized or fails its checksum."""


class ConfigError(FinderNetError):
    """A parameter is out of range or unknown."""


class ClosureError(FinderNetError):
    """Two inputs cannot be registered: mismatched or empty DEM grids, unusable clouds."""


class CorruptRecordError(DatabaseError):
    """Records of a place database fail their checksum or cannot be read; names them, others stay usable."""

    def __init__(self, path, record_ids, missing_slots, message: str):
        self.path = str(path)
        self.record_ids = list(record_ids)
        self.missing_slots = list(missing_slots)
        super().__init__(message)


class ShapeMismatchError(ConfigError):
    """An array (DEM, latent) does not have the shape the model configuration expects."""


class BagTopicError(ScanReadError):
    """A ROS bag lacks the requested topic, or the topic does not carry the message type asked for
    (sensor_msgs/PointCloud2 for scans; nav_msgs/Odometry or geometry_msgs/PoseStamped for odometry)."""


class AgentError(FinderNetError):
    """A multi-robot agent cannot run: its robot id is already taken, or its network options are invalid."""


class KeyFileError(ConfigError):
    """A signing key or trust file is missing, malformed, or readable by other users."""


class SignatureError(FinderNetError):
    """A multi-robot message is unsigned, signed by a robot outside the trust list, or fails verification."""


class SlamError(FinderNetError):
    """SLAM cannot go on: odometry gave an invalid pose, or the pose graph cannot be solved."""
