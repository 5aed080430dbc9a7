"""Scan Context (Kim and Kim, IROS 2018) as the authors' released C++ code does it, vectorised with numpy.

Written from the paper and checked, line by line in behaviour (no code copied), against the authors'
released ``Scancontext.cpp`` / ``Scancontext.h`` (``gisbi-kim/scancontext_tro`` cpp/module, the same
``SCManager`` that SC-LeGO-LOAM and SC-A-LOAM ship). Faithful to that code:

- the matrix: 20 rings x 60 sectors up to 80 m in the x-y plane (PC_NUM_RING, PC_NUM_SECTOR,
  PC_MAX_RADIUS; points with range <= 80 m kept); ring = ceil(range / 80 * 20) and sector =
  ceil(azimuth / 6 deg), azimuth in [0, 360) deg counter-clockwise from +x, both clamped to [1, N] and
  made 0-based; each bin holds the maximum of z + 2.0 m (LIDAR_HEIGHT; 0 for levelled clouds whose
  ground is at z = 0); empty bins start at NO_POINT = -1000 and become 0 (a bin whose maximum is
  negative stays negative);
- the ring key (``makeRingkeyFromScancontext``): the mean of each row, i.e. the mean bin height per ring,
  empty bins counting as 0 -- not the paper's share of occupied bins;
- the sector key (``makeSectorkeyFromScancontext``): the mean of each column; the initial column shift is
  the argmin over every shift of the L2 distance between the two sector keys (``fastAlignUsingVkey``);
- the distance (``distanceBtnScanContext``): the column-cosine distance is searched only at that shift
  +- round(0.5 x SEARCH_RATIO x sectors) columns, SEARCH_RATIO = 0.1, i.e. +- 3 of 60 columns (+- 18 deg,
  a window 10 % of the circle wide, not +- 10 %); the column-cosine distance (``distDirectSC``) averages
  1 - cos over the columns non-empty in *both* matrices and skips the others;
- pre-selection: the NUM_CANDIDATES_FROM_TREE = 10 nearest ring keys (L2; the released code uses an exact
  nanoflann KD-tree), re-ranked by the distance. SC_DIST_THRES (0.13 in scancontext_tro, 0.2 in SC-A-LOAM,
  0.5 with robust back-ends in SC-LeGO-LOAM) only thresholds detections, which AP sweeps anyway.

Not reproduced, on purpose or because the evaluation owns it: NUM_EXCLUDE_RECENT = 50 (the evaluation's
own exclusion window applies); the KD-tree is rebuilt only every TREE_MAKING_PERIOD_ = 50 frames in the
released code, so its newest candidates lag -- here every allowed frame is searchable at once; the
voxel downsampling that SC-LeGO-LOAM / SC-A-LOAM apply before the descriptor (0.2-0.5 m leaves, outside
``SCManager``) is not applied; the released code returns NaN (never chosen) when no column pair is
non-empty in both, this code returns 1; tie-breaking between equal shifts may differ; points are binned in
float64 where the C++ uses float32 (bin edges only).

``ring_key="occupancy"`` with ``search_ratio=None`` is the paper's variant (and that of the authors'
earlier MATLAB release, ``ScanContext2RingKey.m`` / ``DistanceBtnScanContexts.m``): ring key = share of
occupied bins per ring, distance minimized over every column shift. Both are computed for many pairs at
once as FFT cross-correlations over the sector axis (the windowed search keeps only its window's shifts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from findernet.config import Config
from findernet.errors import ConfigError, InvalidScanError

RING_KEYS = ("mean", "occupancy")  # authors' released C++ code | the paper / the authors' MATLAB release
NO_POINT = -1000.0  # the released code's initial bin value, replaced by 0 after filling


@dataclass(frozen=True)
class ScanContextConfig(Config):
    rings: int = 20  # PC_NUM_RING
    sectors: int = 60  # PC_NUM_SECTOR
    max_range: float = 80.0  # PC_MAX_RADIUS, m, in the x-y plane
    height_offset: float = 2.0  # m added to z, the authors' LIDAR_HEIGHT; 0 on levelled clouds
    candidates: int = 10  # NUM_CANDIDATES_FROM_TREE: ring-key nearest neighbours re-ranked by the distance
    ring_key: str = "mean"  # "mean": row mean height (released code); "occupancy": share of occupied bins (paper)
    search_ratio: float | None = 0.1  # SEARCH_RATIO around the sector-key shift; None: every shift (paper)
    distance_threshold: float = 0.13  # SC_DIST_THRES of scancontext_tro; reported only, AP sweeps thresholds

    def __post_init__(self):
        if self.rings < 1 or self.sectors < 2 or self.max_range <= 0 or self.candidates < 1:
            raise ConfigError(f"ScanContextConfig: invalid {self}")
        if self.ring_key not in RING_KEYS:
            raise ConfigError(f"ScanContextConfig: ring_key must be one of {RING_KEYS}, got {self.ring_key!r}")
        if self.search_ratio is not None and not 0 <= self.search_ratio <= 2:
            raise ConfigError(f"ScanContextConfig: search_ratio must be in [0, 2] or None, got {self.search_ratio}")

    @property
    def search_radius(self) -> int | None:
        """Columns searched either side of the sector-key shift (the released code's SEARCH_RADIUS,
        round(0.5 x SEARCH_RATIO x sectors) = 3 for 0.1 and 60); None: every shift is searched."""
        if self.search_ratio is None:
            return None
        radius = math.floor(0.5 * self.search_ratio * self.sectors + 0.5)  # C++ round(): half away from zero
        return None if 2 * radius + 1 >= self.sectors else radius

    @property
    def variant(self) -> str:
        if self.ring_key == "mean" and self.search_ratio is not None:
            return "authors' released code (Scancontext.cpp, as in SC-LeGO-LOAM / SC-A-LOAM)"
        if self.ring_key == "occupancy" and self.search_ratio is None:
            return "paper (IROS 2018; the authors' MATLAB release)"
        return "custom"

    def describe(self) -> dict:
        """The settings in words, for reports."""
        ring_key = (
            "row mean height (authors' released code)"
            if self.ring_key == "mean"
            else "share of occupied bins per ring (paper)"
        )
        radius = self.search_radius
        shift = (
            "every column shift (paper)"
            if radius is None
            else f"sector-key (column mean) initial shift, then +-{radius} of {self.sectors} columns "
            f"(SEARCH_RATIO {self.search_ratio}, authors' released code)"
        )
        return {
            "variant": self.variant,
            "ring_key": ring_key,
            "shift_search": shift,
            "column_distance": "mean 1 - cosine over the columns non-empty in both scans",
            "preselection": f"ring key, {self.candidates} nearest (L2)",
            "rings": self.rings,
            "sectors": self.sectors,
            "max_range_m": self.max_range,
            "height_offset_m": self.height_offset,
        }


@dataclass(frozen=True)
class ScanContext:
    matrix: np.ndarray  # rings x sectors float32, max height per bin, 0 where empty
    ring_key: np.ndarray  # rings float32: row mean (released code) or share of occupied bins (paper)


def scan_context(points: np.ndarray, config: ScanContextConfig = ScanContextConfig()) -> ScanContext:
    """Scan Context of an N x 3 / N x 4 cloud in its sensor frame (x forward, z up)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise InvalidScanError(f"scan context: expected an N x 3 or N x 4 cloud, got shape {points.shape}")
    xyz = points[:, :3].astype(np.float64)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    keep = r <= config.max_range
    xyz, r = xyz[keep], r[keep]
    if len(xyz) == 0:
        raise InvalidScanError(f"scan context: no points within {config.max_range} m")
    ring = np.clip(np.ceil(r / config.max_range * config.rings).astype(np.int64), 1, config.rings) - 1
    azimuth = np.mod(np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])), 360.0)  # [0, 360) from +x, counter-clockwise
    sector = np.clip(np.ceil(azimuth / 360.0 * config.sectors).astype(np.int64), 1, config.sectors) - 1
    flat = ring * config.sectors + sector
    bins = np.full(config.rings * config.sectors, -np.inf)
    np.maximum.at(bins, flat, xyz[:, 2] + config.height_offset)
    occupied = np.isfinite(bins)
    bins[~occupied] = 0.0
    matrix = bins.reshape(config.rings, config.sectors).astype(np.float32)
    if config.ring_key == "mean":
        ring_key = matrix.mean(axis=1, dtype=np.float64).astype(np.float32)
    else:
        ring_key = occupied.reshape(config.rings, config.sectors).mean(axis=1).astype(np.float32)
    return ScanContext(matrix, ring_key)


