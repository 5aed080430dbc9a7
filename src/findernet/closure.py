"""Loop closure (seed 7.3, 7.5.3): the 6-DOF relative pose of two scans from their (decoded) DEMs.

* yaw: Fourier-Mellin on the DEMs -- the magnitude spectrum is translation-invariant, so correlating
  the two spectra in polar coordinates gives the yaw modulo 180 deg (sub-bin by a parabola), and the
  higher phase-correlation peak picks theta or theta + 180 deg. With DYT's yaw (a model's latents)
  the search is confined to a window around it: DYT gives the coarse yaw, the DEM refines it.
* x, y: windowed phase correlation of the yaw-aligned DEMs, sub-cell by an upsampled DFT around the peak
  (band-limited on decoded DEMs, whose up-sampling leaves a grid-locked pattern).
* z, roll, pitch: from the two canonicalisations (both ground planes are z = 0 of their canonical frame).

The result maps points of scan b into the sensor frame of scan a, i.e. ``relative_pose(pose_a, pose_b)``.
Optionally GICP (``small_gicp``) refines it on the raw clouds; a fitness on the non-ground structure
verifies the loop, so that two unrelated scans are rejected rather than "registered".
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from scipy import fft, ndimage
from scipy.spatial import cKDTree

from findernet.config import Config
from findernet.errors import ClosureError, ConfigError, InvalidScanError
from findernet.geometry import matrix_rpy, rpy_matrix, se3, se3_inverse, transform_points, wrap_angle


@dataclass(frozen=True)
class ClosureConfig(Config):
    """Parameters of DEM registration, GICP refinement and loop verification."""

    angle_bins: int = 360  # polar bins of the magnitude spectrum over 180 deg (sub-bin by a parabola)
    spectrum_band: tuple[float, float] = (0.1, 0.9)  # radial band used for the yaw, fractions of Nyquist
    frequency_limit: float | None = None  # registration uses only frequencies below this fraction of Nyquist
    decoded_frequency_limit: float = 0.2  # the limit on decoded DEMs (their 4-cell up-sampling artefacts)
    yaw_window_deg: float = 20.0  # search half-width around a yaw prior (from DYT)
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
        if self.upsample < 1 or self.yaw_window_deg <= 0:
            raise ConfigError("ClosureConfig: upsample >= 1 and yaw_window_deg > 0 required")
        if self.icp_method not in ("ICP", "PLANE_ICP", "GICP", "VGICP"):
            raise ConfigError(f"ClosureConfig: icp_method is one of ICP PLANE_ICP GICP VGICP, not {self.icp_method!r}")
        positive = ("icp_voxel", "icp_max_range", "icp_max_correspondence", "fitness_distance",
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
            "x_m": x, "y_m": y, "z_m": z, "roll_deg": roll, "pitch_deg": pitch, "yaw_deg": yaw,
            "stage": self.stage, "fitness": self.fitness, "accepted": self.accepted,
            "dem_fitness": self.dem_fitness, "peak": self.peak, "psr": self.psr,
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


# ----------------------------------------------------------------------------------------------- DEM side


@lru_cache(maxsize=8)
def _hann(size: int) -> np.ndarray:
    w = np.hanning(size)
    return np.outer(w, w)


@lru_cache(maxsize=8)
def _polar_grid(size: int, angle_bins: int, band: tuple[float, float]) -> tuple[np.ndarray, int]:
    """Sampling coordinates (2 x A x R) on angles [0, pi) and the band's radii of a half (rfft2) spectrum
    whose rows are fftshift-ed: angles in [0, pi) need only the non-negative column frequencies."""
    nyquist = size / 2.0
    radial_bins = max(8, int(round((band[1] - band[0]) * nyquist)))
    radii = np.linspace(band[0] * nyquist, band[1] * nyquist, radial_bins)
    angles = np.arange(angle_bins) * np.pi / angle_bins
    rows = size // 2 + np.cos(angles)[:, None] * radii[None, :]
    cols = np.sin(angles)[:, None] * radii[None, :]
    return np.stack([rows, cols]), radial_bins


def _rotation_coords(size: int, yaw: float, shift=(0.0, 0.0)) -> np.ndarray:
    """Source indices q = c + Rz(-yaw) (p - c - shift) for every output cell p (row ~ x, col ~ y)."""
    c = size / 2.0 - 0.5  # the sensor sits at the grid centre
    idx = np.arange(size, dtype=np.float64) - c
    pr = idx[:, None] - shift[0]
    pc = idx[None, :] - shift[1]
    cos, sin = np.cos(yaw), np.sin(yaw)
    return np.stack([c + cos * pr + sin * pc, c - sin * pr + cos * pc])


def rotate_dem(heights: np.ndarray, yaw: float, shift=(0.0, 0.0), fill: float = 0.0, order: int = 1) -> np.ndarray:
    """B'(p) = B(Rz(-yaw)(p - shift)) about the grid centre: b's DEM seen in a's canonical frame."""
    coords = _rotation_coords(heights.shape[0], yaw, shift)
    return ndimage.map_coordinates(heights, coords, order=order, mode="constant", cval=fill)


