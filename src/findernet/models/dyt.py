"""Differentiable Yaw Transformer (DYT): estimate the relative yaw of two latents and rotate one onto the other.

Conventions (shared with findernet.dem and findernet.geometry): latent row ~ +x, column ~ +y, sensor at the
grid centre. A point (x, y) in metres lies at grid_sample coordinates (u, v) = (y / R, x / R), R = half the
grid's extent. For T_ab = relative_pose(pose_a, pose_b) with yaw psi, a scene point at polar angle phi in
B appears at phi + psi in A, so the polar latents satisfy A(phi + psi) = B(phi); ``align`` returns psi and
A resampled into B's orientation, a_rot(p) = A(Rz(psi) p).

Three variants with the same interface:
- ``polar`` (the paper's): polar-resample both latents around the sensor, correlate A concatenated with
  itself along the angle axis against B (every cyclic shift), softmax + soft-argmax. Not translation
  invariant: a polar grid centred on each sensor moves with the sensor.
- ``spectral``: the same correlation on the polar-resampled 2-D magnitude spectra, which ignore
  translation; the spectrum is point-symmetric, so psi and psi + 180 deg tie and the cross-correlation
  peak (half-whitened, ``correlation_peak``) of the candidate rotations decides.
- ``search`` (the default): A turned to every yaw of a coarse grid, each turn scored by its cross-correlation peak
  with B (translation invariant, ``correlation_peak``), the best turns refined. Where two views overlap only in
  part (blind sectors, sparse clouds, opposite directions) the spectrum's peak can miss psi altogether; the search
  does not depend on it.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

VARIANTS = ("polar", "spectral", "search")


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    """Angles (radians) wrapped to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def _parabola_vertex(left: torch.Tensor, centre: torch.Tensor, right: torch.Tensor, limit: float) -> torch.Tensor:
    """Offset, in sample steps within +-limit, of the vertex of the parabola through three equally spaced samples
    around a maximum at ``centre``."""
    return (0.5 * (left - right) / (left - 2 * centre + right).clamp_max(-1e-12)).clamp(-limit, limit)


def polar_grid(n_angles: int, n_radii: int, r_min: float, r_max: float, centre=(0.0, 0.0)) -> torch.Tensor:
    """grid_sample coordinates (1 x n_angles x n_radii x 2) of angle bins k * 360/n_angles deg and radii.

    Radii are fractions of the half-extent; ``centre`` = (u, v) offset of the pole in normalized units.
    """
    theta = torch.arange(n_angles, dtype=torch.float64) * (2 * math.pi / n_angles)
    radius = r_min + (torch.arange(n_radii, dtype=torch.float64) + 0.5) * ((r_max - r_min) / n_radii)
    x = radius[None, :] * torch.cos(theta)[:, None]
    y = radius[None, :] * torch.sin(theta)[:, None]
    grid = torch.stack([y + centre[0], x + centre[1]], dim=-1)
    return grid.unsqueeze(0).float()


