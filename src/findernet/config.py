"""Configuration objects of the front-end stages; each stage takes exactly one of these."""

from __future__ import annotations

import math
import typing
from dataclasses import asdict, dataclass, fields

from findernet.errors import ConfigError


class Config:
    """The base of every configuration: built from a (partial) dict with unknown keys rejected, dumped to one.

    Nested configurations and tuples round-trip: ``from_dict`` builds a field typed as a ``Config`` from its dict
    and a tuple field from a list; ``to_dict`` writes them back as a dict and a list (YAML- and JSON-ready).
    """

    @classmethod
    def from_dict(cls, values: dict | None = None):
        values = dict(values or {})
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ConfigError(f"{cls.__name__}: unknown keys {unknown}; known: {sorted(known)}")
        hints = typing.get_type_hints(cls)
        for name, value in values.items():
            kind = typing.get_origin(hints[name]) or hints[name]
            if isinstance(kind, type) and issubclass(kind, Config) and isinstance(value, dict):
                values[name] = kind.from_dict(value)
            elif kind is tuple and isinstance(value, list):
                values[name] = tuple(value)
        return cls(**values)

    def to_dict(self) -> dict:
        return _plain(asdict(self))


def _plain(value):
    """Tuples as lists, all the way down: what JSON and YAML write."""
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(item) for item in value]
    return value


@dataclass(frozen=True)
class CanonicalConfig(Config):
    """Ground-plane canonicalization (seed 7.5.1): RANSAC, then a least-squares refit near the sensor."""

    ransac_hypotheses: int = 256
    ransac_sample: int = 2048  # points scored per hypothesis
    fit_points: int = 30000  # random subset of the cloud used for both fits
    inlier_threshold: float = 0.15  # m, coarse RANSAC
    fine_threshold: float = 0.08  # m, least-squares refit
    fit_radius: float = 15.0  # m, ground candidates around the sensor's foot
    max_range: float = 60.0  # m, points beyond are ignored for the fit
    max_tilt_deg: float = 80.0  # normals further from sensor z are not ground (60 deg roll + 60 deg pitch = 75.5 deg)
    gravity_tolerance_deg: float = 15.0  # with an IMU's gravity: normals further from it are not ground (slopes pass)
    min_height: float = 0.2  # m, the sensor must be at least this far above the plane
    min_inliers: int = 200
    min_inlier_share: float = 0.03  # ... or this share of the fitted points, whichever is fewer (sparse clouds)
    lowest_plane_support: float = 0.5  # a plane this well supported (vs the best) and lower is the ground
    below_margin: float = 1.0  # m, points further beneath a plane hypothesis count against it
    # Ground, not a wall: the 90th percentile of the scene's distance from a hypothesis may exceed the flattest
    # well-supported hypothesis's (score >= flat_contender_support x best) by at most flat_ratio x it + flat_margin.
    flat_contender_support: float = 0.3
    flat_ratio: float = 1.5
    flat_margin: float = 1.0  # m
    min_points: int = 100
    # Without an IMU, refuse a scan (AmbiguousGroundError) when fewer than min_ground_share of its fitted points lie
    # within inlier_threshold of the ground found, when a hypothesis across it (> 30 deg) over which the scene is at
    # least as flat has more than max_rival_support x its RANSAC support, or when a tenth of the scene lies farther
    # than max_scene_spread from it. Chosen on development scans (benchmarks/levelling_dev.py, 5,087 scans): 20
    # refused, all 5 levelled on a wall and 12 of the 23 > 5 deg off among them.
    refuse_ambiguous: bool = True
    min_ground_share: float = 0.04
    max_rival_support: float = 0.4
    max_scene_spread: float = 30.0  # m
    seed: int = 0

    def __post_init__(self):
        if not (0 <= self.min_ground_share < 1 and self.max_rival_support > 0 and self.max_scene_spread > 0):
            raise ConfigError(
                "CanonicalConfig: 0 <= min_ground_share < 1, max_rival_support > 0 and max_scene_spread > 0 required"
            )
        if self.ransac_hypotheses < 1 or self.ransac_sample < 3:
            raise ConfigError("CanonicalConfig: ransac_hypotheses >= 1 and ransac_sample >= 3 required")
        if not (0 < self.fine_threshold and 0 < self.inlier_threshold and 0 < self.fit_radius):
            raise ConfigError("CanonicalConfig: thresholds and fit_radius must be positive")
        if not (0 < self.flat_contender_support <= 1 and self.flat_ratio >= 1 and self.flat_margin >= 0):
            raise ConfigError("CanonicalConfig: 0 < flat_contender_support <= 1, flat_ratio >= 1, flat_margin >= 0")
        if not 0 < self.gravity_tolerance_deg < 90:
            tolerance = self.gravity_tolerance_deg
            raise ConfigError(f"CanonicalConfig: gravity_tolerance_deg must be in (0, 90), got {tolerance}")
        if not 0 <= self.min_inlier_share < 1:
            raise ConfigError(f"CanonicalConfig: min_inlier_share must be in [0, 1), got {self.min_inlier_share}")


