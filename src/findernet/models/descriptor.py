"""Global descriptors of a latent for FAISS candidate search: unit L2 vectors, invariant to the sensor's yaw.

- ``spectrum_descriptor`` (hand-made): the latent's log magnitude spectrum (translation invariant), polar-resampled,
  averaged into rings, and the magnitude of its low angular harmonics (rotation invariant).
- ``DescriptorHead`` (learned, issue #20): two polar images of the latent, one centred on the sensor and one of its
  log magnitude spectrum, each through a small CNN padded circularly along the angle and pooled over the angle
  (GeM), so that a yaw, a shift along the angle, is forgotten; rings stay apart, so the descriptor keeps how far
  from the sensor each structure lies. Trained with the backbone frozen (``findernet.train.descriptor``).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from findernet.models.dyt import magnitude_spectrum, polar_grid, spectral_polar_grid, spectrum_pole, to_polar


def spectrum_descriptor(polar: torch.Tensor, rings: int, harmonics: int) -> torch.Tensor:
    """The hand-made descriptor (B x C * rings * harmonics) of polar spectra B x C x angles x radii."""
    batch, channels, angles, radii = polar.shape
    if radii % rings == 0:
        polar = polar.reshape(batch, channels, angles, rings, radii // rings).mean(-1)
    else:
        polar = F.adaptive_avg_pool2d(polar, (angles, rings))
    harmonic = torch.fft.rfft(polar, dim=2).abs()[:, :, :harmonics]
    harmonic[:, :, 0] = harmonic[:, :, 0] / angles
    harmonic[:, :, 1:] = harmonic[:, :, 1:] * (2.0 / angles)
    return F.normalize(harmonic.flatten(1), dim=1, eps=1e-12)


def _rotated(grid: torch.Tensor, yaw: torch.Tensor, pole: float) -> torch.Tensor:
    """A polar sampling grid (1 x angles x radii x 2) turned by each ``yaw`` (B, radians) about its pole: B x ..."""
    cos, sin = torch.cos(yaw)[:, None, None], torch.sin(yaw)[:, None, None]
    u, v = grid[..., 0] - pole, grid[..., 1] - pole
    return torch.stack([cos * u - sin * v + pole, sin * u + cos * v + pole], dim=-1)


class _PolarCNN(nn.Module):
    """Three 3 x 3 convolutions over a C x angles x rings image, circular along the angle, then GeM over the angle:
    out B x (2 width * rings_out), invariant to a circular shift of the angle by two bins."""

    def __init__(self, channels: int, width: int):
        super().__init__()
        self.convs = nn.ModuleList(
            [
                nn.Conv2d(channels, width, 3, stride=(2, 1)),
                nn.Conv2d(width, 2 * width, 3),
                nn.Conv2d(2 * width, 2 * width, 3, stride=(1, 2)),
            ]
        )
        self.gem_power = nn.Parameter(torch.full((1,), 3.0))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            images = F.relu(conv(F.pad(F.pad(images, (0, 0, 1, 1), mode="circular"), (1, 1, 0, 0))))
        power = self.gem_power.clamp(1.0, 8.0)
        return images.clamp_min(1e-6).pow(power).mean(dim=2).pow(1.0 / power).flatten(1)


class DescriptorHead(nn.Module):
    """The learned global descriptor: latents B x C x n x n -> unit B x ``dim``."""

    def __init__(self, channels: int, latent_size: int, sectors: int, rings: int, width: int, dim: int, window):
        super().__init__()
        self.spectrum_pole = spectrum_pole(latent_size)
        self.register_buffer("centred_grid", polar_grid(sectors, rings, 0.0, 1.0), persistent=False)
        self.register_buffer("spectral_grid", spectral_polar_grid(latent_size, sectors, rings), persistent=False)
        self.register_buffer("window", window.clone(), persistent=False)
        self.centred, self.spectral = _PolarCNN(channels, width), _PolarCNN(channels, width)
        self.project = nn.Linear(2 * 2 * width * ((rings - 1) // 2 + 1), dim)

    def polar_images(self, latents: torch.Tensor, yaw: torch.Tensor | None = None):
        """(centred, spectral) polar images B x C x sectors x rings; ``yaw`` turns the sampling (training)."""
        sources = (
            (latents, self.centred_grid, 0.0),
            (magnitude_spectrum(latents, self.window, log=True), self.spectral_grid, self.spectrum_pole),
        )
        return [to_polar(source, grid if yaw is None else _rotated(grid, yaw, pole)) for source, grid, pole in sources]

    def forward(self, latents: torch.Tensor, yaw: torch.Tensor | None = None) -> torch.Tensor:
        centred, spectral = self.polar_images(latents, yaw)
        features = torch.cat([self.centred(centred), self.spectral(spectral)], dim=1)
        return F.normalize(self.project(features), dim=1, eps=1e-12)
