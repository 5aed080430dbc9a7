"""The DEM autoencoder of seed Table 4: two conv + max-pool stages down, two transposed convs up."""

from __future__ import annotations

import torch
from torch import nn


class Autoencoder(nn.Module):
    """DEM (B x 1 x H x W) -> latent (B x C x H/4 x W/4) -> DEM; Table 4 with C = 4, 16 hidden channels."""

    def __init__(self, hidden_channels: int = 16, latent_channels: int = 4):
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv2d(1, hidden_channels, kernel_size=3, stride=1, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
            nn.Conv2d(hidden_channels, latent_channels, kernel_size=3, stride=1, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
        )
        self.decoder = nn.Sequential(
            nn.ConvTranspose2d(latent_channels, hidden_channels, kernel_size=2, stride=2),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(hidden_channels, 1, kernel_size=2, stride=2),
        )

    def encode(self, dems: torch.Tensor) -> torch.Tensor:
        return self.encoder(dems)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return self.decoder(latents)
