"""Loop-detection protocols of docs/evaluation.md: P1 (top-1), P2 (all pairs), the LoGG3D-Net variant, Recall@1.

Distances are "small = same place": a query (or pair) is *detected* at threshold t when its distance is
<= t. Every protocol is one sweep of t over the finite distances, counting per item whether a detection
is a true positive, a false positive or neither, and which items are false negatives when detected or
when missed. Items with an infinite distance (a method failed on the scan) are never detected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.distance import cdist

from findernet.errors import ConfigError

POSITIVE_M = 4.0  # docs/evaluation.md: a revisit is a ground-truth distance below 4 m
LOGG3D_POSITIVE_M = 3.0  # LoGG3D-Net: true positive at <= 3 m
LOGG3D_NEGATIVE_M = 20.0  # LoGG3D-Net: false positive only beyond 20 m


@dataclass(frozen=True)
class Exclusion:
    """Which database scans a query may match: frame numbers more than ``frames`` apart, or, when
    ``seconds`` is set, timestamps more than ``seconds`` apart; ``past_only`` keeps only earlier scans."""

    frames: int = 50
    seconds: float | None = None
    past_only: bool = False

    def __post_init__(self):
        if self.frames < 0:
            raise ConfigError(f"exclusion: frames must be >= 0, got {self.frames}")
        if self.seconds is not None and self.seconds < 0:
            raise ConfigError(f"exclusion: seconds must be >= 0, got {self.seconds}")

    def allowed(self, frame_ids, times=None) -> np.ndarray:
        """n x n bool matrix: allowed[i, j] = query i may be matched against database scan j."""
        frame_ids = np.asarray(frame_ids, dtype=np.int64)
        if self.seconds is not None:
            if times is None:
                raise ConfigError("a time-based exclusion needs timestamps (times.txt), and the sequence has none")
            times = np.asarray(times, dtype=np.float64)
            allowed = np.abs(times[:, None] - times[None, :]) > self.seconds
        else:
            allowed = np.abs(frame_ids[:, None] - frame_ids[None, :]) > self.frames
        if self.past_only:
            allowed &= frame_ids[None, :] < frame_ids[:, None]
        return allowed

    def describe(self) -> str:
        window = f"{self.seconds:g} s" if self.seconds is not None else f"{self.frames} frames"
        return f"|i - j| > {window}" + (", earlier scans only" if self.past_only else "")


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall at each distinct finite distance threshold, in increasing threshold order."""

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray

    @property
    def average_precision(self) -> float:
        """Area under the step PR curve, sum over thresholds of (R_k - R_k-1) P_k; NaN with no positive."""
        if len(self.recall) == 0 or not np.all(np.isfinite(self.recall)):
            return float("nan")
        previous = np.concatenate([[0.0], self.recall[:-1]])
        return float(np.sum((self.recall - previous) * self.precision))

    @property
    def max_f1(self) -> float:
        """Best F1 over the thresholds; 0 when nothing is ever right, NaN with no positive at all."""
        if len(self.recall) == 0 or not np.all(np.isfinite(self.recall)):
            return float("nan")
        total = self.precision + self.recall
        f1 = np.divide(2 * self.precision * self.recall, total, out=np.zeros_like(total), where=total > 0)
        return float(f1.max())


def sweep(distances, tp, fp, fn_if_detected, fn_if_missed) -> PRCurve:
    """PR curve of items detected when their distance <= threshold.

    Per item (bool arrays): ``tp``/``fp`` say what a detection counts as (both False: ignored),
    ``fn_if_detected``/``fn_if_missed`` whether the item is a false negative when detected/missed.
    Recall = TP / (TP + FN) at each threshold; precision = TP / (TP + FP) (1 when nothing is detected).
    """
    distances = np.asarray(distances, dtype=np.float64)
    flags = [np.asarray(a, dtype=bool) for a in (tp, fp, fn_if_detected, fn_if_missed)]
    if any(f.shape != distances.shape for f in flags) or distances.ndim != 1:
        raise ValueError("sweep: distances and flags must be 1-D arrays of the same length")
    finite = np.isfinite(distances)
    missed_total = int(flags[3].sum())
    order = np.argsort(distances[finite], kind="stable")
    sorted_distances = distances[finite][order]
    cum = [np.cumsum(f[finite][order]) for f in flags]
    if len(sorted_distances) == 0:
        empty = np.zeros(0)
        return PRCurve(empty, empty, empty)
    # Evaluate only at the last item of each run of equal distances (ties are detected together).
    last = np.r_[np.nonzero(np.diff(sorted_distances))[0], len(sorted_distances) - 1]
    true_pos, false_pos, fn_det, fn_miss = (c[last].astype(np.float64) for c in cum)
    false_neg = fn_det + (missed_total - fn_miss)
    detected = true_pos + false_pos
    precision = np.divide(true_pos, detected, out=np.ones_like(true_pos), where=detected > 0)
    relevant = true_pos + false_neg
    recall = np.divide(true_pos, relevant, out=np.full_like(true_pos, np.nan), where=relevant > 0)
    return PRCurve(sorted_distances[last], precision, recall)


RECALL_AT = (1, 10, 50)