def _log_polar_spectrum(spectrum: np.ndarray, config: ClosureConfig) -> np.ndarray:
    """log(1 + |F|) of a (windowed) DEM spectrum on the polar grid, each ring made zero-mean."""
    magnitude = np.log1p(np.abs(fft.fftshift(spectrum, axes=0)))
    low, high = config.spectrum_band
    if config.frequency_limit is not None:
        high = min(high, config.frequency_limit)
    coords, _ = _polar_grid(spectrum.shape[0], config.angle_bins, (low, high))
    polar = ndimage.map_coordinates(magnitude, coords, order=1)
    polar -= polar.mean(axis=0, keepdims=True)
    return polar


def _parabola_offset(left: float, centre: float, right: float) -> float:
    """Sub-bin position of a peak from three samples, in [-0.5, 0.5]."""
    denom = left - 2.0 * centre + right
    if denom >= 0:
        return 0.0
    return float(np.clip(0.5 * (left - right) / denom, -0.5, 0.5))


def fourier_mellin_yaw(spectrum_a: np.ndarray, spectrum_b: np.ndarray, config: ClosureConfig,
                       prior: float | None = None) -> float:
    """Yaw modulo pi (radians) with A(x) ~ B(Rz(-yaw) x - t), from the rfft2 spectra of the windowed DEMs.

    |F_A|(k) = |F_B|(Rz(-yaw) k) whatever t is, so the yaw is the cyclic lag that best correlates
    the two polar spectra along the angle axis. A prior restricts the lag to yaw_window_deg around it.
    """
    polar_a = _log_polar_spectrum(spectrum_a, config)
    polar_b = _log_polar_spectrum(spectrum_b, config)
    cross = fft.fft(polar_a, axis=0) * np.conj(fft.fft(polar_b, axis=0))
    score = fft.ifft(cross.sum(axis=1)).real
    bins = config.angle_bins
    if prior is not None:
        lag = np.arange(bins) * np.pi / bins
        distance = np.abs(wrap_angle(2.0 * (lag - prior))) / 2.0  # distance modulo pi
        score = np.where(distance <= np.radians(config.yaw_window_deg), score, -np.inf)
    best = int(np.argmax(score))
    left, right = score[(best - 1) % bins], score[(best + 1) % bins]
    offset = _parabola_offset(left, score[best], right) if np.isfinite(left) and np.isfinite(right) else 0.0
    return float((best + offset) * np.pi / bins)


def _spectrum(heights: np.ndarray) -> np.ndarray:
    """Half (rfft2) spectrum of the Hann-windowed DEM (the window tames the wrap-around of the FFT)."""
    return fft.rfft2(heights * _hann(heights.shape[0]))


@lru_cache(maxsize=8)
def _low_pass(size: int, limit: float) -> np.ndarray:
    """Mask of the half-spectrum frequencies below limit x Nyquist."""
    rows, cols = np.fft.fftfreq(size) * 2.0, np.fft.rfftfreq(size) * 2.0
    return (np.hypot(rows[:, None], cols[None, :]) < limit).astype(np.float64)


def _normalised_cross_power(spectrum_a: np.ndarray, spectrum_b: np.ndarray, limit: float | None = None):
    """Whitened cross-power spectrum (phase correlation), optionally band-limited."""
    cross = spectrum_a * np.conj(spectrum_b)
    magnitude = np.abs(cross)
    cross = cross / (magnitude + 1e-9 * magnitude.max() + 1e-30)
    return cross if limit is None else cross * _low_pass(cross.shape[0], limit)


