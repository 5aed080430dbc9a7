"""Batched numpy <-> model conversions: DEMs to latents and latents back to DEMs, without autograd."""

from __future__ import annotations

import numpy as np
import torch

from findernet.models.finder import FinderNet


def encode_dems(model: FinderNet, dems, batch_size: int = 32) -> np.ndarray:
    """Encode DEM objects (or H x W arrays) to latents: float32 numpy array B x C x h x w."""
    out = []
    with torch.no_grad():
        for start in range(0, len(dems), batch_size):
            chunk = [np.asarray(getattr(d, "heights", d), dtype=np.float32) for d in dems[start : start + batch_size]]
            batch = torch.from_numpy(np.stack(chunk)[:, None]).to(model.device)
            out.append(model.encode(batch).cpu().numpy())
    if not out:
        c, s = model.config.latent_channels, model.config.latent_size
        return np.zeros((0, c, s, s), dtype=np.float32)
    return np.concatenate(out)


def decode_latents(model: FinderNet, latents) -> np.ndarray:
    """The DEMs the autoencoder reconstructs from a B x C x h x w batch of latents (numpy or torch):
    float32 heights B x H x W, clamped at 0 like a rasterized DEM."""
    batch = latents if torch.is_tensor(latents) else torch.from_numpy(np.asarray(latents, dtype=np.float32))
    with torch.inference_mode():
        dems = model.decode(batch.to(model.device))
    return dems[:, 0].clamp_min(0.0).float().cpu().numpy()
