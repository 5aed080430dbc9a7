"""DEM augmentations that mimic what real platforms do to a scan and the simulator rarely does: a body or a
mount hiding a sector of the view (a Segway's or a quadruped's own frame), and sparse, voxel-filtered keyframes
leaving most cells empty. Both only empty cells (0 = empty, docs/dem.md), as the real effects do."""

from __future__ import annotations

import math

import torch


def sector_azimuths(size: int) -> torch.Tensor:
    """Azimuth (rad, [0, 2 pi)) of every cell of a size x size DEM round its centre, the sensor."""
    centre = (size - 1) / 2.0
    rows, cols = torch.meshgrid(torch.arange(size) - centre, torch.arange(size) - centre, indexing="ij")
    return torch.atan2(rows, cols) % (2 * math.pi)


def visibility_masks(
    count: int, size: int, occlusion: float, sparsity: float, min_deg: float = 30.0, max_deg: float = 120.0
) -> torch.Tensor:
    """count x 1 x size x size masks (1 keep, 0 empty the cell): on each, with probability ``occlusion``, a
    random sector of min_deg-max_deg hidden, and a uniform random share in [0, ``sparsity``) of the cells.

    Drawn from torch's global generator, the same draws whatever the two rates: a caller that draws for the
    global batch and takes its slice turns alike under any process count."""
    hide, start, spread = torch.rand(count) < occlusion, torch.rand(count) * 2 * math.pi, torch.rand(count)
    rate, cells = torch.rand(count) * sparsity, torch.rand(count, 1, size, size)
    width = torch.deg2rad(min_deg + spread * (max_deg - min_deg))
    offset = (sector_azimuths(size)[None] - start[:, None, None]) % (2 * math.pi)
    hidden = (offset < width[:, None, None]) & hide[:, None, None]
    return ((cells >= rate[:, None, None, None]) & ~hidden[:, None]).float()