def spectrum_pole(latent_size: int) -> float:
    """grid_sample coordinate (both axes) of the DC term of ``magnitude_spectrum``'s 2x padded, shifted spectrum."""
    padded = 2 * latent_size
    return ((padded // 2) + 0.5) / padded * 2 - 1


def spectral_polar_grid(latent_size: int, n_angles: int, n_radii: int) -> torch.Tensor:
    """``polar_grid`` round the DC term of a latent's magnitude spectrum; radii start one frequency bin out (the DC
    term only carries the mean height)."""
    pole = spectrum_pole(latent_size)
    return polar_grid(n_angles, n_radii, 2.0 / latent_size, 1.0, (pole, pole))


def to_polar(images: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear polar resampling: B x C x h x w -> B x C x n_angles x n_radii."""
    grid = grid.to(device=images.device, dtype=images.dtype).expand(images.shape[0], -1, -1, -1)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def rotate(latents: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Resample latents into a frame rotated by -yaw: out(p) = in(Rz(yaw) p) (differentiable in yaw).

    The sampling grid is affine_grid's (align_corners=False) for [[cos, sin, 0], [-sin, cos, 0]], written out
    with broadcasting: affine_grid's batched 3 x 2 matrix product cost as much as the resampling itself.
    """
    height, width = latents.shape[-2:]
    u = (torch.arange(width, device=latents.device, dtype=latents.dtype) * 2 + 1) / width - 1
    v = ((torch.arange(height, device=latents.device, dtype=latents.dtype) * 2 + 1) / height - 1)[:, None]
    cos = torch.cos(yaw).to(latents.dtype)[:, None, None]
    sin = torch.sin(yaw).to(latents.dtype)[:, None, None]
    grid = torch.stack([cos * u + sin * v, cos * v - sin * u], dim=-1)
    return F.grid_sample(latents, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def cyclic_correlation(polar_a: torch.Tensor, polar_b: torch.Tensor) -> torch.Tensor:
    """corr[b, s] = sum_k A[b, :, k + s] . B[b, :, k] over every cyclic shift s (B x n_angles).

    This is the paper's construction (B slid over A concatenated with itself along the angle axis),
    evaluated with real FFTs: the same numbers as the sliding product, in O(n log n) instead of O(n^2).
    """
    n = polar_a.shape[-1]
    spectrum = (torch.fft.rfft(polar_a, dim=-1) * torch.fft.rfft(polar_b, dim=-1).conj()).sum(dim=1)
    return torch.fft.irfft(spectrum, n=n, dim=-1)


def _ring_normalize(polar: torch.Tensor) -> torch.Tensor:
    """Zero-mean each (channel, radius) ring along the angle and scale the whole map to unit norm."""
    polar = polar - polar.mean(dim=2, keepdim=True)
    flat = polar.permute(0, 1, 3, 2).reshape(polar.shape[0], -1, polar.shape[2])
    norm = flat.flatten(1).norm(dim=1).clamp_min(1e-8)
    return flat / norm[:, None, None]


def soft_argmax(corr: torch.Tensor, window: int, peak: torch.Tensor | None = None):
    """Circular soft-argmax of a correlation over angle bins, with sub-bin refinement.

    The softmax temperature is the discrete curvature at the peak, so near the peak the weights form a
    sampled Gaussian one bin wide; its centroid within +-window bins of the peak is a sub-bin estimate
    of the true maximum. ``peak`` (B) picks the bin to refine (default: the argmax). Returns (yaw in
    radians wrapped to (-pi, pi], softmax over all bins B x n).
    """
    n = corr.shape[-1]
    if peak is None:
        peak = corr.argmax(dim=-1)
    offsets = torch.arange(-window, window + 1, device=corr.device)
    local = corr.gather(1, (peak[:, None] + offsets[None, :]) % n)
    centre = local[:, window]
    curvature = (2 * centre - local[:, window - 1] - local[:, window + 1]).detach().clamp_min(1e-6)
    weights = torch.softmax((local - centre[:, None]) / curvature[:, None], dim=-1)
    shift = peak.to(corr.dtype) + (weights * offsets.to(corr.dtype)).sum(-1)
    yaw = _wrap(shift * (2 * math.pi / n))
    probabilities = torch.softmax((corr - corr.max(-1, keepdim=True).values) / curvature[:, None], dim=-1)
    return yaw, probabilities


def second_peak(corr: torch.Tensor, first: torch.Tensor, exclusion: int) -> torch.Tensor:
    """Index of the highest bin at least ``exclusion`` bins (cyclically) from ``first`` and first + n/2."""
    n = corr.shape[-1]
    bins = torch.arange(n, device=corr.device)[None, :]
    masked = corr.clone()
    for centre in (first, first + n // 2):
        gap = torch.remainder(bins - centre[:, None], n)
        masked = masked.masked_fill(torch.minimum(gap, n - gap) < exclusion, float("-inf"))
    return masked.argmax(dim=-1)


def hann_disc(size: int) -> torch.Tensor:
    """A radially symmetric Hann window over the inscribed disc (suppresses the square grid's edges)."""
    coords = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2 - 1
    radius = torch.sqrt(coords[:, None] ** 2 + coords[None, :] ** 2)
    return (0.5 * (1 + torch.cos(math.pi * radius.clamp(max=1.0)))).float()


def _checkerboard(size: int, device, dtype) -> torch.Tensor:
    """(-1)^(row + col): multiplying an image by it moves its DFT by half the (even) padded size, which is
    fftshift without the copy."""
    index = torch.arange(size, device=device)
    return (1 - 2 * ((index[:, None] + index[None, :]) % 2)).to(dtype)


def magnitude_spectrum(latents: torch.Tensor, window: torch.Tensor, pad: int = 2, log: bool = False):
    """|FFT2| of the windowed latents zero-padded to ``pad`` times their size (a finer frequency grid
    for the polar resampling), DC at index (n // 2, n // 2); log=True gives log(1 + |FFT2|).

    Without autograd on the CPU the magnitude is numpy's (torch's complex abs is ~10x slower there), of the
    half-plane FFT: a real image's spectrum has |F(-k)| = |F(k)|, which gives the other half.
    """
    size = latents.shape[-1] * pad
    if size % 2:
        raise ValueError(f"magnitude_spectrum: the padded size must be even (the checkerboard shift), got {size}")
    windowed = (
        latents
        * window.to(latents.device, latents.dtype)
        * _checkerboard(latents.shape[-1], latents.device, latents.dtype)
    )
    if windowed.requires_grad or windowed.device.type != "cpu":
        spectrum = torch.fft.fft2(windowed, s=(size, size)).abs()
    else:
        half = np.abs(torch.fft.rfft2(windowed, s=(size, size)).numpy())  # columns 0 .. size / 2
        mirrored = half[..., (-np.arange(size)) % size, size // 2 - 1 : 0 : -1]  # columns size / 2 + 1 ..
        spectrum = torch.from_numpy(np.concatenate([half, mirrored], axis=-1))
    return torch.log1p(spectrum) if log else spectrum


def correlation_peak(a: torch.Tensor, b: torch.Tensor, whitening: float = 0.5) -> torch.Tensor:
    """Peak-to-noise ratio (peak over the surface's standard deviation) of the cross-correlation of each of
    K x B latents ``a`` against the B latents ``b`` (K x B; a K x 1 stack is compared with every b): high when a
    is a translate of b.

    The cross-power spectrum is divided by its magnitude to the power ``whitening``: 1 is phase
    correlation, whose flat weighting lets the noise of sparse, real DEMs at high frequencies drown the
    peak; 0 is plain cross-correlation, dominated by the lowest frequencies; 0.5 keeps both in play.
    """
    return spectra_peak(torch.fft.rfft2(a), torch.fft.rfft2(b), a.shape[-2:], whitening)


def spectra_peak(spectrum_a: torch.Tensor, spectrum_b: torch.Tensor, size, whitening: float = 0.5) -> torch.Tensor:
    """``correlation_peak`` from the latents' rfft2 spectra (``size``: the latents' h x w), for spectra used twice."""
    cross = (spectrum_a * spectrum_b.conj().unsqueeze(0)).sum(dim=2)
    parts = torch.view_as_real(cross)
    power = (parts[..., 0] * parts[..., 0] + parts[..., 1] * parts[..., 1]).clamp_min(1e-16)  # no complex abs: slow
    # |cross|^-whitening; for 0.5 as a square root and its reciprocal root, 7x cheaper on a CPU than pow (1 ulp apart)
    weight = power.sqrt().rsqrt() if whitening == 0.5 else power.pow(-whitening / 2)
    surface = torch.fft.irfft2(cross * weight, s=size).flatten(2)
    # the standard deviation as a norm: torch.std along the last axis is ~20x slower on the CPU
    spread = torch.linalg.vector_norm(surface - surface.mean(dim=2, keepdim=True), dim=2) / math.sqrt(
        surface.shape[2] - 1
    )
    return surface.amax(dim=2) / spread.clamp_min(1e-12)


# The search variant (``YawTransformer.search``): the cross-correlation peak of A turned every SEARCH_STEP_DEG, on
# latents average-pooled to about SEARCH_SIDE cells a side; its SEARCH_SEEDS best turns again at full resolution; the
# best of those refined REFINE_DEG to either side. Chosen on simulated HDL-32E drives of 1 m voxel clouds with blind
# sectors like the real NCLT keyframes' (development seeds 330-335, in neither training nor the suite): > 5 deg off
# on 5 of 525 revisit pairs, against 30 for the spectral variant.
SEARCH_STEP_DEG = 6.0
SEARCH_SIDE = 25  # the cpu latents (50) pooled 2 x 2, the paper's (125) 5 x 5
SEARCH_SEEDS = 3
REFINE_DEG = 3.0
# Candidates searched at once against one query (its turns computed once for all): 300 latents of a 4,500-keyframe
# store took 520-560 ms in chunks of 8, 520-620 in chunks of 16, 620-690 in chunks of 32 and 650-690 in calls of 16
# that each turned the query again (one CPU thread, a busy machine, the same numbers): large temporaries cost more
# than they save.
SEARCH_BATCH = 8
# The turns (degrees apart), pooled latent side and candidates per pass of the grids ``coarse_peaks`` can screen
# candidates on: "search", the search's own coarse stage, whose peaks the search then reuses; "fast", 9 deg turns on
# latents pooled to about 16 cells a side (the cpu latents 3 x 3), 3.5x cheaper (300 in 27 ms, 16 a pass, against 30
# ms 8 a pass). Of 300 candidates between two development drone pairs (submaps, seeds 10 and 11) both kept the true
# place among 60 for every revisit query; on nine single-robot development drives "fast" kept it among 10 of 30 less
# often (e.g. 0.985 -> 0.938 on one).
SCREEN_GRIDS = {"search": (SEARCH_STEP_DEG, SEARCH_SIDE, SEARCH_BATCH), "fast": (9.0, 16, 16)}


def _coarse_grid(latent: torch.Tensor, grid: str = "search") -> tuple[int, torch.Tensor]:
    """A screen grid's (``SCREEN_GRIDS``) average-pooling factor for these latents and its turns (radians)."""
    step, side, _ = SCREEN_GRIDS[grid]
    turns = torch.arange(0.0, 360.0, step, device=latent.device, dtype=latent.dtype)
    return max(1, latent.shape[-1] // side), turns * (math.pi / 180)


def _turned_spectra(a: torch.Tensor, grid: torch.Tensor, pool: int) -> torch.Tensor:
    """rfft2 spectra of the pooled latents ``a`` turned by every angle of ``grid``: K x len(a) x C x h x w'."""
    a = F.avg_pool2d(a, pool)
    turned = rotate(a.repeat(len(grid), 1, 1, 1), grid.repeat_interleave(a.shape[0]))
    return torch.fft.rfft2(turned.unflatten(0, (len(grid), a.shape[0])))


def _coarse_peaks(turned_spectra: torch.Tensor, latent_b: torch.Tensor, pool: int) -> torch.Tensor:
    """The correlation peak of each coarse turn against each pooled latent_b: K x B."""
    b = F.avg_pool2d(latent_b, pool)
    return spectra_peak(turned_spectra, torch.fft.rfft2(b), b.shape[-2:])


class YawTransformer(nn.Module):
    """DYT over latents of a fixed square size; see the module docstring for the conventions."""

    def __init__(
        self, latent_size: int, variant: str = "spectral", n_angles: int = 360, n_radii: int = 32, window: int = 3
    ):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown DYT variant {variant!r}; known: {VARIANTS}")
        self.variant = variant
        self.n_angles = n_angles
        self.window = window
        self.latent_size = latent_size
        self.register_buffer("spatial_grid", polar_grid(n_angles, n_radii, 0.0, 1.0), persistent=False)
        self.register_buffer("spectral_grid", spectral_polar_grid(latent_size, n_angles, n_radii), persistent=False)
        self.register_buffer("window_2d", hann_disc(latent_size), persistent=False)

    def correlation(self, latent_a: torch.Tensor, latent_b: torch.Tensor) -> torch.Tensor:
        """Normalized cyclic correlation over yaw bins (B x n_angles); peak at the yaw of T_ab."""
        if self.variant == "polar":
            polar_a, polar_b = to_polar(latent_a, self.spatial_grid), to_polar(latent_b, self.spatial_grid)
        else:
            polar_a = to_polar(magnitude_spectrum(latent_a, self.window_2d), self.spectral_grid)
            polar_b = to_polar(magnitude_spectrum(latent_b, self.window_2d), self.spectral_grid)
        return cyclic_correlation(_ring_normalize(polar_a), _ring_normalize(polar_b))

    def search(self, latent_a: torch.Tensor, latent_b: torch.Tensor, coarse: torch.Tensor | None = None):
        """The search variant: (yaw B, A rotated into B's orientation, softmax of the coarse grid's peaks B x K, the
        best full-resolution correlation peak B: how alike A turned and B are, whatever their offset)."""
        yaw, probabilities, best = self.search_peaks(latent_a, latent_b, coarse)
        return yaw, rotate(latent_a.expand(latent_b.shape[0], -1, -1, -1), yaw), probabilities, best

    def search_peaks(self, latent_a: torch.Tensor, latent_b: torch.Tensor, coarse: torch.Tensor | None = None):
        """``search`` without A's final rotation: (yaw B, softmax of the coarse grid's peaks B x K, best peak B).

        Every turn of A on a SEARCH_STEP_DEG grid (from 0 deg) is scored by its cross-correlation peak with B on the
        pooled latents (a single latent_a is turned once for all of B, taken SEARCH_BATCH at a time); the
        SEARCH_SEEDS best, each refined to the vertex of the parabola through its peak and its neighbours', are
        scored again at full resolution, and the best of them is refined the same way from turns REFINE_DEG to
        either side. ``coarse``: a single latent_a's coarse peaks against these latent_b (``coarse_peaks``), when
        already computed.
        """
        pool, grid = _coarse_grid(latent_a)
        if coarse is None and latent_a.shape[0] == 1:
            coarse = self.coarse_peaks(latent_a, latent_b)
        if coarse is not None:
            if latent_a.shape[0] != 1 or tuple(coarse.shape) != (len(grid), latent_b.shape[0]):
                raise ValueError(f"search_peaks: coarse must be one latent_a's {len(grid)} x B coarse_peaks")
            parts = zip(coarse.split(SEARCH_BATCH, dim=1), latent_b.split(SEARCH_BATCH), strict=True)
            parts = [(latent_a, peaks, b) for peaks, b in parts]
        else:
            pairs = zip(latent_a.split(SEARCH_BATCH), latent_b.split(SEARCH_BATCH), strict=True)
            parts = [(a, _coarse_peaks(_turned_spectra(a, grid, pool), b, pool), b) for a, b in pairs]
        found = [self._search_part(a, peaks, b, grid) for a, peaks, b in parts]
        return tuple(torch.cat(values) for values in zip(*found, strict=True))

    @staticmethod
    def coarse_peaks(latent_a: torch.Tensor, latent_b: torch.Tensor, grid: str = "search") -> torch.Tensor:
        """The coarse peaks of one latent_a (1 x ...) turned against each latent_b, K x B: on the "search" grid,
        ``search_peaks``' first stage alone. Their maximum over the turns says how alike the two are whatever their
        yaw and offset (large = alike), at half the search's cost ("fast": a seventh), to screen a deep list of
        candidates down to the few worth searching; the "search" peaks of those few can be given to the search,
        which then does not compute them again."""
        if grid not in SCREEN_GRIDS:
            raise ValueError(f"unknown screen grid {grid!r}; known: {tuple(SCREEN_GRIDS)}")
        pool, turns = _coarse_grid(latent_a, grid)
        spectra = _turned_spectra(latent_a, turns, pool)
        return torch.cat([_coarse_peaks(spectra, b, pool) for b in latent_b.split(SCREEN_GRIDS[grid][2])], dim=1)

    @staticmethod
    def _search_part(latent_a, coarse, latent_b, grid):
        """``search_peaks`` for one part of B, given A's coarse peaks against it (K x B)."""
        best = coarse.topk(SEARCH_SEEDS, dim=0).indices
        left, centre, right = (coarse.gather(0, (best + shift) % len(grid)) for shift in (-1, 0, 1))
        seeds = grid[best] + _parabola_vertex(left, centre, right, 0.5) * (SEARCH_STEP_DEG * math.pi / 180)
        batch, size = latent_b.shape[0], latent_b.shape[-2:]
        spectrum_b = torch.fft.rfft2(latent_b)  # for the seeds and the sides
        latent_a = latent_a.expand(batch, -1, -1, -1)
        turned = rotate(latent_a.repeat(SEARCH_SEEDS, 1, 1, 1), seeds.flatten()).unflatten(0, (SEARCH_SEEDS, batch))
        score = spectra_peak(torch.fft.rfft2(turned), spectrum_b, size)
        pick = score.argmax(dim=0, keepdim=True)
        yaw, peak, step = seeds.gather(0, pick)[0], score.gather(0, pick)[0], REFINE_DEG * math.pi / 180
        sides = rotate(latent_a.repeat(2, 1, 1, 1), torch.cat([yaw - step, yaw + step])).unflatten(0, (2, batch))
        left, right = spectra_peak(torch.fft.rfft2(sides), spectrum_b, size)
        yaw = _wrap(yaw + step * _parabola_vertex(left, peak, right, 1.0))
        return yaw, torch.softmax(coarse.T, dim=1), torch.maximum(peak, torch.maximum(left, right))

    def forward(self, latent_a: torch.Tensor, latent_b: torch.Tensor, coarse: torch.Tensor | None = None):
        """(yaw B radians, A rotated into B's orientation, softmax over yaw bins B x n_angles, or over the search's
        grid B x K).

        A single latent_a (batch 1) is compared against every latent_b: its polar spectrum (its turns, for the
        search) is computed once. ``coarse``: the search's coarse peaks when already computed (``coarse_peaks``);
        the other variants do not use them.
        """
        if self.variant == "search":
            return self.search(latent_a, latent_b, coarse)[:3]
        corr = self.correlation(latent_a, latent_b)
        latent_a = latent_a.expand(latent_b.shape[0], -1, -1, -1)
        yaw, probabilities = soft_argmax(corr, self.window)
        if self.variant == "polar":
            return yaw, rotate(latent_a, yaw), probabilities
        # The magnitude spectrum ties psi with psi + 180 deg, and grid-aligned scenes give a second peak
        # near psi + 90 deg: refine the two best peaks, and let the translation search pick among them and flips.
        other, _ = soft_argmax(corr, self.window, second_peak(corr, corr.argmax(dim=-1), 2 * self.window + 1))
        # A half-turn about the grid centre is the grid reversed: the flips need no resampling.
        flipped = [torch.remainder(y, 2 * math.pi) - math.pi for y in (yaw, other)]
        candidates = torch.stack([yaw, flipped[0], other, flipped[1]])  # 4 x B
        batch = candidates.shape[1]
        turned = rotate(latent_a.repeat(2, 1, 1, 1), torch.cat([yaw, other])).unflatten(0, (2, batch))
        rotated = torch.stack([turned[0], turned[0].flip(-2, -1), turned[1], turned[1].flip(-2, -1)])  # 4 x B x ...
        score = correlation_peak(rotated, latent_b)
        pick = score.argmax(dim=0) * batch + torch.arange(batch, device=score.device)
        return candidates.reshape(-1)[pick], rotated.flatten(0, 1).index_select(0, pick), probabilities
