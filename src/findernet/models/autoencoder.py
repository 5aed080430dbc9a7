"""The DEM autoencoder of seed Table 4: two conv + max-pool stages down, two transposed convs up."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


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


class ConvTranspose2x2(nn.ConvTranspose2d):
    """nn.ConvTranspose2d(kernel 2, stride 2); without autograd a 1 x 1 convolution to the four sub-pixel outputs and
    a pixel shuffle: the same numbers, 1.2-1.4x faster on one CPU thread (torch's transposed convolution is slow
    there)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(in_channels, out_channels, kernel_size=2, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled():
            return super().forward(x)
        sub_pixels = self.weight.reshape(self.in_channels, self.out_channels * 4).t()[:, :, None, None]
        return F.pixel_shuffle(F.conv2d(x, sub_pixels, self.bias.repeat_interleave(4)), 2)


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
            ConvTranspose2x2(latent_channels, hidden_channels),
            nn.ReLU(inplace=True),
            ConvTranspose2x2(hidden_channels, 1),
        )

    def encode(self, dems: torch.Tensor) -> torch.Tensor:
        return self.encoder(dems)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return self.decoder(latents)

    def decode_array(self, latents: torch.Tensor) -> np.ndarray:
        """``decode`` without autograd as a float32 array B x 4h x 4w, the same numbers ~2x faster on one CPU
        thread: each 4 x 4 block of the output depends on one latent cell only, so the two transposed convolutions
        are a 1 x 1 convolution to the first's four sub-pixels and a grouped one from each of them to its four
        sub-pixels, and one rearrangement of the sixteen (in numpy: torch's permutes and pixel shuffle are slower)."""
        first, second = self.decoder[0], self.decoder[2]
        c, hidden = first.in_channels, first.out_channels
        with torch.no_grad():  # output channels (dy, dx, hidden) of the first, (dy, dx, ey, ex) of the second
            w1 = first.weight.permute(2, 3, 1, 0).reshape(4 * hidden, c, 1, 1)
            w2 = second.weight.reshape(hidden, 4).t().repeat(4, 1)[:, :, None, None]
            hidden_map = F.conv2d(latents, w1, first.bias.repeat(4)).relu_()
            cells = F.conv2d(hidden_map, w2, second.bias.repeat(16), groups=4).cpu().numpy()
        b, _, h, w = cells.shape
        blocks = cells.reshape(b, 2, 2, 2, 2, h, w).transpose(0, 5, 1, 3, 6, 2, 4)  # row 4i + 2dy + ey, col alike
        return np.ascontiguousarray(blocks).reshape(b, 4 * h, 4 * w)
