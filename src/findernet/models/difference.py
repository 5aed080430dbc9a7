"""Seed 7.2 / Table 5: ResNet-style FeatureNet, the Difference Layer and the distance CNN."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels), channels)


class ResidualBlock(nn.Module):
    """Basic ResNet block (two 3 x 3 convs, group norm: batch-size independent) that halves the grid."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=2, padding=1, bias=False)
        self.bn1 = _norm(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, stride=1, padding=1, bias=False)
        self.bn2 = _norm(out_channels)
        self.shortcut = nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 1, stride=2, bias=False), _norm(out_channels)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + self.shortcut(x))


class FeatureNet(nn.Module):
    """Yaw-aligned latent (B x C x h x w) -> feature map B x out_channels x grid x grid.

    Paper: 4 x 125 x 125 -> (two stride-2 residual stages) 63 -> 32 -> 10 x 32 x 32. The final adaptive
    average pool is the identity there and only resizes when a configuration's grid needs it.
    """

    def __init__(self, in_channels: int, width: int, stages: int, out_channels: int, grid: int):
        super().__init__()
        layers = [nn.Conv2d(in_channels, width, 3, padding=1, bias=False), _norm(width), nn.ReLU()]
        for _ in range(stages):
            layers.append(ResidualBlock(width, width))
        self.body = nn.Sequential(*layers)
        self.head = nn.Conv2d(width, out_channels, 1)
        self.grid = grid

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        x = self.head(self.body(latents))
        if x.shape[-1] != self.grid or x.shape[-2] != self.grid:
            x = F.adaptive_avg_pool2d(x, self.grid)
        return x


class DifferenceLayer(nn.Module):
    """F_diff[c, i, j] = |A[c, i] - B[c, j]| over the flattened grids: B x C x N x N with N = grid^2."""

    def forward(self, features_a: torch.Tensor, features_b: torch.Tensor) -> torch.Tensor:
        a = features_a.flatten(2)
        b = features_b.flatten(2)
        return (a.unsqueeze(-1) - b.unsqueeze(-2)).abs()


# The arithmetic DistanceCNN.from_features may run its convolutions in, by name (FinderNet.set_precision).
PRECISIONS = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def native_bfloat16(device: torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 natively (a GPU, or a CPU with AVX512-BF16 or AMX): without it
    oneDNN emulates bfloat16 convolutions tens of times slower than float32."""
    if device.type != "cpu":
        return True
    cpu = torch.cpu
    return any(
        getattr(cpu, probe, lambda: False)() for probe in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    )


# First-conv output per band of DistanceCNN.from_features: on the paper shapes 4-16 second-conv rows per band
# (2-8 MB) ran alike on a 2-core AMD EPYC (1 MB L2 per core, 32 MB L3), 32 rows 15 % slower.
BLOCK_BYTES = 4 << 20


def _kernel_stride(conv: nn.Conv2d) -> tuple[int, int]:
    return conv.kernel_size[0], conv.stride[0]


def conv_out(n: int, kernel: int, stride: int) -> int:
    """Output length of an unpadded convolution."""
    return (n - kernel) // stride + 1


class DistanceCNN(nn.Module):
    """Table 5: conv 5x5/2 -> conv 5x5/2 -> conv 1x1/2 -> Linear -> 100 -> 10 -> 1, softplus (distance >= 0)."""

    def __init__(self, in_channels: int, size: int, channels=(64, 32, 4), hidden=(100, 10)):
        super().__init__()
        c1, c2, c3 = channels
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, c1, 5, stride=2),
            nn.ReLU(),
            nn.Conv2d(c1, c2, 5, stride=2),
            nn.ReLU(),
            nn.Conv2d(c2, c3, 1, stride=2),
            nn.ReLU(),
        )
        side = conv_out(conv_out(conv_out(size, 5, 2), 5, 2), 1, 2)
        if side < 1:
            raise ValueError(f"DistanceCNN: a {size} x {size} difference volume is too small for Table 5's convs")
        self.flat_features = c3 * side * side
        dims = [self.flat_features, *hidden, 1]
        mlp = []
        for i in range(len(dims) - 1):
            mlp.append(nn.Linear(dims[i], dims[i + 1]))
            if i < len(dims) - 2:
                mlp.append(nn.ReLU())
        self.mlp = nn.Sequential(*mlp)

    def forward(self, difference: torch.Tensor) -> torch.Tensor:
        return F.softplus(self.mlp(self.convs(difference).flatten(1))).squeeze(-1)

    def from_features(
        self, features_a: torch.Tensor, features_b: torch.Tensor, dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        """forward(DifferenceLayer()(features_a, features_b)) without materialising the whole volume.

        For inference: the same numbers (float32; only the summation order inside the convolutions may
        differ) at a fraction of the time, because
        - the last conv is 1 x 1 with stride 2, so only every other output of the second conv is ever read:
          the second conv runs with the product stride (4) and the last with stride 1 (4x fewer MACs there);
        - the volume is built channels-last (B x N x N x C), oneDNN's fast layout for these convs (about 2x
          faster than the contiguous NCHW volume on an AVX2 CPU);
        - the volume and the first conv's output are made in bands of rows (``BLOCK_BYTES`` of first-conv
          output per band) that stay in cache instead of 40 MB + 66 MB per pair for the paper shapes.

        ``dtype=torch.bfloat16`` runs the first two convs (nearly all the work) on a bfloat16 volume with
        bfloat16 weights, everything else in float32: 1.7x faster for the paper shapes on a CPU with AVX512-BF16 dot
        products, distances of real pairs within 3e-3 (``PRECISIONS``); tens of times slower on a CPU without them.
        """
        conv1, conv2, conv3 = self.convs[0], self.convs[2], self.convs[4]
        (k1, s1), (k2, s2), s3 = _kernel_stride(conv1), _kernel_stride(conv2), conv3.stride[0]
        stride = s2 * s3
        w1, b1, w2, b2 = (t.to(dtype) for t in (conv1.weight, conv1.bias, conv2.weight, conv2.bias))
        a = features_a.flatten(2).transpose(1, 2).contiguous()  # B x N x C: a[:, i] is A's features at cell i
        b = features_b.flatten(2).transpose(1, 2).contiguous()
        n = a.shape[1]
        side1 = conv_out(n, k1, s1)
        side2 = conv_out(side1, k2, stride)
        row_bytes = stride * side1 * conv1.out_channels * a.element_size()  # first-conv output per second-conv row
        group = max(1, BLOCK_BYTES // (row_bytes * side2))
        outputs = []
        for start in range(0, a.shape[0], group):
            a_group, b_group = a[start : start + group], b[start : start + group, None]
            rows = max(1, BLOCK_BYTES // (row_bytes * a_group.shape[0]))
            bands = []
            for m0 in range(0, side2, rows):
                m1 = min(side2, m0 + rows)
                p0, p1 = stride * m0, stride * (m1 - 1) + k2  # first-conv rows this band of second-conv rows reads
                i0, i1 = s1 * p0, s1 * (p1 - 1) + k1  # volume rows those read
                volume = (a_group[:, i0:i1, None] - b_group).abs_().to(dtype).permute(0, 3, 1, 2)  # channels-last
                first = F.relu(F.conv2d(volume, w1, b1, stride=s1))
                bands.append(F.relu(F.conv2d(first, w2, b2, stride=stride)).float())
            outputs.append(F.relu(F.conv2d(torch.cat(bands, dim=2), conv3.weight, conv3.bias)))
        return F.softplus(self.mlp(torch.cat(outputs).flatten(1))).squeeze(-1)