@dataclass(frozen=True)
class SubmapConfig(Config):
    """Keyframes from several scans (``findernet.submap``): the keyframe's scan and ``scans - 1`` earlier ones (or,
    ``centred``, earlier and later ones), ``step`` scans apart, merged in its frame by the robot's own poses. On
    ground-truth poses (simulated or surveyed), a drift merges by them with an odometry's error injected instead
    (``findernet.odometry.DriftedOdometry``, seeded by ``drift_seed``), so that experiments do not merge
    by exact poses a robot never has."""

    scans: int = 1  # scans merged per keyframe, the newest included (1: the scan alone)
    step: int = 1  # scans between two merged scans
    # True: scans on both sides of the keyframe's own (half of them later), so that a place is seen from where the
    # robot came and where it went, whatever the direction of travel; made once the later scans exist (offline, or
    # submap.scans_after scans late)
    centred: bool = False
    drift: float = 0.0  # fraction of the distance travelled (0.01 = 1 %); no drift at all: the poses as given
    yaw_drift_deg_per_m: float | None = None  # heading drift; None: DriftedOdometry's default for ``drift``
    scale_drift: float = 0.0  # every step this fraction too long (0.01: a 1 % scale error)
    drift_seed: int = 0

    def __post_init__(self):
        if self.scans < 1 or self.step < 1:
            raise ConfigError(f"SubmapConfig: scans and step must be >= 1, got {self.scans} and {self.step}")
        yaw = self.yaw_drift_deg_per_m
        if not (0 <= self.drift < 1 and (yaw is None or 0 <= yaw < 1) and 0 <= self.scale_drift < 1):
            raise ConfigError(
                f"SubmapConfig: drift and scale_drift must be in [0, 1) and yaw_drift_deg_per_m in [0, 1) deg/m, got "
                f"{self.drift}, {self.scale_drift} and {yaw}"
            )

    @property
    def drifted(self) -> bool:
        """Whether submaps are merged by poses with an odometry's drift injected (``odometry.merge_poses``)."""
        return bool(self.drift or self.yaw_drift_deg_per_m or self.scale_drift)


# Cells per side of the largest DEM: 4096^2 float32 heights are 64 MiB, a few of them held at once.
MAX_DEM_SIZE = 4096


@dataclass(frozen=True)
class DEMConfig(Config):
    """Digital Elevation Map (docs/dem.md): max height above ground per cell of a square grid."""

    size: int = 500  # cells per side
    resolution: float = 0.1  # m per cell
    height_reference: str = "local"  # "plane": above the fitted plane; "local": above a local ground grid
    ground_cell: float = 1.0  # m, block of the local ground grid
    max_height: float = 25.0  # m, heights are clipped to this

    def __post_init__(self):
        if not 8 <= self.size <= MAX_DEM_SIZE or self.size % 4:
            raise ConfigError(f"DEMConfig: size must be a multiple of 4 in 8..{MAX_DEM_SIZE}, got {self.size}")
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ConfigError(f"DEMConfig: resolution must be a positive number, got {self.resolution}")
        if not (
            math.isfinite(self.ground_cell)
            and self.ground_cell > 0
            and math.isfinite(self.max_height)
            and self.max_height > 0
        ):
            raise ConfigError("DEMConfig: ground_cell and max_height must be positive numbers")
        if self.height_reference not in ("plane", "local"):
            raise ConfigError(f"DEMConfig: height_reference must be 'plane' or 'local', got {self.height_reference!r}")

    @property
    def radius(self) -> float:
        """Half the side of the grid in metres (25 m for the 500 x 0.1 m default)."""
        return self.size * self.resolution / 2.0
