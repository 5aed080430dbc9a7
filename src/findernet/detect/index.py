"""The FAISS index over the keyframes' global descriptors: exact while small, an inverted file above."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from findernet.config import Config
from findernet.errors import (
    ConfigError,
)

INDEX_FILE = "ivf"  # the inverted file saved beside a store: <db>.ivf


def unit_rows(descriptors) -> np.ndarray:
    """Float32 rows scaled to unit L2 norm, so that FAISS inner products are cosine similarities."""
    rows = np.array(descriptors, dtype=np.float32, copy=True).reshape(-1, np.shape(descriptors)[-1])
    faiss.normalize_L2(rows)
    return rows


def write_index(index, path: Path) -> None:
    """``faiss.write_index`` with its I/O failures as OSError."""
    try:
        faiss.write_index(index, str(path))
    except RuntimeError as exc:
        raise OSError(str(exc).splitlines()[0]) from exc


@dataclass(frozen=True)
class IndexConfig(Config):
    """The FAISS index over the descriptors (D = 256 learned, 512 hand-made), chosen by size.

    Up to ``flat_max`` keyframes an exact flat index (search cost linear in size: ~1 ms at 10^4); above, an
    inverted file (``IndexIVFFlat``): ``nlist`` k-means cells, trained on the descriptors at hand when the flat
    index is outgrown (at least 39 and at most 64 a cell), a search scanning the ``nprobe`` cells nearest the
    query with exact inner products; D x 4 + 8 bytes a keyframe.  Chosen over HNSW for queries from real scans,
    which sit apart from the dense clusters of stored copies, where HNSW's greedy walk stops early: on the
    development store (benchmarks/query.py's generator, seed 1, 10^5 keyframes) HNSW M 32 / efConstruction 80 /
    efSearch 128 found 0.72 of the exact top-10 of 120 such queries (0.99 only at efConstruction 200 / efSearch
    1024, with a 3.5-minute build), this index 0.998 (and 0.995 of perturbed-latent queries, whose misses are all
    exact ties).  Measured then on the seed-0 store: recall 0.9996 at 10^5 (real-scan queries 0.990), 2.0 ms a
    search (exact flat 12.2 ms), built in 2.4 s; 0.9994 at 10^6, 16 ms a search (exact 106 ms), built in 17 s,
    2.1 GB.  A search whose exclusion window leaves at most ``flat_max`` keyframes eligible is exact whatever the
    index.
    """

    flat_max: int = 10_000
    nlist: int = 256
    nprobe: int = 32

    def __post_init__(self):
        if self.nlist < 1 or not 1 <= self.nprobe <= self.nlist or self.flat_max < 39 * self.nlist:
            raise ConfigError(
                f"IndexConfig: nlist >= 1, 1 <= nprobe <= nlist and flat_max >= 39 x nlist (k-means "
                f"training points) required, got flat_max {self.flat_max}, nlist {self.nlist}, nprobe "
                f"{self.nprobe}"
            )

    def grown(self, index, rows: np.ndarray):
        """The index to add ``rows`` to: a new flat one, the same one, or an inverted file trained on the flat
        index's vectors and ``rows`` and holding the former, once the total passes ``flat_max``."""
        if index is None:
            index = faiss.IndexFlatIP(rows.shape[1])
        if isinstance(index, faiss.IndexFlat) and index.ntotal + len(rows) > self.flat_max:
            held = index.reconstruct_n(0, index.ntotal)
            cells = faiss.IndexIVFFlat(faiss.IndexFlatIP(index.d), index.d, self.nlist, faiss.METRIC_INNER_PRODUCT)
            cells.cp.max_points_per_centroid = 64  # k-means on a sample: seconds, whatever the store's size
            cells.train(np.concatenate([held, rows]))
            cells.add(held)
            index = cells
        return index

    def search(self, index, rows: np.ndarray, k: int, eligible: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k (scores, positions) among the first ``eligible`` vectors of the index; exact when at most
        ``flat_max`` are eligible (an inverted file then scans every cell), else ``nprobe`` cells, scaled up by the
        share the window excludes (the excluded recent keyframes crowd the cells nearest the query)."""
        selector = faiss.IDSelectorRange(0, eligible) if eligible < index.ntotal else None
        if isinstance(index, faiss.IndexIVF):
            probes = index.nlist
            if eligible > self.flat_max:
                probes = min(probes, math.ceil(self.nprobe * index.ntotal / eligible))
            return index.search(rows, k, params=faiss.SearchParametersIVF(sel=selector, nprobe=probes))
        return index.search(rows, k, params=faiss.SearchParameters(sel=selector))