def _upsampled_peak(cross: np.ndarray, coarse: np.ndarray, upsample: int) -> tuple[np.ndarray, float]:
    """Refine an integer correlation peak: the inverse DFT on a 1/upsample grid around it, then a parabola.

    The products use numpy's own loops (einsum, optimize=False), not BLAS: a multi-threaded BLAS on a
    busy 2-core machine made this 1 ms step take ~100 ms.
    """
    n = m = cross.shape[0]  # a half spectrum of a square grid
    span = int(np.ceil(1.5 * upsample)) | 1  # odd, so that the coarse peak is a sample
    offsets = (np.arange(span) - span // 2) / upsample
    rows, cols = coarse[0] + offsets, coarse[1] + offsets
    weights = np.full(cross.shape[1], 2.0)  # Hermitian symmetry: each kept column stands for two ...
    weights[0] = 1.0
    if m % 2 == 0:
        weights[-1] = 1.0  # ... except the zero and Nyquist columns
    kernel_r = np.exp(2j * np.pi * np.outer(rows, np.fft.fftfreq(n)))
    kernel_c = weights[:, None] * np.exp(2j * np.pi * np.outer(np.fft.rfftfreq(m), cols))
    partial = np.einsum("ij,jk->ik", kernel_r, cross, optimize=False)
    local = np.einsum("ij,jk->ik", partial, kernel_c, optimize=False).real / (n * m)
    r, c = np.unravel_index(int(np.argmax(local)), local.shape)
    dr = _parabola_offset(local[r - 1, c], local[r, c], local[r + 1, c]) if 0 < r < span - 1 else 0.0
    dc = _parabola_offset(local[r, c - 1], local[r, c], local[r, c + 1]) if 0 < c < span - 1 else 0.0
    return np.array([rows[r] + dr / upsample, cols[c] + dc / upsample]), float(local[r, c])


def _correlation_peak(cross: np.ndarray, sidelobe: int = 5) -> tuple[np.ndarray, float, float]:
    """Integer peak (signed shift) of the phase-correlation surface, its height and its peak-to-sidelobe
    ratio (height above the mean of the surface outside +-sidelobe cells, in standard deviations)."""
    surface = fft.irfft2(cross, s=(cross.shape[0], cross.shape[0]))
    flat = int(np.argmax(surface))
    r, c = np.unravel_index(flat, surface.shape)
    height = float(surface[r, c])
    rolled = np.roll(surface, (sidelobe - r, sidelobe - c), axis=(0, 1))  # peak window at the corner
    rest = rolled[2 * sidelobe + 1:].ravel()
    rest = np.concatenate([rest, rolled[: 2 * sidelobe + 1, 2 * sidelobe + 1:].ravel()])
    psr = (height - float(rest.mean())) / (float(rest.std()) + 1e-12)
    peak = np.array([r, c], dtype=np.float64)
    size = np.array(surface.shape)
    return np.where(peak > size / 2, peak - size, peak), height, psr


def phase_correlate(a: np.ndarray, b: np.ndarray, upsample: int = 20, limit: float | None = None
                    ) -> tuple[np.ndarray, float]:
    """Shift d (cells, signed, sub-cell) with A(p) ~ B(p - d), and the correlation peak height;
    ``limit`` keeps only frequencies below it (cycles per cell)."""
    cross = _normalised_cross_power(_spectrum(a), _spectrum(b), limit)
    peak, height, _ = _correlation_peak(cross)
    if upsample <= 1:
        return peak, height
    return _upsampled_peak(cross, peak, upsample)


def dem_fitness(a: np.ndarray, b: np.ndarray, registration_yaw: float, shift: np.ndarray,
                config: ClosureConfig) -> float:
    """Agreement of the non-ground structure after alignment: matched structure cells / all structure cells.

    Only the cells both DEMs cover count. A structure cell matches when the other DEM has structure
    of a similar height in the same cell or a neighbour (tolerates sub-cell misalignment).
    """
    aligned = rotate_dem(b, registration_yaw, shift, fill=-1.0, order=0)  # interpolation would shrink thin walls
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

    spectrum_a = _spectrum(a)
    yaw = fourier_mellin_yaw(spectrum_a, _spectrum(b), config, yaw_prior)
    rotated = rotate_dem(b, yaw)
    best = None
    for theta, candidate in ((yaw, rotated), (yaw + np.pi, rotated[::-1, ::-1])):  # flip = 180 deg about the centre
        cross = _normalised_cross_power(spectrum_a, _spectrum(candidate), config.frequency_limit)
        peak, height, psr = _correlation_peak(cross)
        if best is None or height > best[0]:
            best = (height, theta, cross, peak, psr)
    _, yaw, cross, peak, psr = best
    shift, height = _upsampled_peak(cross, peak, config.upsample)
    fitness = dem_fitness(a, b, yaw, shift, config)
    return DemRegistration(float(wrap_angle(yaw)), shift * resolution, height, fitness, psr)


# --------------------------------------------------------------------------------------------- point side


def compose(canonical_a, canonical_b, planar: np.ndarray) -> np.ndarray:
    """T_ab between the sensor frames: inv(C_a) . planar . C_b (C = sensor -> canonical)."""
    return se3_inverse(np.asarray(canonical_a.transform)) @ planar @ np.asarray(canonical_b.transform)


@dataclass(frozen=True)
class IcpCloud:
    """One scan prepared for GICP and verification (build once per scan, reuse across pairs)."""

    cloud: object  # small_gicp.PointCloud, sensor frame, downsampled, with covariances
    tree: object  # small_gicp.KdTree over it
    transform: np.ndarray  # sensor -> canonical
    structure: np.ndarray  # K x 3 non-ground points (canonical frame) within fitness_range
    structure_tree: cKDTree


def prepare_cloud(canonical, config: ClosureConfig = ClosureConfig(), name: str = "cloud") -> IcpCloud:
    """Downsample a canonicalised scan in its sensor frame, estimate covariances, index its structure."""
    import small_gicp

    points = np.asarray(canonical.points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidScanError(f"{name}: expected an N x 3 or N x 4 cloud, got shape {points.shape}")
    transform = np.asarray(canonical.transform, dtype=np.float64)
    xyz = transform_points(se3_inverse(transform), points)[:, :3].astype(np.float64)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    xyz = xyz[np.einsum("ij,ij->i", xyz, xyz) < config.icp_max_range**2]
    if len(xyz) < 10:
        raise InvalidScanError(f"{name}: {len(xyz)} usable points within {config.icp_max_range} m; ICP needs 10")
    cloud, tree = small_gicp.preprocess_points(xyz, downsampling_resolution=config.icp_voxel,
                                               num_threads=config.num_threads)
    sampled = cloud.points()[:, :3] @ transform[:3, :3].T + transform[:3, 3]
    keep = (sampled[:, 2] > config.structure_height) & (np.hypot(sampled[:, 0], sampled[:, 1]) < config.fitness_range)
    structure = np.ascontiguousarray(sampled[keep])
    return IcpCloud(cloud, tree, transform, structure, cKDTree(structure if len(structure) else np.zeros((1, 3))))


def structure_fitness(cloud_a: IcpCloud, cloud_b: IcpCloud, T: np.ndarray, config: ClosureConfig) -> float:
    """Share of b's structure points (those inside a's scored range) within fitness_distance of a's.

    Ground is left out on purpose: any two flat streets agree on it, so it cannot verify a loop.
    """
    if len(cloud_a.structure) == 0 or len(cloud_b.structure) == 0:
        return 0.0
    planar = cloud_a.transform @ T @ se3_inverse(cloud_b.transform)
    moved = cloud_b.structure @ planar[:3, :3].T + planar[:3, 3]
    moved = moved[np.hypot(moved[:, 0], moved[:, 1]) < config.fitness_range]
    if len(moved) == 0:
        return 0.0
    distance, _ = cloud_a.structure_tree.query(moved, distance_upper_bound=config.fitness_distance)
    return float(np.mean(np.isfinite(distance)))


def refine_icp(cloud_a: IcpCloud, cloud_b: IcpCloud, T_init: np.ndarray, config: ClosureConfig = ClosureConfig()):
    """GICP of cloud b (source) onto cloud a (target) seeded with T_init; small_gicp's RegistrationResult."""
    import small_gicp

    return small_gicp.align(
        cloud_a.cloud, cloud_b.cloud, cloud_a.tree, init_T_target_source=np.asarray(T_init, dtype=np.float64),
        registration_type=config.icp_method, max_correspondence_distance=config.icp_max_correspondence,
        num_threads=config.num_threads, max_iterations=config.icp_max_iterations,
    )


def decoded_config(config: ClosureConfig) -> ClosureConfig:
    """The configuration for DEMs the autoencoder reconstructed: frequencies below decoded_frequency_limit."""
    if config.frequency_limit is not None:
        return config
    return replace(config, frequency_limit=config.decoded_frequency_limit)


def registration_verified(registration: DemRegistration, config: ClosureConfig) -> bool:
    """The DEM stage's own check: enough structure agrees and the correlation peak is distinct."""
    return registration.fitness >= config.min_dem_fitness and registration.psr >= config.min_psr


def undo_decoder_offset(registration: DemRegistration, offset_cells, resolution: float) -> DemRegistration:
    """The registration of the DEMs two decoded ones were reconstructed from: a decoder that displaces
    content by o (``offset_cells``, row and col, in each DEM's own frame) turns p_a = R p_b + t into a
    registration t' = t - (R - I) o, which a 180-degree revisit doubles."""
    offset = np.asarray(offset_cells, dtype=np.float64) * resolution
    rotation = rpy_matrix(0.0, 0.0, registration.yaw)[:2, :2]
    return replace(registration, translation=registration.translation + rotation @ offset - offset)


def close(canonical_a, canonical_b, dem_a, dem_b, yaw_prior: float | None = None,
          config: ClosureConfig = ClosureConfig(), resolution: float | None = None,
          clouds: tuple[IcpCloud, IcpCloud] | None = None, decoded: bool = False,
          decoder_offset=(0.0, 0.0)) -> LoopClosure:
    """Relative pose T_ab (maps points of scan b into sensor frame a) of two canonicalised scans.

    ``dem_a``/``dem_b`` are their DEMs (raw or decoded; DEM objects, or arrays plus ``resolution``).
    ``yaw_prior`` (radians, the yaw of T_ab), e.g. from DYT, restricts the yaw search to
    ``yaw_window_deg`` around it. With ``config.icp`` the pose is refined by GICP on the clouds
    (``clouds`` from ``prepare_cloud``, built here when not given) and verified by the structure
    inlier ratio; otherwise the DEM structure agreement and correlation peak verify it.
    ``decoded=True`` (DEMs reconstructed by the autoencoder) registers only frequencies below
    ``decoded_frequency_limit``: the decoder's up-sampling leaves a 4-cell pattern locked to the
    grid that would otherwise pull yaw and shift towards zero; ``decoder_offset`` (cells, the model's
    ``config.decoder_offset``) is the displacement the decoder leaves in both, compensated here.
    """
    if decoded:
        config = decoded_config(config)
    registration = register_dems(dem_a, dem_b, resolution, yaw_prior, config)
    if decoded and any(decoder_offset):
        cell = resolution if resolution is not None else _heights(dem_a, "dem_a")[1]
        registration = undo_decoder_offset(registration, decoder_offset, cell)
    T_dem = compose(canonical_a, canonical_b, registration.matrix)
    closure = LoopClosure(
        T=T_dem, yaw=registration.yaw, fitness=registration.fitness, stage="dem",
        accepted=registration_verified(registration, config),
        T_dem=T_dem, dem_fitness=registration.fitness, peak=registration.peak, psr=registration.psr,
        translation_xy=(float(registration.translation[0]), float(registration.translation[1])),
        yaw_prior=None if yaw_prior is None else float(yaw_prior),
    )
    if not config.icp:
        return closure
    if clouds is None:
        clouds = (prepare_cloud(canonical_a, config, "scan a"), prepare_cloud(canonical_b, config, "scan b"))
    return refine_closure(closure, clouds[0], clouds[1], config)


def refine_closure(closure: LoopClosure, cloud_a: IcpCloud, cloud_b: IcpCloud,
                   config: ClosureConfig = ClosureConfig()) -> LoopClosure:
    """GICP-refine a DEM closure on the clouds and verify it by the structure inlier ratio."""
    result = refine_icp(cloud_a, cloud_b, closure.T_dem, config)
    T = np.asarray(result.T_target_source)
    fitness = structure_fitness(cloud_a, cloud_b, T, config)
    return replace(closure, T=T, fitness=fitness, stage="icp", accepted=fitness >= config.min_icp_fitness,
                   icp_iterations=int(result.iterations))


# ------------------------------------------------------------------------------------------ whole pipeline


@dataclass(frozen=True)
class ClosureInput:
    """One scan ready for closure: canonicalisation, the DEM to register (raw or decoded), latent, cloud."""

    canonical: object  # findernet.canonical.CanonicalScan
    heights: np.ndarray  # the DEM closure registers: raw, or decoded from the latent
    resolution: float
    latent: object = None  # torch tensor 1 x C x h x w when a model encoded the scan
    cloud: IcpCloud | None = None
    decoded: bool = False  # heights are the autoencoder's reconstruction


def default_dem_config(model=None):
    """The model's DEM grid, or the cpu configuration's 200 x 200 at 0.25 m when there is no model."""
    from findernet.config import DEMConfig

    return model.config.dem if model is not None else DEMConfig(size=200, resolution=0.25)


def prepare_scan(points: np.ndarray, model=None, config: ClosureConfig = ClosureConfig(), dem_config=None,
                 canonical_config=None, name: str = "scan") -> ClosureInput:
    """Canonicalise and rasterise a raw scan; with a model, encode it and keep the decoded DEM."""
    from findernet.config import CanonicalConfig
    from findernet.dem import dem_from_points

    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3 or len(points) == 0:
        raise InvalidScanError(f"{name}: expected a non-empty N x 3 or N x 4 cloud, got shape {points.shape}")
    dem_config = dem_config or default_dem_config(model)
    canonical, dem = dem_from_points(points, dem_config, canonical_config or CanonicalConfig())
    heights, latent = dem.heights, None
    if model is not None:
        import torch

        from findernet.models import decode_latents

        with torch.no_grad():
            batch = torch.from_numpy(np.ascontiguousarray(dem.heights, dtype=np.float32))[None, None]
            latent = model.encode(batch.to(model.device))
        heights = decode_latents(model, latent)[0]
    cloud = prepare_cloud(canonical, config, name) if config.icp else None
    return ClosureInput(canonical, heights, dem.resolution, latent, cloud, decoded=model is not None)


def close_inputs(a: ClosureInput, b: ClosureInput, model=None, config: ClosureConfig = ClosureConfig()) -> LoopClosure:
    """Close two prepared scans: DYT yaw prior when both carry latents and a model is given."""
    yaw_prior = None
    if model is not None and a.latent is not None and b.latent is not None:
        import torch

        with torch.no_grad():
            yaw_prior = float(model.align(a.latent, b.latent)[0][0])
    clouds = (a.cloud, b.cloud) if a.cloud is not None and b.cloud is not None else None
    both_decoded = model is not None and a.decoded and b.decoded
    return close(a.canonical, b.canonical, a.heights, b.heights, yaw_prior, config, a.resolution, clouds,
                 decoded=a.decoded or b.decoded,
                 decoder_offset=model.config.decoder_offset if both_decoded else (0.0, 0.0))


def close_scans(points_a: np.ndarray, points_b: np.ndarray, model=None,
                config: ClosureConfig = ClosureConfig(), dem_config=None) -> LoopClosure:
    """The whole closure from two raw clouds: T_ab maps points of scan b into scan a's sensor frame."""
    a = prepare_scan(points_a, model, config, dem_config, name="scan a")
    b = prepare_scan(points_b, model, config, dem_config, name="scan b")
    return close_inputs(a, b, model, config)


def plot_registration(points_a: np.ndarray, points_b: np.ndarray, T: np.ndarray, path, title: str = "",
                      radius: float = 40.0, max_points: int = 60000, seed: int = 0):
    """Seed Fig. 8: both clouds from above after registration, query (a) orange, retrieved (b, moved) blue."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=120)
    for points, transform, colour, label in ((points_a, np.eye(4), "tab:orange", "query (a)"),
                                             (points_b, T, "tab:blue", "retrieved (b), registered")):
        xyz = transform_points(np.asarray(transform), np.asarray(points)[:, :3])
        xyz = xyz[np.hypot(xyz[:, 0], xyz[:, 1]) < radius]
        if len(xyz) > max_points:
            xyz = xyz[rng.choice(len(xyz), max_points, replace=False)]
        ax.scatter(xyz[:, 1], xyz[:, 0], s=0.2, c=colour, alpha=0.6, linewidths=0, label=label, rasterized=True)
    ax.set_xlim(radius, -radius)  # +y (left of the sensor) drawn on the left, +x (forward) up
    ax.set_ylim(-radius, radius)
    ax.set_aspect("equal")
    ax.set_xlabel("y in frame a (m)")
    ax.set_ylabel("x in frame a (m)")
    ax.set_title(title or "loop closure (top-down)")
    ax.legend(loc="upper right", markerscale=20)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
