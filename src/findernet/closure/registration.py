"""DEM registration: the planar motion (yaw, x, y) of two canonical frames from their DEMs.

Without a yaw prior, Fourier-Mellin gives the yaw modulo 180 deg on the translation-invariant magnitude spectra
and the higher phase-correlation peak picks theta or theta + 180 deg; a yaw prior (the DYT's) is taken as the yaw
(``ClosureConfig.yaw_window_deg`` > 0 searches around it instead). An upsampled DFT around the phase-correlation
peak gives the sub-cell shift. ``dem_fitness`` scores the aligned non-ground structure; decoded DEMs get their
decoder offset undone. All of it runs in float32, as the decoder's DEMs come, with masks applied by arithmetic and
the sidelobe statistics taken from sums: 2.8 -> 1.9 ms a registration of two decoded DEMs on one CPU thread against
float64, the same registrations to float32 rounding.

The search DYT's yaw is finer than the decoded DEMs' Fourier-Mellin yaw: on six simulated NCLT-like development
drives (525 revisit pairs, findernet.models.dyt) closure on decoded DEMs succeeded on 89 % of pairs with the
Fourier-Mellin search within 20 deg of the DYT's yaw and on 99 % with the DYT's yaw itself (mean rotation error
5.0 -> 1.6 deg, flips 10 -> 3, those three the DYT's own).
"""

from __future__ import annotations

from dataclasses import replace
from functools import cached_property, lru_cache

import numpy as np
import torch
from scipy import fft, sparse
from torch.nn import functional as F

from findernet.closure.config import ClosureConfig, DemRegistration
from findernet.errors import ClosureError
from findernet.geometry import rpy_matrix, wrap_angle


@lru_cache(maxsize=8)
def _hann(size: int) -> np.ndarray:
    w = np.hanning(size).astype(np.float32)
    return np.outer(w, w)