def sector_key(matrices: np.ndarray) -> np.ndarray:
    """Column means (the released code's sector key) of one matrix or a stack, float32."""
    return np.asarray(matrices).mean(axis=-2, dtype=np.float64).astype(np.float32)


def _unit_columns(matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Columns scaled to unit norm (zero columns stay zero) and the mask of non-zero columns."""
    norms = np.linalg.norm(matrices, axis=1, keepdims=True)
    valid = norms > 0
    unit = np.divide(matrices, norms, out=np.zeros_like(matrices), where=valid)
    return unit, valid[:, 0, :].astype(np.float64)


def _cross_correlation(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """Q x D x n: sum over j of queries[q, j] * database[d, j + n] (indices mod the last axis)."""
    n = queries.shape[-1]
    return np.fft.irfft(
        np.conj(np.fft.rfft(queries, axis=-1))[:, None, :] * np.fft.rfft(database, axis=-1)[None], n=n, axis=-1
    )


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
    count = np.rint(_cross_correlation(q_valid, d_valid))
    return np.where(count > 0, 1.0 - similarity / np.maximum(count, 1.0), 1.0)


def sector_key_shifts(query_keys: np.ndarray, database_keys: np.ndarray) -> np.ndarray:
    """Q x D initial shifts: the n minimizing the L2 distance between query key j and database key j + n
    (the released code's ``fastAlignUsingVkey``, in this module's shift convention)."""
    q = np.asarray(query_keys, dtype=np.float64)
    d = np.asarray(database_keys, dtype=np.float64)
    # |q - roll(d, n)|^2 = |q|^2 + |d|^2 - 2 q.roll(d, n): only the cross-correlation depends on n
    return np.argmax(_cross_correlation(q, d), axis=-1)


def window_shifts(initial: np.ndarray, radius: int, sectors: int) -> np.ndarray:
    """... x (2 radius + 1) shifts initial - radius .. initial + radius, modulo ``sectors``."""
    return np.mod(np.asarray(initial)[..., None] + np.arange(-radius, radius + 1), sectors)


def searched_distances(queries: np.ndarray, database: np.ndarray, radius: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(Q x D distances, Q x D shifts): the minimum column-cosine distance over every shift (radius None)
    or over the window of ``radius`` columns around the sector-key shift, and the shift reaching it."""
    queries = np.asarray(queries, dtype=np.float64)
    database = np.asarray(database, dtype=np.float64)
    per_shift = shift_distances(queries, database)
    if radius is None:
        shift = np.argmin(per_shift, axis=-1)
    else:
        initial = sector_key_shifts(sector_key(queries), sector_key(database))
        window = window_shifts(initial, radius, queries.shape[-1])
        shift = np.take_along_axis(window, np.argmin(np.take_along_axis(per_shift, window, -1), -1)[..., None], -1)[
            ..., 0
        ]
    return np.take_along_axis(per_shift, shift[..., None], -1)[..., 0], shift


def distance(a: ScanContext, b: ScanContext, config: ScanContextConfig = ScanContextConfig()) -> tuple[float, int]:
    """(distance, shift) under ``config``'s shift search (default: the released code's window around the
    sector-key shift): the best shift n aligns column j of ``a`` with column j + n of ``b``; for b = a
    rotated by yaw psi about z, n = psi / (360 / sectors) degrees."""
    dist, shift = searched_distances(a.matrix[None], b.matrix[None], config.search_radius)
    return float(dist[0, 0]), int(shift[0, 0])


def distance_matrix(
    queries: np.ndarray, database: np.ndarray, config: ScanContextConfig = ScanContextConfig(), max_bytes: int = 1 << 27
) -> np.ndarray:
    """Q x D distances between stacks of matrices under ``config``'s shift search, in memory-bounded row
    blocks."""
    queries = np.asarray(queries)
    database = np.asarray(database)
    per_row = max(1, len(database) * queries.shape[-1] * 8 * 6)
    block = max(1, max_bytes // per_row)
    out = np.empty((len(queries), len(database)))
    for start in range(0, len(queries), block):
        out[start : start + block] = searched_distances(queries[start : start + block], database, config.search_radius)[
            0
        ]
    return out


def ring_key_candidates(ring_keys: np.ndarray, query: int, allowed: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k allowed scans whose ring keys are nearest (L2) to the query's."""
    allowed_idx = np.nonzero(allowed)[0]
    if len(allowed_idx) <= k:
        return allowed_idx
    gaps = np.linalg.norm(ring_keys[allowed_idx] - ring_keys[query], axis=1)
    return allowed_idx[np.argpartition(gaps, k - 1)[:k]]
