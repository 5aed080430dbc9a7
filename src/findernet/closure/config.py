"""The closure's configuration and its results: ClosureConfig, LoopClosure (the pose and its verdict) and
DemRegistration (the planar motion found on two DEMs)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from findernet.config import Config
from findernet.errors import ConfigError
from findernet.geometry import matrix_rpy, rpy_matrix, se3


@dataclass(frozen=True)
class ClosureConfig(Config):
    """Parameters of DEM registration, GICP refinement and loop verification."""

    angle_bins: int = 360  # polar bins of the magnitude spectrum over 180 deg (sub-bin by a parabola)
    spectrum_band: tuple[float, float] = (0.1, 0.9)  # radial band used for the yaw, fractions of Nyquist
    frequency_limit: float | None = None  # registration uses only frequencies below this fraction of Nyquist
    decoded_frequency_limit: float = 0.2  # the limit on decoded DEMs (their 4-cell up-sampling artefacts)
    # 0: a yaw prior (the DYT's) is the registration's yaw; > 0: Fourier-Mellin searches this half-width around
    # it and the phase correlation picks the yaw or its half-turn (findernet.closure.registration says why 0: the
    # search DYT; with the polar or spectral DYT, whose yaws flip more often, 20 is what was used before)
    yaw_window_deg: float = 0.0
    upsample: int = 10  # sub-cell grid of the phase-correlation peak (then a parabola)
    structure_height: float = 0.3  # m; DEM cells / points above this are structure, not ground
    height_tolerance: float = 0.5  # m; two structure cells agree when their heights differ less
    min_dem_fitness: float = 0.25  # DEM-only loops with a lower structure agreement are rejected ...
    min_psr: float = 12.0  # ... and so are those with a less distinct correlation peak (peak-to-sidelobe)
    icp: bool = True
    icp_method: str = "GICP"  # small_gicp registration type: ICP, PLANE_ICP, GICP, VGICP
    icp_voxel: float = 0.25  # m, downsampling before GICP
    icp_max_range: float = 40.0  # m, points farther from their sensor are not used by GICP
    icp_max_correspondence: float = 1.0  # m
    icp_max_iterations: int = 30
    fitness_distance: float = 0.3  # m, a structure point of b is an inlier within this of a's
    fitness_range: float = 30.0  # m, structure scored within this horizontal range of both sensors
    min_icp_fitness: float = 0.45  # GICP loops with a lower structure inlier ratio are rejected
    num_threads: int = 1

    def __post_init__(self):
        if self.angle_bins < 36:
            raise ConfigError(f"ClosureConfig: angle_bins must be >= 36, got {self.angle_bins}")
        low, high = self.spectrum_band
        if not 0.0 <= low < high <= 1.0:
            raise ConfigError(f"ClosureConfig: spectrum_band needs 0 <= low < high <= 1, got {self.spectrum_band}")
        limits = [self.decoded_frequency_limit] + ([self.frequency_limit] if self.frequency_limit is not None else [])
        if any(limit <= low for limit in limits):
            raise ConfigError(f"ClosureConfig: frequency limits {limits} must exceed spectrum_band's low edge {low}")
        if self.upsample < 1 or self.yaw_window_deg < 0:
            raise ConfigError("ClosureConfig: upsample >= 1 and yaw_window_deg >= 0 required")
        if self.icp_method not in ("ICP", "PLANE_ICP", "GICP", "VGICP"):
            raise ConfigError(f"ClosureConfig: icp_method is one of ICP PLANE_ICP GICP VGICP, not {self.icp_method!r}")
        positive = (
            "icp_voxel",
            "icp_max_range",
            "icp_max_correspondence",
            "fitness_distance",
            "fitness_range",
            "height_tolerance",
        )
        bad = [name for name in positive if getattr(self, name) <= 0]
        if bad:
            raise ConfigError(f"ClosureConfig: {', '.join(bad)} must be positive")


@dataclass(frozen=True)
class LoopClosure:
    """A relative pose T (4 x 4, maps points of scan b into sensor frame a) and how far to trust it.

    ``stage`` is "dem" (DEM registration only) or "icp" (GICP-refined); ``fitness`` is that stage's
    verification score (DEM structure agreement, or the GICP structure inlier ratio) and ``accepted``
    whether it passed the stage's threshold. ``T_dem`` keeps the DEM-only pose when ICP refined it.
    """

    T: np.ndarray
    yaw: float  # radians, yaw of the canonical-frame motion (DEM registration)
    fitness: float
    stage: str
    accepted: bool
    T_dem: np.ndarray
    dem_fitness: float
    peak: float  # phase-correlation peak of the chosen yaw, in (0, 1]
    psr: float  # its peak-to-sidelobe ratio (standard deviations above the rest of the surface)
    translation_xy: tuple[float, float]  # m, canonical-frame translation from the DEM
    yaw_prior: float | None = None
    icp_iterations: int = 0

    @property
    def xyzrpy(self) -> tuple[float, float, float, float, float, float]:
        """(x, y, z) in metres and (roll, pitch, yaw) in degrees of T."""
        roll, pitch, yaw = matrix_rpy(self.T[:3, :3])
        x, y, z = self.T[:3, 3]
        return float(x), float(y), float(z), float(np.degrees(roll)), float(np.degrees(pitch)), float(np.degrees(yaw))

    def to_dict(self) -> dict:
        x, y, z, roll, pitch, yaw = self.xyzrpy
        return {
            "T": np.round(self.T, 9).tolist(),
            "x_m": x,
            "y_m": y,
            "z_m": z,
            "roll_deg": roll,
            "pitch_deg": pitch,
            "yaw_deg": yaw,
            "stage": self.stage,
            "fitness": self.fitness,
            "accepted": self.accepted,
            "dem_fitness": self.dem_fitness,
            "peak": self.peak,
            "psr": self.psr,
            "T_dem": np.round(self.T_dem, 9).tolist(),
            "yaw_prior_deg": None if self.yaw_prior is None else float(np.degrees(self.yaw_prior)),
            "icp_iterations": self.icp_iterations,
        }


@dataclass(frozen=True)
class DemRegistration:
    """Planar motion of the canonical frames found on the DEMs: p_a = Rz(yaw) p_b + (tx, ty)."""

    yaw: float
    translation: np.ndarray  # (tx, ty) metres
    peak: float
    fitness: float
    psr: float  # peak-to-sidelobe ratio of the phase correlation

    @property
    def matrix(self) -> np.ndarray:
        return se3(rpy_matrix(0.0, 0.0, self.yaw), [self.translation[0], self.translation[1], 0.0])


def decoded_config(config: ClosureConfig) -> ClosureConfig:
    """The configuration for DEMs the autoencoder reconstructed: frequencies below decoded_frequency_limit."""
    if config.frequency_limit is not None:
        return config
    return replace(config, frequency_limit=config.decoded_frequency_limit)
