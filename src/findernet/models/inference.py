"""Batched numpy <-> model conversions: DEMs to latents and latents back to DEMs, without autograd."""

from __future__ import annotations

import numpy as np
import torch

from findernet.models.finder import FinderNet


def encode_dems(model: FinderNet, dems, batch_size: int = 4) -> np.ndarray:
    """Encode DEM objects (or H x W arrays) to latents: float32 numpy array B x C x h x w.

    Small batches are faster on a CPU: 200 x 200 DEMs took 3.0 ms each in batches of 4, 7.5 ms in batches of 32
    (whose 80 MB first-layer output falls out of cache), one thread."""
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


# Latents per decoder pass, for the same reason as encode_dems' batches: 61 at once took 187 ms on one CPU thread, in
# passes of 4-8 57-73 ms; verification's 4-11 DEMs decode fastest in passes of 2 (0.55 ms per DEM, 0.59 one at a time,
# 0.58 in passes of 4, 0.68 in one pass of 11, with FinderNet.decode_array; the same numbers).
DECODE_BATCH = 2


def decode_latents(model: FinderNet, latents) -> np.ndarray:
    """The DEMs the autoencoder reconstructs from a B x C x h x w batch of latents (numpy or torch):
    float32 heights B x H x W, clamped at 0 like a rasterized DEM."""
    batch = latents if torch.is_tensor(latents) else torch.from_numpy(np.asarray(latents, dtype=np.float32))
    dems = [model.decode_array(part.to(model.device)) for part in batch.split(DECODE_BATCH)]
    return np.maximum(np.concatenate(dems), np.float32(0.0))