def descriptor_recall(descriptors: np.ndarray, positions, allowed) -> dict:
    """Candidate recall@k (k in RECALL_AT) of unit descriptors ranked by cosine similarity: the share of revisit
    queries (a true place < POSITIVE_M among their ``allowed`` scans) with one among their k most similar allowed
    scans; ``n_revisits`` beside it, and None recalls without revisits."""
    allowed = np.asarray(allowed, dtype=bool)
    truth = np.where(allowed, ground_truth_distances(positions), np.inf)
    revisit = truth.min(axis=1) < POSITIVE_M
    if not revisit.any():
        return {"n_revisits": 0, **{f"recall_at_{k}": None for k in RECALL_AT}}
    descriptors = np.asarray(descriptors, dtype=np.float64)
    similarity = np.where(allowed, descriptors @ descriptors.T, -np.inf)[revisit]
    hits = np.take_along_axis(truth[revisit], np.argsort(-similarity, axis=1), axis=1) < POSITIVE_M
    return {"n_revisits": int(revisit.sum()), **{f"recall_at_{k}": float(hits[:, :k].any(1).mean()) for k in RECALL_AT}}


def ground_truth_distances(positions: np.ndarray, rows=None, cols=None) -> np.ndarray:
    """Euclidean distances between sensor positions (rows x cols; all x all by default)."""
    positions = np.asarray(positions, dtype=np.float64)
    a = positions if rows is None else positions[rows]
    b = positions if cols is None else positions[cols]
    return cdist(a, b)


@dataclass(frozen=True)
class Top1Result:
    """P1, Recall@1 and the LoGG3D-Net variant from each query's best match."""

    p1: PRCurve
    logg3d: PRCurve
    recall_at_1: float
    n_queries: int
    n_revisits: int

    def summary(self) -> dict:
        return {
            "ap_p1": self.p1.average_precision,
            "max_f1_p1": self.p1.max_f1,
            "recall_at_1": self.recall_at_1,
            "max_f1_logg3d": self.logg3d.max_f1,
        }


def evaluate_top1(best_index, best_distance, positions, allowed) -> Top1Result:
    """Score each query's top-1 (index into the same scans, -1 / inf when it has none).

    P1: TP when the match is < 4 m away, FP otherwise; recall over queries with a true revisit among
    their allowed scans. LoGG3D-Net: TP at <= 3 m, FP beyond 20 m, a missed query with a scan <= 3 m
    is a false negative. Recall@1: share of revisit queries whose top-1 is < 4 m away (no threshold).
    """
    best_index = np.asarray(best_index, dtype=np.int64)
    best_distance = np.asarray(best_distance, dtype=np.float64)
    allowed = np.asarray(allowed, dtype=bool)
    n = len(best_index)
    if allowed.shape != (n, n) or len(best_distance) != n or len(positions) != n:
        raise ValueError("evaluate_top1: best_index, best_distance, positions and allowed disagree in size")
    gt = ground_truth_distances(positions)
    nearest = np.where(allowed, gt, np.inf).min(axis=1) if n else np.zeros(0)
    has_match = best_index >= 0
    match_gt = np.full(n, np.inf)
    match_gt[has_match] = gt[np.nonzero(has_match)[0], best_index[has_match]]
    distance = np.where(has_match, best_distance, np.inf)

    revisit = nearest < POSITIVE_M
    correct = match_gt < POSITIVE_M
    p1 = sweep(distance, correct, ~correct, revisit & ~correct, revisit)

    revisit3 = nearest <= LOGG3D_POSITIVE_M
    logg3d = sweep(distance, match_gt <= LOGG3D_POSITIVE_M, match_gt > LOGG3D_NEGATIVE_M, np.zeros(n, bool), revisit3)
    n_revisits = int(revisit.sum())
    recall_at_1 = float((correct & revisit).sum() / n_revisits) if n_revisits else float("nan")
    return Top1Result(p1, logg3d, recall_at_1, n, n_revisits)


def evaluate_pairs(distance_matrix, positions, allowed) -> PRCurve:
    """P2: every allowed pair (i > j, or j < i only when ``allowed`` is causal) labelled by GT < 4 m."""
    distance_matrix = np.asarray(distance_matrix, dtype=np.float64)
    allowed = np.asarray(allowed, dtype=bool)
    n = len(positions)
    if distance_matrix.shape != (n, n) or allowed.shape != (n, n):
        raise ValueError("evaluate_pairs: distance matrix, positions and allowed disagree in size")
    rows, cols = np.nonzero(np.tril(allowed, k=-1))
    label = ground_truth_distances(positions)[rows, cols] < POSITIVE_M
    none = np.zeros(len(rows), bool)
    return sweep(distance_matrix[rows, cols], label, ~label, none, label)


def p1_summary(run, sequence, exclusion: int) -> dict:
    """P1 AP / max F1 / Recall@1 of a ``detect.SequenceRun``'s best matches against the sequence's ground truth,
    over the scans it processed: a skipped scan is no candidate, and as a query it found nothing."""
    position = {int(f): k for k, f in enumerate(sequence.frame_ids)}
    row = {f: r for r, f in enumerate(run.frame_ids)}
    best_index = np.array([-1 if m is None else row[m.candidate_id] for m in run.best], dtype=np.int64)
    best_distance = np.array([math.inf if m is None else m.score for m in run.best])
    order = np.array([position[f] for f in run.frame_ids], dtype=np.int64)
    allowed = order[None, :] < order[:, None] - exclusion  # what detect_sequence searched: older, outside window
    allowed[:, [row[s.frame] for s in run.skipped]] = False
    result = evaluate_top1(best_index, best_distance, sequence.positions[order], allowed)
    return {**result.summary(), "n_revisits": result.n_revisits}
