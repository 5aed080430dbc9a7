"""In-memory retrieval: every query's best match among the scans an ``allowed`` mask permits it.

An exhaustive search, no index: the global descriptors of all latents are compared pairwise (cosine
similarity), each query keeps its ``top_k`` allowed candidates (optionally screened from more), and those are
re-ranked by the network's learned distance after the DYT alignment; with ``verify``, the best ``verify`` of them
are re-ordered by the registration of their decoded DEMs, as ``LoopDetector`` does. The mask sets the protocol (a
temporal exclusion window on one sequence, or one robot's queries against another's database), so every experiment
that scores a protocol on latents held in memory shares this one search.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tqdm import tqdm

from findernet.closure import ClosureConfig, decoded_config
from findernet.detect import DetectionConfig, pick_verified
from findernet.models import FinderNet


def descriptors(model: FinderNet, latents: np.ndarray, batch: int = 64) -> np.ndarray:
    """The model's global descriptor of every latent (N x D, unit norm), in batches of ``batch``."""
    out = []
    with torch.inference_mode():
        for start in range(0, len(latents), batch):
            out.append(model.global_descriptor(torch.from_numpy(latents[start : start + batch])).numpy())
    return np.concatenate(out)


def best_matches(
    model: FinderNet,
    latents: np.ndarray,
    allowed: np.ndarray,
    top_k: int = 5,
    progress: bool = False,
    desc: str = "P1",
    verify: int = 0,
    offset_weight: float = DetectionConfig.offset_weight,
    seconds: list | None = None,
    unit: np.ndarray | None = None,
    rerank: str = "distance",
    screen: int = 0,
    screen_grid: str = "search",
) -> tuple[np.ndarray, np.ndarray]:
    """Each query's top-1 among its allowed scans (``allowed[i, j]``: query i may match scan j): top-k by
    descriptor (with ``screen`` > top_k, the ``screen`` nearest screened to top_k by ``FinderNet.screen`` on
    ``screen_grid``, as ``LoopDetector`` does), re-ranked by the learned distance and, with ``verify``, the best
    ``verify`` of those re-ordered by their decoded DEMs' registration (``detect.pick_verified``).
    Returns (index, score), -1 / inf where a query has no allowed scan; ``seconds``, when a list, receives each
    query's search time (candidates, re-ranking, verification) that has an allowed scan. ``unit``: the latents'
    ``descriptors``, when the caller has them already. ``rerank``: ``FinderNet.rank_pairs``'s ``by``."""
    unit = descriptors(model, latents) if unit is None else unit
    registration = decoded_config(ClosureConfig(icp=False))
    similarity = np.where(allowed, unit @ unit.T, -np.inf)
    n = len(latents)
    best_index, best_distance = np.full(n, -1), np.full(n, np.inf)
    with torch.inference_mode():
        for i in tqdm(range(n), desc=desc, unit="query", disable=not progress):
            started = time.perf_counter()
            candidates = np.argsort(-similarity[i], kind="stable")[: max(top_k, screen)]
            candidates = candidates[np.isfinite(similarity[i, candidates])]
            if not len(candidates):
                continue
            query, coarse = torch.from_numpy(latents[i : i + 1]), None
            if len(candidates) > top_k:
                keep, coarse = model.screen(query, torch.from_numpy(latents[candidates]), top_k, screen_grid)
                candidates = candidates[keep.numpy()]
            yaw, distance = model.rank_pairs(query, torch.from_numpy(latents[candidates]), rerank, coarse)
            distance = distance.numpy().reshape(-1)
            if verify:
                best, score = pick_verified(
                    model, latents[i], latents[candidates], yaw.numpy(), distance, verify, registration, offset_weight
                )
            else:
                best, score = int(np.argmin(distance)), distance[int(np.argmin(distance))]
            best_index[i], best_distance[i] = candidates[best], score
            if seconds is not None:
                seconds.append(time.perf_counter() - started)
    return best_index, best_distance
