"""The DEM autoencoder of seed Table 4: two conv + max-pool stages down, two transposed convs up."""

from __future__ import annotations

import torch
from torch import nn


class MaxPool2x2(nn.MaxPool2d):
    """nn.MaxPool2d(2); without autograd the maximum of the four strided views, the same numbers ~9x faster on
    one CPU thread (torch's max_pool2d also records the indices its backward needs)."""

    def __init__(self):
        super().__init__(2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            return super().forward(x)
        h, w = x.shape[-2] // 2 * 2, x.shape[-1] // 2 * 2  # an odd last row or column is dropped, as there
        top = torch.maximum(x[..., 0:h:2, 0:w:2], x[..., 0:h:2, 1:w:2])
        return torch.maximum(top, torch.maximum(x[..., 1:h:2, 0:w:2], x[..., 1:h:2, 1:w:2]))


class Autoencoder(nn.Module):
    """DEM (B x 1 x H x W) -> latent (B x C x H/4 x W/4) -> DEM; Table 4 with C = 4, 16 hidden channels."""

    def __init__(self, hidden_channels: int = 16, latent_channels: int = 4):
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv2d(1, hidden_channels, kernel_size=3, stride=1, padding=1),
            nn.ReLU(inplace=True),
            MaxPool2x2(),
            nn.Conv2d(hidden_channels, latent_channels, kernel_size=3, stride=1, padding=1),
            nn.ReLU(inplace=True),
            MaxPool2x2(),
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
