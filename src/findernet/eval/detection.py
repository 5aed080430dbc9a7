"""Loop-detection evaluation: every method on one sequence, scored with the protocols of docs/evaluation.md.

Each scan is read once and described by every method. P1 / Recall@1 / LoGG3D-Net come from each
query's top-1 among the scans outside the exclusion window (after the method's candidate pre-selection);
P2 from the full distance matrix when the method's pair budget allows it (else reported as null).
A scan a method cannot describe (e.g. no ground plane) never matches and is never matched.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from findernet.canonical import levelling_summary
from findernet.config import SubmapConfig
from findernet.errors import ConfigError, FinderNetError
from findernet.eval.methods import DetectionMethod, MethodOptions, build_methods
from findernet.eval.metrics import (
    LOGG3D_NEGATIVE_M,
    LOGG3D_POSITIVE_M,
    POSITIVE_M,
    Exclusion,
    PRCurve,
    descriptor_recall,
    evaluate_pairs,
    evaluate_top1,
    ground_truth_distances,
)
from findernet.io import Sequence
from findernet.odometry import merge_poses
from findernet.submap import submap_scan


@dataclass
class Described:
    """One method's descriptors of the selected frames: the bank holds the valid ones, in frame order."""

    method: DetectionMethod
    valid: np.ndarray  # bool per frame
    bank: object
    seconds: float  # total describe time
    failures: dict = field(default_factory=dict)  # frame id -> error message


@dataclass
class MethodResult:
    name: str
    metrics: dict
    p1: PRCurve
    p2: PRCurve | None
    details: dict


