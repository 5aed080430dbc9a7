"""Loop closure (seed 3.5, 7.3, 7.5.3): the 6-DOF relative pose of two scans from their (decoded) DEMs.

* yaw: DYT's estimate when a model gave one, otherwise a Fourier-Mellin estimate on the DEMs (the
  magnitude spectrum is translation-invariant; correlating it in polar coordinates gives the yaw
  modulo 180 deg, and phase correlation picks theta or theta + 180 deg). Either way it is refined
  on the DEM by maximising the phase-correlation peak.
* x, y: windowed phase correlation of the yaw-aligned DEMs, sub-cell by an upsampled DFT around the peak.
* z, roll, pitch: from the two canonicalisations (both ground planes are z = 0 of their canonical frame).

The result maps points of scan b into the sensor frame of scan a, i.e. ``relative_pose(pose_a, pose_b)``.
Optionally GICP (``small_gicp``) refines it on the raw clouds; a fitness on the non-ground structure
verifies the loop, so that two unrelated scans are rejected rather than "registered".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from findernet.config import _Config
from findernet.errors import ClosureError, ConfigError, InvalidScanError
from findernet.geometry import rpy_matrix, se3, se3_inverse, transform_points, wrap_angle


@dataclass(frozen=True)
class ClosureConfig(_Config):
    """Parameters of DEM registration, GICP refinement and loop verification."""

    angle_bins: int = 360  # polar bins of the magnitude spectrum over 180 deg
    spectrum_band: tuple[float, float] = (0.05, 0.8)  # radial band used, as fractions of Nyquist
    yaw_window_deg: float = 20.0  # search half-width around a yaw prior (from DYT)
    refine_step_deg: float = 0.5  # step of the peak-height parabola that refines the yaw
    upsample: int = 20  # sub-cell factor of the phase-correlation peak
    structure_height: float = 0.3  # m; DEM cells / points above this are structure, not ground
    height_tolerance: float = 0.5  # m; two structure cells agree when their heights differ less
    min_dem_fitness: float = 0.2  # DEM-only loops with a lower structure agreement are rejected
    icp: bool = True
    icp_method: str = "GICP"  # small_gicp registration type: ICP, PLANE_ICP, GICP, VGICP
    icp_voxel: float = 0.25  # m, downsampling before GICP
    icp_max_range: float = 40.0  # m, points farther from their sensor are not used by GICP
    icp_max_correspondence: float = 1.0  # m
    icp_max_iterations: int = 30
    fitness_voxel: float = 0.2  # m, structure points are downsampled to this before scoring
    fitness_distance: float = 0.3  # m, a structure point of b is an inlier within this of a's
    fitness_range: float = 30.0  # m, structure scored within this horizontal range of both sensors
    min_icp_fitness: float = 0.35  # GICP loops with a lower inlier ratio are rejected
    num_threads: int = 1

    def __post_init__(self):
        if self.angle_bins < 36:
            raise ConfigError(f"ClosureConfig: angle_bins must be >= 36, got {self.angle_bins}")
        low, high = self.spectrum_band
        if not 0.0 <= low < high <= 1.0:
            raise ConfigError(f"ClosureConfig: spectrum_band must satisfy 0 <= low < high <= 1, got {self.spectrum_band}")
        if self.upsample < 1 or self.refine_step_deg <= 0 or self.yaw_window_deg <= 0:
            raise ConfigError("ClosureConfig: upsample >= 1, refine_step_deg > 0 and yaw_window_deg > 0 required")
        if self.icp_method not in ("ICP", "PLANE_ICP", "GICP", "VGICP"):
            raise ConfigError(f"ClosureConfig: icp_method must be ICP, PLANE_ICP, GICP or VGICP, got {self.icp_method!r}")
        positive = ("icp_voxel", "icp_max_range", "icp_max_correspondence", "fitness_voxel", "fitness_distance",
                    "fitness_range", "height_tolerance")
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
    translation_xy: tuple[float, float]  # m, canonical-frame translation from the DEM
    yaw_prior: float | None = None
    icp_iterations: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def xyzrpy(self) -> tuple[float, float, float, float, float, float]:
        """(x, y, z) in metres and (roll, pitch, yaw) in degrees of T."""
        from findernet.geometry import matrix_rpy

        roll, pitch, yaw = matrix_rpy(self.T[:3, :3])
        x, y, z = self.T[:3, 3]
        return float(x), float(y), float(z), float(np.degrees(roll)), float(np.degrees(pitch)), float(np.degrees(yaw))

    def to_dict(self) -> dict:
        x, y, z, roll, pitch, yaw = self.xyzrpy
        return {
            "T": np.round(self.T, 9).tolist(),
            "x_m": x, "y_m": y, "z_m": z, "roll_deg": roll, "pitch_deg": pitch, "yaw_deg": yaw,
            "stage": self.stage, "fitness": self.fitness, "accepted": self.accepted,
            "dem_fitness": self.dem_fitness, "peak": self.peak,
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

    @property
    def matrix(self) -> np.ndarray:
        return se3(rpy_matrix(0.0, 0.0, self.yaw), [self.translation[0], self.translation[1], 0.0])


# ----------------------------------------------------------------------------------------------- DEM side


@lru_cache(maxsize=8)
def _hann(size: int) -> np.ndarray:
    w = np.hanning(size)
    return np.outer(w, w)


@lru_cache(maxsize=8)
def _polar_grid(size: int, angle_bins: int, band: tuple[float, float]) -> tuple[np.ndarray, int]:
    """Sampling coordinates (2 x A x R) of the fftshift-ed spectrum on angles [0, pi) and the band's radii."""
    nyquist = size / 2.0
    radial_bins = max(8, int(round((band[1] - band[0]) * nyquist)))
    radii = np.linspace(band[0] * nyquist, band[1] * nyquist, radial_bins)
    angles = np.arange(angle_bins) * np.pi / angle_bins
    rows = size / 2.0 + np.cos(angles)[:, None] * radii[None, :]
    cols = size / 2.0 + np.sin(angles)[:, None] * radii[None, :]
    return np.stack([rows, cols]), radial_bins


