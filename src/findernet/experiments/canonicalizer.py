"""Canonicalizer ablation (seed 7.5.1): roll/pitch error of coarse (RANSAC) vs fine (least-squares) alignment.

Pairs of scans < 4 m apart each get their own known random roll, pitch and yaw. Both are levelled;
if levelling is right, the rotation between the two levelled frames, built from the known rotations
and the ground-truth relative pose, is a pure yaw. Its remaining roll and pitch are the errors.
With the sequence's gravity.txt (and ``use_gravity``), each scan is levelled with its IMU up direction,
rotated by the same known rotation. A pair with a scan refused as ambiguous (AmbiguousGroundError) is not scored,
but levelled again without the refusal, so that the report says how far off the refused pairs would have been.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from tqdm import tqdm

from findernet.canonical import CanonicalScan, canonicalize, levelling_summary
from findernet.config import CanonicalConfig
from findernet.errors import AmbiguousGroundError, ConfigError, NoGroundPlaneError, SequenceError
from findernet.geometry import matrix_rpy, relative_pose, rpy_matrix, se3, transform_points
from findernet.io import Sequence


def sample_pairs(sequence: Sequence, n: int, rng: np.random.Generator, max_distance: float = 4.0) -> np.ndarray:
    """n index pairs (i != j) closer than max_distance; a scan with itself when there are no poses."""
    if sequence.poses is None:
        singles = rng.integers(0, len(sequence), n)
        return np.column_stack([singles, singles])
    positions = sequence.positions
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    close = np.argwhere((distance < max_distance) & ~np.eye(len(positions), dtype=bool))
    if len(close) == 0:
        raise SequenceError(f"{sequence.root}: no two scans are closer than {max_distance} m")
    return close[rng.integers(0, len(close), n)]


def tilt_errors_deg(rotation_a, known_a, relative, known_b, rotation_b) -> tuple[float, float]:
    """|roll|, |pitch| of levelled-a <- levelled-b, which is a pure yaw when both levellings are right."""
    between = rotation_a @ known_a @ relative @ known_b.T @ rotation_b.T
    roll, pitch, _ = matrix_rpy(between)
    return abs(np.degrees(roll)), abs(np.degrees(pitch))


def _level(points: np.ndarray, config: CanonicalConfig, up) -> tuple[CanonicalScan, bool]:
    """The scan levelled, and whether it was refused as ambiguous (then levelled without the refusal)."""
    try:
        return canonicalize(points, config, up), False
    except AmbiguousGroundError:
        return canonicalize(points, replace(config, refuse_ambiguous=False), up), True


@dataclass(frozen=True)
class CanonicalizerResult:
    """The experiment's report and what its histogram needs: |roll|, |pitch| (deg) per scored pair and stage."""

    report: dict
    coarse: np.ndarray  # pairs x 2
    fine: np.ndarray  # pairs x 2


def run_canonicalizer_experiment(
    sequence_path,
    pairs: int = 100,
    max_deg: float = 60.0,
    seed: int = 0,
    config: CanonicalConfig = CanonicalConfig(),
    progress: bool = True,
    use_gravity: bool = True,
) -> CanonicalizerResult:
    """Level ``pairs`` randomly tilted pairs of nearby scans with both stages and measure the tilt left."""
    if pairs < 1 or not 0 <= max_deg <= 89:
        raise ConfigError("experiment canonicalizer: --pairs >= 1 and 0 <= --max-deg <= 89 required")
    sequence = Sequence.open(sequence_path)
    gravity = sequence.gravity if use_gravity else None
    rng = np.random.default_rng(seed)
    chosen = sample_pairs(sequence, pairs, rng)
    errors = {"coarse": [], "fine": []}
    refused = []  # the fine errors of pairs refused as ambiguous, levelled without the refusal
    cache: dict[int, np.ndarray] = {}
    failed = 0
    for i, j in tqdm(chosen, desc="canonicalizer", unit="pair", disable=not progress):
        relative = np.eye(3) if sequence.poses is None else relative_pose(sequence.poses[i], sequence.poses[j])[:3, :3]
        known, levelled, ambiguous = [], [], False
        for k in (i, j):
            if k not in cache:
                cache[k] = sequence.scan(k)
            rotation = rpy_matrix(*np.radians(rng.uniform(-max_deg, max_deg, 2)), rng.uniform(-np.pi, np.pi))
            known.append(rotation)
            up = None if gravity is None else rotation @ gravity[k]
            try:
                scan, refused_as_ambiguous = _level(transform_points(se3(rotation), cache[k]), config, up)
            except NoGroundPlaneError:
                break
            levelled.append(scan)
            ambiguous |= refused_as_ambiguous
        if len(levelled) < 2:  # a scan the canonicalizer declines to level: counted, not scored
            failed += 1
            continue
        stages = [(refused, "fine")] if ambiguous else [(errors[stage], stage) for stage in errors]
        for scored, stage in stages:
            est_a, est_b = (getattr(c, stage).rotation for c in levelled)
            scored.append(tilt_errors_deg(est_a, known[0], relative, known[1], est_b))
        failed += ambiguous
    if not errors["fine"]:
        raise NoGroundPlaneError(f"{sequence.root}: no pair could be levelled")
    coarse, fine = np.array(errors["coarse"]), np.array(errors["fine"])
    report = {
        "sequence": str(sequence.root),
        "config": config.to_dict(),
        "n": int(len(fine)),
        "max_deg": max_deg,
        "seed": seed,
        "levelling": levelling_summary(gravity is not None),
        "coarse_roll_deg": float(coarse[:, 0].mean()),
        "coarse_pitch_deg": float(coarse[:, 1].mean()),
        "fine_roll_deg": float(fine[:, 0].mean()),
        "fine_pitch_deg": float(fine[:, 1].mean()),
        "coarse_p95_deg": float(np.percentile(coarse, 95)),
        "fine_p95_deg": float(np.percentile(fine, 95)),
        "fine_median_deg": float(np.median(fine.max(axis=1))),
        "fine_over_5deg": int((fine.max(axis=1) > 5.0).sum()),
        "fine_over_30deg": int((fine.max(axis=1) > 30.0).sum()),  # a plane this far off: a wall taken for ground
        "not_levelled": failed,
        "ambiguous": len(refused),
        "ambiguous_over_5deg": int(sum(max(e) > 5.0 for e in refused)),
        "ambiguous_over_30deg": int(sum(max(e) > 30.0 for e in refused)),
        "seed_paper": {
            "coarse_roll_deg": 3.249,
            "coarse_pitch_deg": 4.158,
            "fine_roll_deg": 1.260,
            "fine_pitch_deg": 1.352,
        },
    }
    return CanonicalizerResult(report, coarse, fine)