@lru_cache(maxsize=8)
def _polar_sampler(size: int, angle_bins: int, band: tuple[float, float]) -> tuple[sparse.csr_matrix, tuple[int, int]]:
    """Bilinear sampling (a sparse matrix over the flattened half spectrum) on angles [0, pi) and the band's radii
    of a half (rfft2) spectrum, rows taken as if fftshift-ed: angles in [0, pi) need only the non-negative column
    frequencies; returns it and the (angles, radii) shape. The same numbers as map_coordinates(order=1) on the
    shifted spectrum, without its per-call set-up."""
    nyquist = size / 2.0
    radial_bins = max(8, int(round((band[1] - band[0]) * nyquist)))
    radii = np.linspace(band[0] * nyquist, band[1] * nyquist, radial_bins)
    angles = np.arange(angle_bins) * np.pi / angle_bins
    rows = (size // 2 + np.cos(angles)[:, None] * radii[None, :]).ravel()
    cols = (np.sin(angles)[:, None] * radii[None, :]).ravel()
    top, left = np.floor(rows).astype(np.int64), np.floor(cols).astype(np.int64)
    down, right = rows - top, cols - left
    width = size // 2 + 1
    sample, index, weight = [], [], []
    for dr, dc in ((0, 0), (1, 0), (0, 1), (1, 1)):  # the four cells round each sample
        w = (down if dr else 1 - down) * (right if dc else 1 - right)
        r, c = top + dr, left + dc
        inside = (r >= 0) & (r < size) & (c >= 0) & (c < width)  # outside the grid: zero, as mode="constant"
        sample.append(np.nonzero(inside)[0])
        index.append(((r[inside] - size // 2) % size) * width + c[inside])  # the fftshift of the rows
        weight.append(w[inside])
    return sparse.csr_matrix(
        (np.concatenate(weight), (np.concatenate(sample), np.concatenate(index))), shape=(len(rows), size * width)
    ), (angle_bins, radial_bins)


@lru_cache(maxsize=8)
def _cell_centres(size: int) -> np.ndarray:
    """The cell centres in grid_sample's normalised units (align_corners=False)."""
    return ((2.0 * np.arange(size) + 1.0) / size - 1.0).astype(np.float32)


def rotate_dem(heights: np.ndarray, yaw: float, shift=(0.0, 0.0), fill: float = 0.0, order: int = 1) -> np.ndarray:
    """B'(p) = B(Rz(-yaw)(p - shift)) about the grid centre (float32): b's DEM seen in a's canonical frame.

    ``order`` 0 (nearest cell) or 1 (bilinear); cells whose source lies beyond the grid's outer cell centres get
    ``fill``. The numbers of ``scipy.ndimage.map_coordinates(order=order, mode="constant")`` to float32 rounding
    (a source point half-way between two cells may round the other way), several times faster: its spline
    machinery is slow for these two orders.
    """
    if order not in (0, 1):
        raise ValueError(f"rotate_dem: order must be 0 or 1, got {order}")
    size = heights.shape[0]
    centres = _cell_centres(size)
    cos, sin = np.float32(np.cos(yaw)), np.float32(np.sin(yaw))
    row = centres[:, None] - np.float32(2.0 * shift[0] / size)  # output cells less the shift, normalised
    col = centres[None, :] - np.float32(2.0 * shift[1] / size)
    grid = np.empty((size, size, 2), dtype=np.float32)  # grid_sample's (col, row) of each source point
    np.add(cos * col, -sin * row, out=grid[..., 0])
    np.add(sin * col, cos * row, out=grid[..., 1])
    limit = np.float32((size - 1) / size)  # the outer cell centres
    outside = np.maximum(np.abs(grid[..., 0]), np.abs(grid[..., 1])) > limit
    image = torch.from_numpy(np.array(heights, dtype=np.float32))[None, None]  # a copy: heights may be read-only
    mode = "bilinear" if order == 1 else "nearest"
    sampled = F.grid_sample(image, torch.from_numpy(grid)[None], mode=mode, padding_mode="zeros", align_corners=False)
    return _masked(sampled[0, 0].numpy(), outside, fill)


def _masked(values: np.ndarray, mask: np.ndarray, fill: float) -> np.ndarray:
    """``np.where(mask, fill, values)`` by arithmetic, several times faster on these grids than np.where."""
    return values * ~mask + np.float32(fill) * mask


def _log_polar_spectrum(spectrum: np.ndarray, config: ClosureConfig) -> np.ndarray:
    """log(1 + |F|) of a (windowed) DEM spectrum on the polar grid, each ring made zero-mean."""
    low, high = config.spectrum_band
    if config.frequency_limit is not None:
        high = min(high, config.frequency_limit)
    sampler, shape = _polar_sampler(spectrum.shape[0], config.angle_bins, (low, high))
    polar = (sampler @ np.log1p(np.abs(spectrum)).ravel()).reshape(shape)
    polar -= polar.mean(axis=0, keepdims=True)
    return polar


def _parabola_offset(left: float, centre: float, right: float) -> float:
    """Sub-bin position of a peak from three samples, in [-0.5, 0.5]."""
    denom = left - 2.0 * centre + right
    if denom >= 0:
        return 0.0
    return float(np.clip(0.5 * (left - right) / denom, -0.5, 0.5))


def fourier_mellin_yaw(
    spectrum_a: np.ndarray, spectrum_b: np.ndarray, config: ClosureConfig, prior: float | None = None
) -> float:
    """Yaw modulo pi (radians) with A(x) ~ B(Rz(-yaw) x - t), from the rfft2 spectra of the windowed DEMs.

    |F_A|(k) = |F_B|(Rz(-yaw) k) whatever t is, so the yaw is the cyclic lag that best correlates
    the two polar spectra along the angle axis. A prior restricts the lag to yaw_window_deg around it.
    """
    return _polar_yaw(_log_polar_spectrum(spectrum_a, config), _log_polar_spectrum(spectrum_b, config), config, prior)


def _polar_yaw(polar_a: np.ndarray, polar_b: np.ndarray, config: ClosureConfig, prior: float | None) -> float:
    """fourier_mellin_yaw on the two log-polar spectra."""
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
    return fft.rfft2(np.asarray(heights, dtype=np.float32) * _hann(heights.shape[0]))


@lru_cache(maxsize=8)
def _half_turn_phase(size: int) -> np.ndarray:
    """exp(2 pi i (k_row + k_col) / size) over a half spectrum: see ``_half_turned``."""
    rows, cols = np.arange(size), np.arange(size // 2 + 1)
    return np.exp(2j * np.pi * (rows[:, None] + cols[None, :]) / size).astype(np.complex64)


def _half_turned(spectrum: np.ndarray) -> np.ndarray:
    """``_spectrum(heights[::-1, ::-1])`` from ``_spectrum(heights)``: a real image reversed along both axes has the
    conjugate spectrum times a phase (the Hann window is symmetric), no second FFT."""
    return _half_turn_phase(spectrum.shape[0]) * np.conj(spectrum)


@lru_cache(maxsize=8)
def _band(size: int, limit: float | None) -> tuple[np.ndarray | slice, np.ndarray | slice, np.ndarray | None]:
    """The rows and columns of a half spectrum holding the frequencies below limit x Nyquist (slices of all of them
    for None) and the low-pass mask on that block: the phase correlation needs no other frequency, and for decoded
    DEMs (limit 0.2) the block is 4 % of the spectrum."""
    if limit is None:
        return slice(None), slice(None), None
    rows, cols = np.fft.fftfreq(size) * 2.0, np.fft.rfftfreq(size) * 2.0
    mask = np.hypot(rows[:, None], cols[None, :]) < limit
    keep_rows, keep_cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return keep_rows, keep_cols, mask[np.ix_(keep_rows, keep_cols)].astype(np.float32)


class _CrossPower:
    """The whitened cross-power spectrum (phase correlation) of two half spectra, optionally band-limited, kept
    on the block of ``_band`` that holds its non-zero frequencies."""

    def __init__(self, spectrum_a: np.ndarray, spectrum_b: np.ndarray, limit: float | None = None):
        self.size = spectrum_a.shape[0]
        self.rows, self.cols, mask = _band(self.size, limit)
        self.index = (self.rows, self.cols) if mask is None else np.ix_(self.rows, self.cols)  # the block
        cross = spectrum_a[self.index] * np.conj(spectrum_b[self.index])
        magnitude = np.abs(cross)
        cross /= magnitude + 1e-9 * magnitude.max() + 1e-30
        self.block = cross if mask is None else cross * mask

    def surface(self) -> np.ndarray:
        """The phase-correlation surface (size x size)."""
        spectrum = np.zeros((self.size, self.size // 2 + 1), dtype=np.complex64)
        spectrum[self.index] = self.block
        return fft.irfft2(spectrum, s=(self.size, self.size))

    def peak(self, sidelobe: int = 5) -> tuple[np.ndarray, float, float]:
        """Integer peak (signed shift) of the surface, its height and its peak-to-sidelobe ratio (height above the
        mean of the surface outside +-sidelobe cells, in standard deviations)."""
        surface = self.surface()
        r, c = np.unravel_index(int(np.argmax(surface)), surface.shape)
        height = float(surface[r, c])
        near = np.arange(-sidelobe, sidelobe + 1)
        window = surface[np.ix_((r + near) % surface.shape[0], (c + near) % surface.shape[1])].astype(np.float64)
        count = surface.size - window.size  # the rest's mean and deviation from sums, the window's taken out
        total = float(surface.sum(dtype=np.float64)) - window.sum()
        squares = float(np.vdot(surface, surface)) - np.vdot(window, window)
        mean = total / count
        psr = (height - mean) / (np.sqrt(max(squares / count - mean * mean, 0.0)) + 1e-12)
        peak = np.array([r, c], dtype=np.float64)
        size = np.array(surface.shape)
        return np.where(peak > size / 2, peak - size, peak), height, float(psr)

    def refine(self, coarse: np.ndarray, upsample: int) -> tuple[np.ndarray, float]:
        """Refine an integer correlation peak: the inverse DFT on a 1/upsample grid around it, then a parabola.

        The products are torch's, not numpy's: numpy's BLAS, multi-threaded on a busy 2-core machine, made this
        step take ~100 ms, and numpy's own loops (einsum) 1.3 ms against torch's 0.13 ms on one thread.
        """
        n = self.size
        span = int(np.ceil(1.5 * upsample)) | 1  # odd, so that the coarse peak is a sample
        offsets = (np.arange(span) - span // 2) / upsample
        rows, cols = coarse[0] + offsets, coarse[1] + offsets
        weights = np.full(n // 2 + 1, 2.0)  # Hermitian symmetry: each kept column stands for two ...
        weights[0] = 1.0
        if n % 2 == 0:
            weights[-1] = 1.0  # ... except the zero and Nyquist columns
        kernel_r = np.exp(2j * np.pi * np.outer(rows, np.fft.fftfreq(n)[self.rows])).astype(np.complex64)
        kernel_c = weights[self.cols, None] * np.exp(2j * np.pi * np.outer(np.fft.rfftfreq(n)[self.cols], cols))
        kernel_c = kernel_c.astype(np.complex64)
        product = torch.from_numpy(kernel_r) @ torch.from_numpy(self.block) @ torch.from_numpy(kernel_c)
        local = product.real.numpy() / (n * n)
        r, c = np.unravel_index(int(np.argmax(local)), local.shape)
        dr = _parabola_offset(local[r - 1, c], local[r, c], local[r + 1, c]) if 0 < r < span - 1 else 0.0
        dc = _parabola_offset(local[r, c - 1], local[r, c], local[r, c + 1]) if 0 < c < span - 1 else 0.0
        return np.array([rows[r] + dr / upsample, cols[c] + dc / upsample]), float(local[r, c])


def phase_correlate(
    a: np.ndarray, b: np.ndarray, upsample: int = 20, limit: float | None = None
) -> tuple[np.ndarray, float]:
    """Shift d (cells, signed, sub-cell) with A(p) ~ B(p - d), and the correlation peak height;
    ``limit`` keeps only frequencies below it (cycles per cell)."""
    cross = _CrossPower(_spectrum(a), _spectrum(b), limit)
    peak, height, _ = cross.peak()
    if upsample <= 1:
        return peak, height
    return cross.refine(peak, upsample)


def _neighbourhood_max(values: np.ndarray) -> np.ndarray:
    """The maximum over each cell's 3 x 3 neighbourhood, the grid's outside ignored: the numbers of
    ``scipy.ndimage.maximum_filter(size=3)`` (its reflected border repeats an edge cell already in the window),
    several times faster on shifted views."""
    rows = values.copy()
    np.maximum(rows[1:], values[:-1], out=rows[1:])
    np.maximum(rows[:-1], values[1:], out=rows[:-1])
    out = rows.copy()
    np.maximum(out[:, 1:], rows[:, :-1], out=out[:, 1:])
    np.maximum(out[:, :-1], rows[:, 1:], out=out[:, :-1])
    return out


_NO_STRUCTURE = -1e6  # m: a cell without structure, never within a height tolerance of a DEM's heights


def dem_fitness(
    a: np.ndarray, b: np.ndarray, registration_yaw: float, shift: np.ndarray, config: ClosureConfig
) -> float:
    """Agreement of the non-ground structure after alignment: matched structure cells / all structure cells.

    Only the cells both DEMs cover count. A structure cell matches when the other DEM has structure
    of a similar height in the same cell or a neighbour (tolerates sub-cell misalignment).
    """
    aligned = rotate_dem(b, registration_yaw, shift, fill=-1.0, order=0)  # interpolation would shrink thin walls
    covered = aligned >= 0
    struct_a = (a > config.structure_height) & covered
    struct_b = aligned > config.structure_height
    near_b = _neighbourhood_max(_masked(aligned, ~struct_b, _NO_STRUCTURE))
    near_a = _neighbourhood_max(_masked(a, ~struct_a, _NO_STRUCTURE))
    match_a = struct_a & (np.abs(near_b - a) < config.height_tolerance)
    match_b = struct_b & (np.abs(near_a - aligned) < config.height_tolerance)
    total = np.count_nonzero(struct_a) + np.count_nonzero(struct_b)
    if total == 0:
        return 0.0
    return float((np.count_nonzero(match_a) + np.count_nonzero(match_b)) / total)


def _heights(dem, name: str) -> tuple[np.ndarray, float | None]:
    heights = getattr(dem, "heights", dem)
    if hasattr(heights, "detach"):  # a torch tensor, e.g. a decoded DEM
        heights = heights.detach().cpu().numpy()
    heights = np.squeeze(np.asarray(heights, dtype=np.float32))
    if heights.ndim != 2 or heights.shape[0] != heights.shape[1]:
        raise ClosureError(f"{name}: expected a square H x W DEM, got shape {np.shape(heights)}")
    if not np.all(np.isfinite(heights)):
        raise ClosureError(f"{name}: DEM contains NaN or Inf")
    if not np.any(heights > 0):
        raise ClosureError(f"{name}: DEM is empty (no cell above the ground)")
    return heights, getattr(dem, "resolution", None)


class DemReference:
    """A DEM that others are registered to, checked and its spectra computed once: detection's verification
    registers each query's DEM to several candidates."""

    def __init__(self, dem, config: ClosureConfig = ClosureConfig()):
        self.heights, self.resolution = _heights(dem, "dem_a")
        self.config = config
        self.spectrum = _spectrum(self.heights)

    @cached_property
    def polar(self) -> np.ndarray:
        """The log-polar spectrum, for a yaw the DEMs must find themselves."""
        return _log_polar_spectrum(self.spectrum, self.config)

    def register(
        self, dem_b, resolution: float | None = None, yaw_prior: float | None = None, decoder_offset=(0.0, 0.0)
    ) -> DemRegistration:
        """``register_dems(reference DEM, dem_b, ...)``."""
        a, res_a, config = self.heights, self.resolution, self.config
        b, res_b = _heights(dem_b, "dem_b")
        if a.shape != b.shape:
            raise ClosureError(f"DEM grids differ: dem_a is {a.shape}, dem_b is {b.shape}")
        resolution = resolution if resolution is not None else res_a if res_a is not None else res_b
        if resolution is None or resolution <= 0:
            raise ClosureError("DEM resolution unknown: pass DEM objects or resolution= (metres per cell)")
        if res_a is not None and res_b is not None and not np.isclose(res_a, res_b):
            raise ClosureError(f"DEM resolutions differ: {res_a} m vs {res_b} m per cell")

        prior_is_yaw = yaw_prior is not None and config.yaw_window_deg == 0
        if prior_is_yaw:
            yaw = float(yaw_prior)
        else:
            yaw = _polar_yaw(self.polar, _log_polar_spectrum(_spectrum(b), config), config, yaw_prior)
        rotated = _spectrum(rotate_dem(b, yaw))
        candidates = [(yaw, rotated)]
        if not prior_is_yaw:
            candidates.append((yaw + np.pi, _half_turned(rotated)))  # 180 deg about the centre
        best = None
        for theta, candidate in candidates:
            cross = _CrossPower(self.spectrum, candidate, config.frequency_limit)
            peak, height, psr = cross.peak()
            if best is None or height > best[0]:
                best = (height, theta, cross, peak, psr)
        _, yaw, cross, peak, psr = best
        shift, height = cross.refine(peak, config.upsample)
        fitness = dem_fitness(a, b, yaw, shift, config)
        registration = DemRegistration(float(wrap_angle(yaw)), shift * resolution, height, fitness, psr)
        return undo_decoder_offset(registration, decoder_offset, resolution) if any(decoder_offset) else registration


def register_dems(
    dem_a,
    dem_b,
    resolution: float | None = None,
    yaw_prior: float | None = None,
    config: ClosureConfig = ClosureConfig(),
    decoder_offset=(0.0, 0.0),
) -> DemRegistration:
    """Planar motion (yaw, tx, ty) of canonical frame b into canonical frame a from two DEMs.

    DEMs are ``findernet.dem.DEM`` objects or H x W arrays (raw or decoded; then ``resolution`` is needed).
    ``decoder_offset`` (cells) is the displacement a decoder left in both decoded DEMs, undone here.
    """
    return DemReference(dem_a, config).register(dem_b, resolution, yaw_prior, decoder_offset)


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
