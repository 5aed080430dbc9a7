"""Closure evaluation (docs/evaluation.md): every ground-truth loop pair < 4 m outside the exclusion window.

For each pair (query i, earlier scan j) the closure estimates T_ij = relative_pose(pose_i, pose_j) from
the DEMs alone and after GICP; success = translation error < 2 m and rotation error < 5 deg. Pairs
are also binned by the ground-truth yaw between the two visits (same direction, ~90 deg, opposite).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from findernet.closure import ClosureConfig, close_inputs, prepare_scan, refine_closure
from findernet.config import DEMConfig
from findernet.errors import FinderNetError, SequenceError
from findernet.eval.detection import json_safe
from findernet.eval.metrics import Exclusion
from findernet.geometry import matrix_rpy, pose_error, relative_pose
from findernet.io import Sequence

SUCCESS_M = 2.0
SUCCESS_DEG = 5.0
NEGATIVE_M = 20.0  # unrelated pairs for the verification check are farther apart than this
STAGES = ("dem", "icp")


def loop_pairs(positions: np.ndarray, frame_ids, times, exclusion: Exclusion, max_distance: float = 4.0):
    """(i, j) index pairs, i later than j, closer than max_distance and allowed by the exclusion window."""
    pairs = cKDTree(positions).query_pairs(max_distance, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    frame_ids = np.asarray(frame_ids, dtype=np.int64)
    pairs = np.where((frame_ids[pairs[:, 0]] > frame_ids[pairs[:, 1]])[:, None], pairs, pairs[:, ::-1])
    if exclusion.seconds is not None:
        if times is None:
            raise SequenceError("a time-based exclusion needs times.txt, and the sequence has none")
        keep = np.abs(times[pairs[:, 0]] - times[pairs[:, 1]]) > exclusion.seconds
    else:
        keep = np.abs(frame_ids[pairs[:, 0]] - frame_ids[pairs[:, 1]]) > exclusion.frames
    pairs = pairs[keep]
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))].astype(np.int64)


def subsample_pairs(pairs: np.ndarray, max_pairs: int | None, seed: int = 0) -> np.ndarray:
    """At most max_pairs pairs, drawn uniformly with a fixed seed and kept in sequence order."""
    if max_pairs is None or len(pairs) <= max_pairs:
        return pairs
    keep = np.sort(np.random.default_rng(seed).choice(len(pairs), size=max_pairs, replace=False))
    return pairs[keep]


def heading_class(yaw_deg: float) -> str:
    """same (< 45 deg), orthogonal (45-135 deg) or opposite (> 135 deg) revisit direction."""
    yaw = abs(yaw_deg)
    return "same" if yaw < 45 else "orthogonal" if yaw <= 135 else "opposite"


def summarize(errors: np.ndarray, accepted: np.ndarray | None = None) -> dict:
    """Closure block of docs/reports.md from N x 2 (m, deg) errors; NaN rows (failed closures) count as failures."""
    n = len(errors)
    finite = np.all(np.isfinite(errors), axis=1)
    success = finite & (errors[:, 0] < SUCCESS_M) & (errors[:, 1] < SUCCESS_DEG)

    def mean(values):
        return float(np.mean(values)) if len(values) else float("nan")

    out = {
        "success_rate": float(success.mean()) if n else float("nan"),
        "rte_m": mean(errors[success, 0]),
        "rre_deg": mean(errors[success, 1]),
        "rte_all_m": mean(errors[finite, 0]),
        "rre_all_deg": mean(errors[finite, 1]),
        "rte_median_m": float(np.median(errors[finite, 0])) if finite.any() else float("nan"),
        "rre_median_deg": float(np.median(errors[finite, 1])) if finite.any() else float("nan"),
        "n_success": int(success.sum()),
        "n_failed_closure": int((~finite).sum()),
    }
    if accepted is not None:
        out["accept_rate"] = float(accepted.mean()) if n else float("nan")
        out["accepted_correct"] = int((accepted & success).sum())
        out["accepted_wrong"] = int((accepted & ~success).sum())
        out["rejected_correct"] = int((~accepted & success).sum())
    return out


def closure_model(name: str = "none", device: str = "cpu", weights=None, grid: str = "cpu"):
    """(model, DEM grid) of a closure run: ``name`` "none" gives no model and the ``grid`` configuration's grid
    (cpu | paper); "cpu" / "paper" load that model (shipped weights or ``weights``) and use its grid."""
    from findernet.models import ModelConfig, load_model

    if name == "none":
        return None, ModelConfig.named(grid).dem
    model = load_model(name, device=device, weights=weights)
    return model, model.config.dem


@dataclass
class ClosureEvaluation:
    """``evaluate_closure``'s outcome: the report, one row per loop pair and per negative pair, and the
    (m, deg) errors of each stage (N x 2, NaN for a failed closure)."""

    report: dict
    pairs: list[dict]
    negatives: list[dict]
    errors: dict[str, np.ndarray]


class _InputCache:
    """Prepared scans by index; loop pairs come in sequence order, so a small LRU covers most reuse."""

    def __init__(self, sequence, model, config: ClosureConfig, dem_config, capacity: int = 128):
        self.sequence, self.model, self.config, self.dem_config = sequence, model, config, dem_config
        self.capacity = capacity
        self.items: dict[int, object] = {}
        self.prepare_s = 0.0
        self.prepared = 0

    def __call__(self, k: int):
        """The prepared scan k; a scan that cannot be prepared raises its FinderNetError every time."""
        if k not in self.items:
            start = time.perf_counter()
            try:
                self.items[k] = prepare_scan(
                    self.sequence.scan(k),
                    self.model,
                    self.config,
                    self.dem_config,
                    name=str(self.sequence.scan_paths[k]),
                )
            except FinderNetError as exc:
                self.items[k] = exc
            self.prepare_s += time.perf_counter() - start
            self.prepared += 1
            if len(self.items) > self.capacity:
                self.items.pop(next(iter(self.items)))
        item = self.items[k] = self.items.pop(k)  # most recently used last
        if isinstance(item, FinderNetError):
            raise item
        return item


def _false_accepts(sequence, cache, model, config: ClosureConfig, negatives: int, seed: int, progress: bool):
    """Share of distant pairs (> NEGATIVE_M apart) that a stage accepts with a wrong pose.

    Scans 20-40 m apart may still overlap and close correctly; accepting those is no error, so a false
    accept is an accepted pair whose pose misses the success thresholds against the ground truth.
    """
    from tqdm import tqdm

    if negatives <= 0:
        return None
    rng = np.random.default_rng(seed + 1)
    positions, poses = sequence.positions, sequence.require_poses()
    accepted = {stage: [] for stage in STAGES}
    wrong = {stage: [] for stage in STAGES}
    rows = []
    scores = {"dem_fitness": [], "psr": [], "icp_fitness": []}
    draws = rng.integers(0, len(sequence), size=(50 * negatives, 2))
    far = draws[np.linalg.norm(positions[draws[:, 0]] - positions[draws[:, 1]], axis=1) > NEGATIVE_M][:negatives]
    if len(far) == 0:
        return None
    for i, j in tqdm(far, desc="negatives", unit="pair", disable=not progress):
        try:
            a, b = cache(int(i)), cache(int(j))
            closure = close_inputs(a, b, model, replace(config, icp=False))
            refined = refine_closure(closure, a.cloud, b.cloud, config)
        except FinderNetError:
            continue
        truth = relative_pose(poses[i], poses[j])
        for stage, result in (("dem", closure), ("icp", refined)):
            metres, degrees = pose_error(result.T, truth)
            accepted[stage].append(result.accepted)
            wrong[stage].append(result.accepted and not (metres < SUCCESS_M and degrees < SUCCESS_DEG))
        rows.append(
            {
                "query": int(sequence.frame_ids[i]),
                "match": int(sequence.frame_ids[j]),
                "distance_m": float(np.linalg.norm(truth[:3, 3])),
                "dem_fitness": closure.dem_fitness,
                "psr": closure.psr,
                "icp_fitness": refined.fitness,
                "dem_accepted": closure.accepted,
                "icp_accepted": refined.accepted,
                "dem_wrong": wrong["dem"][-1],
                "icp_wrong": wrong["icp"][-1],
            }
        )
        for key, value in (
            ("dem_fitness", closure.dem_fitness),
            ("psr", closure.psr),
            ("icp_fitness", refined.fitness),
        ):
            scores[key].append(value)
    return {
        "n_negatives": len(accepted["dem"]),
        "min_distance_m": NEGATIVE_M,
        "pairs": rows,
        **{f"{stage}_false_accept_rate": float(np.mean(wrong[stage])) if wrong[stage] else None for stage in STAGES},
        **{f"{stage}_accept_rate": float(np.mean(accepted[stage])) if accepted[stage] else None for stage in STAGES},
        **{f"{key}_max": float(np.max(v)) if v else None for key, v in scores.items()},
    }


def evaluate_closure(
    sequence,
    model,
    grid: DEMConfig,
    model_name: str = "none",
    weights=None,
    config: ClosureConfig = ClosureConfig(),
    exclusion: Exclusion = Exclusion(),
    max_distance: float = 4.0,
    max_pairs: int | None = None,
    seed: int = 0,
    negatives: int = 0,
    progress: bool = True,
) -> ClosureEvaluation:
    """Run DEM-only and DEM+GICP closure on the sequence's loop pairs.

    ``model`` None registers raw DEMs on ``grid``; a FinderNet model (``closure_model``) closes on its decoded
    DEMs. ``model_name`` and ``weights`` name them in the report. ``negatives`` > 0 also closes that many random
    pairs > NEGATIVE_M apart, to measure how often the verification score accepts a wrong loop.
    """
    from tqdm import tqdm

    sequence = Sequence.open(sequence)
    poses = sequence.require_poses()
    dem_only = replace(config, icp=False)
    all_pairs = loop_pairs(sequence.positions, sequence.frame_ids, sequence.times, exclusion, max_distance)
    if len(all_pairs) == 0:
        raise SequenceError(
            f"{sequence.root}: no ground-truth loop pairs closer than {max_distance} m outside "
            f"the exclusion window ({exclusion.describe()})"
        )
    pairs = subsample_pairs(all_pairs, max_pairs, seed)

    config = replace(config, icp=True)
    cache = _InputCache(sequence, model, config, grid)
    errors = {stage: np.full((len(pairs), 2), np.nan) for stage in STAGES}
    accepted = {stage: np.zeros(len(pairs), dtype=bool) for stage in STAGES}
    timing = {stage: [] for stage in STAGES}
    classes, rows = [], []
    for n, (i, j) in enumerate(tqdm(pairs, desc="closure", unit="pair", disable=not progress)):
        truth = relative_pose(poses[i], poses[j])
        yaw_true = float(np.degrees(matrix_rpy(truth[:3, :3])[2]))
        classes.append(heading_class(yaw_true))
        row = {
            "query": int(sequence.frame_ids[i]),
            "match": int(sequence.frame_ids[j]),
            "distance_m": float(np.linalg.norm(truth[:3, 3])),
            "yaw_true_deg": yaw_true,
        }
        try:
            a, b = cache(int(i)), cache(int(j))
            start = time.perf_counter()
            closure = close_inputs(a, b, model, dem_only)
            middle = time.perf_counter()
            refined = refine_closure(closure, a.cloud, b.cloud, config)
            end = time.perf_counter()
        except FinderNetError as exc:  # e.g. no ground plane: the pair counts as a failed closure
            rows.append({**row, "error": f"{type(exc).__name__}: {exc}"})
            continue
        timing["dem"].append(middle - start)
        timing["icp"].append(end - start)
        for stage, result in (("dem", closure), ("icp", refined)):
            errors[stage][n] = pose_error(result.T, truth)
            accepted[stage][n] = result.accepted
        rows.append(
            {
                **row,
                "dem_error": errors["dem"][n].tolist(),
                "icp_error": errors["icp"][n].tolist(),
                "dem_fitness": closure.dem_fitness,
                "peak": closure.peak,
                "psr": closure.psr,
                "icp_fitness": refined.fitness,
            }
        )

    verification = _false_accepts(sequence, cache, model, config, negatives, seed, progress)
    negative_rows = verification.pop("pairs") if verification else []
    classes = np.array(classes)
    report = {
        "sequence": str(sequence.root),
        "config": {
            "closure": config.to_dict(),
            "dem": grid.to_dict(),
            "model": model_name,
            "weights": None if weights is None else str(weights),
            "max_distance_m": max_distance,
            "exclusion": exclusion.describe(),
            "max_pairs": max_pairs,
            "seed": seed,
            "success": f"translation < {SUCCESS_M:g} m and rotation < {SUCCESS_DEG:g} deg",
        },
        "n_pairs": int(len(pairs)),
        "n_pairs_total": int(len(all_pairs)),
        "dem": summarize(errors["dem"], accepted["dem"]),
        "icp": summarize(errors["icp"], accepted["icp"]),
        "by_heading": {
            name: {
                "n_pairs": int((classes == name).sum()),
                **{stage: summarize(errors[stage][classes == name]) for stage in STAGES},
            }
            for name in ("same", "orthogonal", "opposite")
            if (classes == name).any()
        },
        "verification": verification,
        "ms_per_pair": {
            stage: {
                "mean": 1e3 * float(np.mean(timing[stage])) if timing[stage] else None,
                "median": 1e3 * float(np.median(timing[stage])) if timing[stage] else None,
            }
            for stage in STAGES
        },
        "ms_prepare_per_scan": 1e3 * cache.prepare_s / max(1, cache.prepared),
        "timing_note": "ms_per_pair excludes per-scan preparation (canonicalize, rasterize, encode, GICP "
        "preprocessing), which ms_prepare_per_scan reports; icp includes the DEM stage",
    }
    return ClosureEvaluation(json_safe(report), json_safe(rows), json_safe(negative_rows), errors)