def _rotation_coords(size: int, yaw: float, shift=(0.0, 0.0)) -> np.ndarray:
    """Source indices q = c + Rz(-yaw) (p - c - shift) for every output cell p (row ~ x, col ~ y)."""
    c = size / 2.0 - 0.5  # the sensor sits at the grid centre
    idx = np.arange(size, dtype=np.float64) - c
    pr = idx[:, None] - shift[0]
    pc = idx[None, :] - shift[1]
    cos, sin = np.cos(yaw), np.sin(yaw)
    return np.stack([c + cos * pr + sin * pc, c - sin * pr + cos * pc])


def rotate_dem(heights: np.ndarray, yaw: float, shift=(0.0, 0.0), fill: float = 0.0) -> np.ndarray:
    """B'(p) = B(Rz(-yaw)(p - shift)) about the grid centre: b's DEM seen in a's canonical frame."""
    coords = _rotation_coords(heights.shape[0], yaw, shift)
    return ndimage.map_coordinates(heights, coords, order=1, mode="constant", cval=fill)


def _log_polar_spectrum(windowed: np.ndarray, config: ClosureConfig) -> np.ndarray:
    spectrum = np.fft.fftshift(np.abs(np.fft.fft2(windowed)))
    coords, _ = _polar_grid(windowed.shape[0], config.angle_bins, tuple(config.spectrum_band))
    polar = ndimage.map_coordinates(np.log1p(spectrum), coords, order=1)
    polar -= polar.mean(axis=0, keepdims=True)
    return polar


def _parabola_offset(left: float, centre: float, right: float) -> float:
    """Sub-bin position of a peak from three samples, in (-0.5, 0.5)."""
    denom = left - 2.0 * centre + right
    if denom >= 0:
        return 0.0
    return float(np.clip(0.5 * (left - right) / denom, -0.5, 0.5))