def select_frames(sequence: Sequence, stride: int = 1, max_frames: int | None = None) -> np.ndarray:
    """Indices of every ``stride``-th scan, at most ``max_frames`` of them."""
    if stride < 1:
        raise ConfigError(f"--stride must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 2:
        raise ConfigError(f"--max-frames must be >= 2, got {max_frames}")
    indices = np.arange(0, len(sequence), stride)
    return indices[:max_frames] if max_frames is not None else indices


def describe_frames(
    sequence: Sequence,
    indices,
    methods: list[DetectionMethod],
    rotations=None,
    progress: bool = True,
    label: str = "describe",
    use_gravity: bool = True,
    submap: SubmapConfig = SubmapConfig(),
) -> list[Described]:
    """Read each selected scan once (or its submap, ``findernet.submap``), optionally rotate it
    (``rotations[k]``, 3 x 3, about the sensor), and describe it with every method: all methods see exactly
    the same cloud (and the same IMU up direction, rotated with it, when ``use_gravity`` and the sequence
    has gravity.txt)."""
    gravity = sequence.gravity if use_gravity else None
    merged_by = merge_poses(sequence, submap)
    descriptors = {m.name: [] for m in methods}
    valid = {m.name: np.zeros(len(indices), bool) for m in methods}
    seconds = dict.fromkeys(descriptors, 0.0)
    failures = {m.name: {} for m in methods}
    for k, index in enumerate(tqdm(indices, desc=label, unit="scan", disable=not progress)):
        points = submap_scan(sequence, int(index), submap, merged_by)
        up = None if gravity is None else gravity[index]
        if rotations is not None:
            points = points.copy()
            points[:, :3] = points[:, :3] @ np.asarray(rotations[k], dtype=np.float32).T
            up = None if up is None else np.asarray(rotations[k]) @ up
        for method in methods:
            start = time.perf_counter()
            try:
                described = method.describe(points) if up is None else method.describe(points, gravity=up)
                descriptors[method.name].append(described)
                valid[method.name][k] = True
            except FinderNetError as exc:
                failures[method.name][int(sequence.frame_ids[index])] = str(exc)
            seconds[method.name] += time.perf_counter() - start
    out = []
    for method in methods:
        ok = descriptors[method.name]
        bank = method.collate(ok) if ok else None
        out.append(Described(method, valid[method.name], bank, seconds[method.name], failures[method.name]))
    return out


def top1_matches(described: Described, allowed: np.ndarray, positions, progress: bool = True):
    """(best index, best distance, nearest candidate) per frame: -1 / inf where the frame or all its candidates
    failed; the ground-truth distance (m) to the nearest of the frame's pre-selected candidates, inf if none."""
    n = len(described.valid)
    best_index = np.full(n, -1, dtype=np.int64)
    best_distance = np.full(n, np.inf)
    nearest_candidate = np.full(n, np.inf)
    frames = np.nonzero(described.valid)[0]
    if described.bank is None:
        return best_index, best_distance, nearest_candidate
    allowed_bank = allowed[np.ix_(frames, frames)]
    method = described.method
    candidates = [
        np.asarray(method.candidates(described.bank, q, allowed_bank[q]), dtype=np.int64)
        for q in tqdm(range(len(frames)), desc=f"P1 {method.name}", unit="query", disable=not progress)
    ]
    positions = np.asarray(positions)
    for q, chosen in enumerate(candidates):
        if len(chosen):
            gaps = np.linalg.norm(positions[frames[chosen]] - positions[frames[q]], axis=1)
            nearest_candidate[frames[q]] = gaps.min()
    counts = np.array([len(c) for c in candidates])
    if counts.sum() == 0:
        return best_index, best_distance, nearest_candidate
    queries = np.repeat(np.arange(len(frames)), counts)
    targets = np.concatenate(candidates)
    # every (query, candidate) pair in one call, so a learned distance runs in full batches
    distances = method.pair_distances(described.bank, queries, targets, progress=progress)
    slices = tqdm(
        list(enumerate(zip(np.cumsum(counts) - counts, counts, strict=True))),
        unit="query",
        desc=f"P1 {method.name} pick",
        disable=not progress,
    )
    for q, (start, count) in slices:
        if count:
            k, score = method.choose(
                described.bank, q, targets[start : start + count], distances[start : start + count]
            )
            best_index[frames[q]] = frames[targets[start + k]]
            best_distance[frames[q]] = score
    return best_index, best_distance, nearest_candidate


def pair_distances(described: Described) -> np.ndarray | None:
    """Full n x n distance matrix (inf for failed frames), or None when over the method's pair budget."""
    frames = np.nonzero(described.valid)[0]
    if len(frames) ** 2 > described.method.max_p2_pairs:
        return None
    n = len(described.valid)
    matrix = np.full((n, n), np.inf)
    if len(frames):
        all_rows = np.arange(len(frames))
        matrix[np.ix_(frames, frames)] = described.method.distances(described.bank, all_rows, all_rows)
    return matrix


def score_method(described: Described, positions, allowed, progress: bool = True) -> MethodResult:
    """Every protocol for one method's descriptors."""
    method = described.method
    start = time.perf_counter()
    best_index, best_distance, nearest_candidate = top1_matches(described, allowed, positions, progress)
    query_seconds = time.perf_counter() - start
    top1 = evaluate_top1(best_index, best_distance, positions, allowed)
    matrix = pair_distances(described)
    p2 = evaluate_pairs(matrix, positions, allowed) if matrix is not None else None
    metrics = {
        **top1.summary(),
        "ap_p2": p2.average_precision if p2 else None,
        "max_f1_p2": p2.max_f1 if p2 else None,
        "candidate_recall": candidate_recall(nearest_candidate, positions, allowed),
        "descriptor_recall": ranked_recall(described, positions, allowed),
    }
    n_valid = int(described.valid.sum())
    details = {
        "n_failed": len(described.failures),
        "failures": dict(list(described.failures.items())[:20]),
        "describe_ms": 1000 * described.seconds / max(len(described.valid), 1),
        "query_ms": 1000 * query_seconds / max(n_valid, 1),
        "p2": "full distance matrix"
        if p2
        else f"skipped: {n_valid**2} pairs exceed the method's budget of {method.max_p2_pairs}",
        **method.summary(),
    }
    return MethodResult(method.name, metrics, top1.p1, p2, details)


def ranked_recall(described: Described, positions, allowed) -> dict | None:
    """Candidate recall@1/10/50 of the method's pre-selecting descriptor over its valid frames (None for a method
    without one): how deep the candidate stage must look (issue #20)."""
    descriptors = described.method.ranking_descriptors(described.bank) if described.bank is not None else None
    if descriptors is None:
        return None
    frames = np.nonzero(described.valid)[0]
    return descriptor_recall(descriptors, np.asarray(positions)[frames], np.asarray(allowed)[np.ix_(frames, frames)])


def candidate_recall(nearest_candidate: np.ndarray, positions, allowed) -> float | None:
    """Share of revisit queries with a true place (< 4 m) among their pre-selected candidates: what the
    re-ranking stage can recover at best (1 for an exhaustive method); None without revisits."""
    gt = ground_truth_distances(np.asarray(positions))
    revisit = np.where(np.asarray(allowed, dtype=bool), gt, np.inf).min(axis=1) < POSITIVE_M
    if not revisit.any():
        return None
    return float((nearest_candidate[revisit] < POSITIVE_M).mean())


def protocol_summary(exclusion: Exclusion) -> dict:
    return {
        "exclusion": exclusion.describe(),
        "p1": f"top-1 per query; TP if ground truth < {POSITIVE_M:g} m; recall over queries with a revisit",
        "p2": f"all allowed pairs, positive if ground truth < {POSITIVE_M:g} m",
        "logg3d": f"TP <= {LOGG3D_POSITIVE_M:g} m, FP only > {LOGG3D_NEGATIVE_M:g} m",
        "ap": "area under the step PR curve, sum (R_k - R_k-1) P_k",
    }


def json_safe(value):
    """NaN / inf -> None and numpy scalars -> Python, recursively, for a strict JSON report."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def prepare_run(
    sequence_path, methods, exclusion: Exclusion, stride: int, max_frames: int | None, options: MethodOptions
):
    """(sequence, frame indices, methods, query x database mask, positions) shared by the detection runs."""
    sequence = Sequence.open(sequence_path)
    sequence.require_poses()
    indices = select_frames(sequence, stride, max_frames)
    detectors = build_methods(methods, options)
    times = sequence.times[indices] if sequence.times is not None else None
    allowed = exclusion.allowed(sequence.frame_ids[indices], times)
    return sequence, indices, detectors, allowed, sequence.positions[indices]


@dataclass
class DetectionEvaluation:
    """``evaluate_detection``'s outcome: the report and each method's scores with its PR curves."""

    report: dict
    results: list[MethodResult]


def evaluate_detection(
    sequence_path,
    methods="findernet,scancontext,scancontext-levelled,m2dp",
    exclusion: Exclusion = Exclusion(),
    stride: int = 1,
    max_frames: int | None = None,
    options: MethodOptions = MethodOptions(),
    progress: bool = True,
    use_gravity: bool = True,
    submap: SubmapConfig = SubmapConfig(),
) -> DetectionEvaluation:
    """Describe and score every method on the sequence; the report holds the keys of docs/reports.md.
    ``use_gravity``: the levelling methods level by the sequence's gravity.txt when it has one; ``submap``:
    every method describes submaps of several scans instead of single scans."""
    sequence, indices, detectors, allowed, positions = prepare_run(
        sequence_path, methods, exclusion, stride, max_frames, options
    )
    described = describe_frames(sequence, indices, detectors, progress=progress, use_gravity=use_gravity, submap=submap)
    results = [score_method(d, positions, allowed, progress) for d in described]
    reference = evaluate_top1(np.full(len(indices), -1), np.full(len(indices), np.inf), positions, allowed)
    report = {
        "sequence": str(sequence_path),
        "config": options.model,
        "n_frames": len(indices),
        "n_queries": reference.n_queries,
        "n_revisits": reference.n_revisits,
        "stride": stride,
        "protocol": protocol_summary(exclusion),
        "levelling": levelling_summary(use_gravity and sequence.gravity is not None),
        "submap": submap.to_dict(),
        "methods": {r.name: r.metrics for r in results},
        "method_details": {r.name: r.details for r in results},
    }
    return DetectionEvaluation(json_safe(report), results)
