"""Scan Context (Kim and Kim, IROS 2018), written from the paper, vectorised with numpy.

A scan becomes a rings x sectors polar grid (20 x 60 up to 80 m); each bin holds the maximum point
height. The ring key (share of occupied bins per ring, the paper's eq. 5) is rotation invariant and
pre-selects candidates; the distance is the mean column cosine distance minimised over all column
shifts, computed for many pairs at once as an FFT cross-correlation over the sector axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from findernet.errors import ConfigError, InvalidScanError


@dataclass(frozen=True)
class ScanContextConfig:
    rings: int = 20
    sectors: int = 60
    max_range: float = 80.0  # m, in the x-y plane
    height_offset: float = 2.0  # m added to z, the authors' LIDAR_HEIGHT; 0 on levelled clouds
    candidates: int = 10  # ring-key nearest neighbours re-ranked by the full distance

    def __post_init__(self):
        if self.rings < 1 or self.sectors < 2 or self.max_range <= 0 or self.candidates < 1:
            raise ConfigError(f"ScanContextConfig: invalid {self}")


@dataclass(frozen=True)
class ScanContext:
    matrix: np.ndarray  # rings x sectors float32, max height per bin, 0 where empty
    ring_key: np.ndarray  # rings float32, share of occupied bins per ring


def scan_context(points: np.ndarray, config: ScanContextConfig = ScanContextConfig()) -> ScanContext:
    """Scan Context of an N x 3 / N x 4 cloud in its sensor frame (x forward, z up)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidScanError(f"scan context: expected an N x 3 or N x 4 cloud, got shape {points.shape}")
    xyz = points[:, :3].astype(np.float64)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    keep = r < config.max_range
    xyz, r = xyz[keep], r[keep]
    if len(xyz) == 0:
        raise InvalidScanError(f"scan context: no points within {config.max_range} m")
    ring = np.minimum((r / config.max_range * config.rings).astype(np.int64), config.rings - 1)
    angle = np.arctan2(xyz[:, 1], xyz[:, 0]) + np.pi
    sector = np.minimum((angle / (2 * np.pi) * config.sectors).astype(np.int64), config.sectors - 1)
    flat = ring * config.sectors + sector
    bins = np.full(config.rings * config.sectors, -np.inf)
    np.maximum.at(bins, flat, xyz[:, 2] + config.height_offset)
    occupied = np.isfinite(bins)
    bins[~occupied] = 0.0
    matrix = bins.reshape(config.rings, config.sectors).astype(np.float32)
    ring_key = occupied.reshape(config.rings, config.sectors).mean(axis=1).astype(np.float32)
    return ScanContext(matrix, ring_key)


def _unit_columns(matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Columns scaled to unit norm (zero columns stay zero) and the mask of non-zero columns."""
    norms = np.linalg.norm(matrices, axis=1, keepdims=True)
    valid = norms > 0
    unit = np.divide(matrices, norms, out=np.zeros_like(matrices), where=valid)
    return unit, valid[:, 0, :].astype(np.float64)


def shift_distances(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """Column-shift cosine distances, Q x D x sectors: entry [q, d, n] compares column j of query q
    with column j + n of database matrix d, averaged over the columns non-zero in both (1 if none)."""
    queries = np.asarray(queries, dtype=np.float64)
    database = np.asarray(database, dtype=np.float64)
    sectors = queries.shape[-1]
    q_unit, q_valid = _unit_columns(queries)
    d_unit, d_valid = _unit_columns(database)
    q_f, d_f = np.fft.rfft(q_unit, axis=-1), np.fft.rfft(d_unit, axis=-1)
    similarity = np.fft.irfft(np.einsum("qrk,drk->qdk", np.conj(q_f), d_f), n=sectors, axis=-1)
    count = np.fft.irfft(np.conj(np.fft.rfft(q_valid, axis=-1))[:, None, :]
                         * np.fft.rfft(d_valid, axis=-1)[None, :, :], n=sectors, axis=-1)
    count = np.rint(count)
    return np.where(count > 0, 1.0 - similarity / np.maximum(count, 1.0), 1.0)


def distance(a: ScanContext, b: ScanContext) -> tuple[float, int]:
    """(distance, shift): the best column shift n aligns column j of ``a`` with column j + n of ``b``;
    for b = a rotated by yaw psi about z, n = psi / (360 / sectors) degrees."""
    per_shift = shift_distances(a.matrix[None], b.matrix[None])[0, 0]
    shift = int(np.argmin(per_shift))
    return float(per_shift[shift]), shift


def distance_matrix(queries: np.ndarray, database: np.ndarray, max_bytes: int = 1 << 27) -> np.ndarray:
    """Q x D minimum-over-shifts distances between stacks of matrices, in memory-bounded row blocks."""
    queries = np.asarray(queries)
    database = np.asarray(database)
    per_row = max(1, len(database) * queries.shape[-1] * 8 * 3)
    block = max(1, max_bytes // per_row)
    out = np.empty((len(queries), len(database)))
    for start in range(0, len(queries), block):
        out[start:start + block] = shift_distances(queries[start:start + block], database).min(axis=-1)
    return out


def ring_key_candidates(ring_keys: np.ndarray, query: int, allowed: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k allowed scans whose ring keys are nearest (L2) to the query's."""
    allowed_idx = np.nonzero(allowed)[0]
    if len(allowed_idx) <= k:
        return allowed_idx
    gaps = np.linalg.norm(ring_keys[allowed_idx] - ring_keys[query], axis=1)
    return allowed_idx[np.argpartition(gaps, k - 1)[:k]]