def fourier_mellin_yaw(a: np.ndarray, b: np.ndarray, config: ClosureConfig, prior: float | None = None) -> float:
    """Yaw modulo pi (radians) with A(x) ~ B(Rz(-yaw) x + ...) from the polar magnitude spectra."""
    window = _hann(a.shape[0])
    polar_a = _log_polar_spectrum(a * window, config)
    polar_b = _log_polar_spectrum(b * window, config)
    spectrum = np.fft.fft(polar_a, axis=0) * np.conj(np.fft.fft(polar_b, axis=0))
    score = np.fft.ifft(spectrum, axis=0).real.sum(axis=1)
    bins = config.angle_bins
    if prior is not None:
        lag = np.arange(bins) * np.pi / bins
        distance = np.abs(wrap_angle(2.0 * (lag - prior))) / 2.0  # distance modulo pi
        score = np.where(distance <= np.radians(config.yaw_window_deg), score, -np.inf)
    best = int(np.argmax(score))
    left, right = score[(best - 1) % bins], score[(best + 1) % bins]
    offset = _parabola_offset(left, score[best], right) if np.isfinite(left) and np.isfinite(right) else 0.0
    return float((best + offset) * np.pi / bins)


def _cross_power(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    window = _hann(a.shape[0])
    cross = np.fft.fft2(a * window) * np.conj(np.fft.fft2(b * window))
    return cross / (np.abs(cross) + 1e-9 * np.abs(cross).max() + 1e-30)


def _upsampled_peak(cross: np.ndarray, coarse: np.ndarray, upsample: int) -> tuple[np.ndarray, float]:
    """Refine an integer correlation peak by evaluating the inverse DFT on a 1/upsample grid around it."""
    n, m = cross.shape
    span = int(np.ceil(1.5 * upsample))
    offsets = (np.arange(span) - span // 2) / upsample
    rows, cols = coarse[0] + offsets, coarse[1] + offsets
    kernel_r = np.exp(2j * np.pi * np.outer(rows, np.fft.fftfreq(n)))
    kernel_c = np.exp(2j * np.pi * np.outer(np.fft.fftfreq(m), cols))
    local = (kernel_r @ cross @ kernel_c).real / (n * m)
    r, c = np.unravel_index(int(np.argmax(local)), local.shape)
    return np.array([rows[r], cols[c]]), float(local[r, c])


def phase_correlate(a: np.ndarray, b: np.ndarray, upsample: int = 20) -> tuple[np.ndarray, float]:
    """Shift d (cells, signed, sub-cell) with A(p) ~ B(p - d), and the correlation peak height."""
    cross = _cross_power(a, b)
    surface = np.fft.ifft2(cross).real
    flat = int(np.argmax(surface))
    peak = np.array(np.unravel_index(flat, surface.shape), dtype=np.float64)
    size = np.array(surface.shape)
    peak = np.where(peak > size / 2, peak - size, peak)
    if upsample <= 1:
        return peak, float(surface.flat[flat])
    return _upsampled_peak(cross, peak, upsample)


def dem_fitness(a: np.ndarray, b: np.ndarray, registration_yaw: float, shift: np.ndarray,
                config: ClosureConfig) -> float:
    """Agreement of the non-ground structure after alignment: matched structure cells / all structure cells.

    Only the cells both DEMs cover count. A structure cell matches when the other DEM has structure
    of a similar height in the same cell or a neighbour (tolerates sub-cell misalignment).
    """
    aligned = rotate_dem(b, registration_yaw, shift, fill=-1.0)
    covered = aligned >= 0
    struct_a = (a > config.structure_height) & covered
    struct_b = aligned > config.structure_height
    near_b = ndimage.maximum_filter(np.where(struct_b, aligned, -np.inf), size=3)
    near_a = ndimage.maximum_filter(np.where(struct_a, a, -np.inf), size=3)
    match_a = struct_a & (np.abs(near_b - a) < config.height_tolerance)
    match_b = struct_b & (np.abs(near_a - aligned) < config.height_tolerance)
    total = int(struct_a.sum() + struct_b.sum())
    if total == 0:
        return 0.0
    return float((match_a.sum() + match_b.sum()) / total)


def _heights(dem, name: str) -> tuple[np.ndarray, float | None]:
    heights = getattr(dem, "heights", dem)
    if hasattr(heights, "detach"):  # a torch tensor, e.g. a decoded DEM
        heights = heights.detach().cpu().numpy()
    heights = np.asarray(heights, dtype=np.float64)
    heights = np.squeeze(heights)
    if heights.ndim != 2 or heights.shape[0] != heights.shape[1]:
        raise ClosureError(f"{name}: expected a square H x W DEM, got shape {np.shape(heights)}")
    if not np.all(np.isfinite(heights)):
        raise ClosureError(f"{name}: DEM contains NaN or Inf")
    if not np.any(heights > 0):
        raise ClosureError(f"{name}: DEM is empty (no cell above the ground)")
    return heights, getattr(dem, "resolution", None)


def register_dems(dem_a, dem_b, resolution: float | None = None, yaw_prior: float | None = None,
                  config: ClosureConfig = ClosureConfig()) -> DemRegistration:
    """Planar motion (yaw, tx, ty) of canonical frame b into canonical frame a from two DEMs.

    DEMs are ``findernet.dem.DEM`` objects or H x W arrays (raw or decoded; then ``resolution`` is needed).
    """
    a, res_a = _heights(dem_a, "dem_a")
    b, res_b = _heights(dem_b, "dem_b")
    if a.shape != b.shape:
        raise ClosureError(f"DEM grids differ: dem_a is {a.shape}, dem_b is {b.shape}")
    resolution = resolution if resolution is not None else res_a if res_a is not None else res_b
    if resolution is None or resolution <= 0:
        raise ClosureError("DEM resolution unknown: pass DEM objects or resolution= (metres per cell)")
    if res_a is not None and res_b is not None and not np.isclose(res_a, res_b):
        raise ClosureError(f"DEM resolutions differ: {res_a} m vs {res_b} m per cell")

    yaw = fourier_mellin_yaw(a, b, config, yaw_prior)
    candidates = []
    for theta in (yaw, yaw + np.pi):
        shift, peak = phase_correlate(a, rotate_dem(b, theta), upsample=1)
        candidates.append((peak, theta))
    peak, yaw = max(candidates)
    yaw = _refine_yaw(a, b, yaw, peak, config)
    shift, peak = phase_correlate(a, rotate_dem(b, yaw), config.upsample)
    fitness = dem_fitness(a, b, yaw, shift, config)
    return DemRegistration(float(wrap_angle(yaw)), shift * resolution, peak, fitness)


def _refine_yaw(a: np.ndarray, b: np.ndarray, yaw: float, peak: float, config: ClosureConfig) -> float:
    """Fit a parabola to the phase-correlation peak height at yaw - step, yaw, yaw + step."""
    step = np.radians(config.refine_step_deg)
    left = phase_correlate(a, rotate_dem(b, yaw - step), upsample=1)[1]
    right = phase_correlate(a, rotate_dem(b, yaw + step), upsample=1)[1]
    return yaw + step * _parabola_offset(left, peak, right)


# --------------------------------------------------------------------------------------------- point side


def compose(canonical_a, canonical_b, planar: np.ndarray) -> np.ndarray:
    """T_ab between the sensor frames: inv(C_a) . planar . C_b (C = sensor -> canonical)."""
    return se3_inverse(np.asarray(canonical_a.transform)) @ planar @ np.asarray(canonical_b.transform)


def _sensor_points(canonical, name: str) -> np.ndarray:
    points = np.asarray(canonical.points)
    if points.ndim != 2 or points.shape[0] < 10:
        raise InvalidScanError(f"{name}: cloud has {0 if points.ndim != 2 else len(points)} points; ICP needs at least 10")
    return transform_points(se3_inverse(np.asarray(canonical.transform)), points)[:, :3].astype(np.float64)


def _structure(canonical, config: ClosureConfig) -> np.ndarray:
    """Downsampled non-ground points (canonical frame) within fitness_range of the sensor."""
    points = np.asarray(canonical.points)[:, :3]
    keep = (points[:, 2] > config.structure_height) & (np.hypot(points[:, 0], points[:, 1]) < config.fitness_range)
    points = points[keep]
    if len(points) == 0:
        return np.zeros((0, 3))
    keys = np.floor(points / config.fitness_voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[first].astype(np.float64)


def structure_fitness(canonical_a, canonical_b, T: np.ndarray, config: ClosureConfig) -> float:
    """Share of b's structure points (those inside a's scored range) within fitness_distance of a's."""
    struct_a, struct_b = _structure(canonical_a, config), _structure(canonical_b, config)
    if len(struct_a) == 0 or len(struct_b) == 0:
        return 0.0
    planar = np.asarray(canonical_a.transform) @ T @ se3_inverse(np.asarray(canonical_b.transform))
    moved = struct_b @ planar[:3, :3].T + planar[:3, 3]
    moved = moved[np.hypot(moved[:, 0], moved[:, 1]) < config.fitness_range]
    if len(moved) == 0:
        return 0.0
    distance, _ = cKDTree(struct_a).query(moved, distance_upper_bound=config.fitness_distance)
    return float(np.mean(np.isfinite(distance)))


def refine_icp(points_a: np.ndarray, points_b: np.ndarray, T_init: np.ndarray,
               config: ClosureConfig = ClosureConfig()):
    """GICP of cloud b (source) onto cloud a (target), both sensor-frame N x 3+, seeded with T_init."""
    import small_gicp

    clouds = []
    for name, points in (("points_a", points_a), ("points_b", points_b)):
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        xyz = xyz[np.einsum("ij,ij->i", xyz, xyz) < config.icp_max_range**2]
        if len(xyz) < 10:
            raise InvalidScanError(f"{name}: {len(xyz)} usable points within {config.icp_max_range} m; ICP needs 10")
        clouds.append(xyz)
    return small_gicp.align(
        clouds[0], clouds[1], init_T_target_source=np.asarray(T_init, dtype=np.float64),
        registration_type=config.icp_method, downsampling_resolution=config.icp_voxel,
        voxel_resolution=2.0 * config.icp_voxel, max_correspondence_distance=config.icp_max_correspondence,
        num_threads=config.num_threads, max_iterations=config.icp_max_iterations,
    )


def close(canonical_a, canonical_b, dem_a, dem_b, yaw_prior: float | None = None,
          config: ClosureConfig = ClosureConfig(), resolution: float | None = None) -> LoopClosure:
    """Relative pose T_ab (maps points of scan b into sensor frame a) of two canonicalised scans.

    ``dem_a``/``dem_b`` are their DEMs (raw or decoded; DEM objects or arrays with ``resolution``).
    ``yaw_prior`` (radians), e.g. from DYT, restricts the yaw search to ``yaw_window_deg`` around it.
    With ``config.icp`` the pose is refined by GICP on the clouds and verified by the structure inlier
    ratio; otherwise the DEM structure agreement verifies it.
    """
    registration = register_dems(dem_a, dem_b, resolution, yaw_prior, config)
    T_dem = compose(canonical_a, canonical_b, registration.matrix)
    common = dict(yaw=registration.yaw, T_dem=T_dem, dem_fitness=registration.fitness, peak=registration.peak,
                  translation_xy=(float(registration.translation[0]), float(registration.translation[1])),
                  yaw_prior=yaw_prior)
    if not config.icp:
        return LoopClosure(T=T_dem, fitness=registration.fitness, stage="dem",
                           accepted=registration.fitness >= config.min_dem_fitness, **common)
    result = refine_icp(_sensor_points(canonical_a, "canonical_a"), _sensor_points(canonical_b, "canonical_b"),
                        T_dem, config)
    T = np.asarray(result.T_target_source)
    fitness = structure_fitness(canonical_a, canonical_b, T, config)
    return LoopClosure(T=T, fitness=fitness, stage="icp", accepted=fitness >= config.min_icp_fitness,
                       icp_iterations=int(result.iterations), **common)
