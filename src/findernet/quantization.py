"""Per-channel affine quantization of latents, shared by the place database (8 bit) and the wire format."""

from __future__ import annotations

import numpy as np

from findernet.errors import ConfigError


def quantize_latent(latent: np.ndarray, bits: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``bits``-bit uint8 codes with one (scale, offset) per channel: latent ~= codes * scale + offset."""
    if not 1 <= bits <= 8:
        raise ConfigError(f"quantization bits must be 1..8, got {bits}")
    latent = np.asarray(latent, dtype=np.float32)
    flat = latent.reshape(latent.shape[0], -1)
    offset = flat.min(axis=1) if flat.shape[1] else np.zeros(len(flat), np.float32)
    span = (flat.max(axis=1) if flat.shape[1] else offset) - offset
    levels = (1 << bits) - 1
    scale = np.where(span > 0, span / levels, 1.0).astype(np.float32)
    codes = np.clip(np.rint((flat - offset[:, None]) / scale[:, None]), 0, levels).astype(np.uint8)
    return codes.reshape(latent.shape), scale, offset.astype(np.float32)


def dequantize_latent(codes: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Invert quantize_latent: the float32 latent from its codes and per-channel scale/offset."""
    return (codes.astype(np.float32) * scale[:, None, None] + offset[:, None, None]).astype(np.float32)
