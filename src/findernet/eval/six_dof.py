"""The 6-DOF experiment (seed 7.6, Fig 11): detection under synthetic 6-DOF viewpoint changes.

At level L every query and database cloud gets its own rotation about the sensor: roll and pitch uniform
in (-L, L) degrees and a uniform random yaw (R = Rz(yaw) Ry(pitch) Rx(roll)). The rotations depend only
on (seed, level, frame index), and each rotated cloud is built once and handed to every method, so all
methods see exactly the same clouds. Positions are unchanged (the rotation is about the sensor).
"""

from __future__ import annotations

import numpy as np

from findernet.canonical import levelling_summary
from findernet.errors import ConfigError
from findernet.eval.detection import describe_frames, json_safe, prepare_run, protocol_summary, score_method
from findernet.eval.methods import MethodOptions
from findernet.eval.metrics import Exclusion, evaluate_top1
from findernet.geometry import rpy_matrix

METRICS = ("ap_p1", "max_f1_p1", "recall_at_1", "ap_p2", "max_f1_logg3d")


def parse_levels(text) -> list[float]:
    """'0,10,20' -> [0.0, 10.0, 20.0]; ConfigError on anything outside [0, 90)."""
    try:
        levels = [float(v) for v in (text.split(",") if isinstance(text, str) else text)]
    except ValueError as exc:
        raise ConfigError(f"--levels must be comma-separated degrees, got {text!r}") from exc
    if not levels or any(not 0 <= v < 90 for v in levels):
        raise ConfigError(f"--levels must be degrees in [0, 90), got {text!r}")
    return levels


def level_rotations(n: int, level_deg: float, seed: int = 0) -> np.ndarray:
    """n x 3 x 3 rotations for one level: roll, pitch ~ U(-L, L) deg, yaw ~ U(-180, 180) deg."""
    rng = np.random.default_rng([seed, int(round(level_deg * 1000))])
    roll, pitch = np.radians(rng.uniform(-level_deg, level_deg, size=(2, n)))
    yaw = rng.uniform(-np.pi, np.pi, size=n)
    if not n:
        return np.zeros((0, 3, 3))
    return np.stack([rpy_matrix(r, p, y) for r, p, y in zip(roll, pitch, yaw, strict=True)])


def evaluate_six_dof(
    sequence,
    levels=(0, 10, 20, 30, 40, 50, 60),
    methods="findernet,scancontext,scancontext-levelled,m2dp",
    exclusion: Exclusion = Exclusion(),
    stride: int = 1,
    max_frames: int | None = None,
    seed: int = 0,
    options: MethodOptions = MethodOptions(),
    progress: bool = True,
    use_gravity: bool = True,
) -> dict:
    """Every method at every level; report with ``levels`` and one list per metric (docs/reports.md)."""
    levels = parse_levels(levels)
    sequence_path = sequence
    sequence, indices, detectors, allowed, positions = prepare_run(
        sequence_path, methods, exclusion, stride, max_frames, options
    )
    per_method = {m.name: {key: [] for key in METRICS} for m in detectors}
    failures = {m.name: [] for m in detectors}
    for level in levels:
        rotations = level_rotations(len(indices), level, seed)
        described = describe_frames(
            sequence, indices, detectors, rotations, progress, label=f"level {level:g}", use_gravity=use_gravity
        )
        for d in described:
            result = score_method(d, positions, allowed, progress)
            for key in METRICS:
                per_method[d.method.name][key].append(result.metrics[key])
            failures[d.method.name].append(result.details["n_failed"])
    reference = evaluate_top1(np.full(len(indices), -1), np.full(len(indices), np.inf), positions, allowed)
    return json_safe(
        {
            "sequence": str(sequence_path),
            "config": options.model,
            "levels": levels,
            "seed": seed,
            "n_frames": len(indices),
            "n_queries": reference.n_queries,
            "n_revisits": reference.n_revisits,
            "protocol": {
                **protocol_summary(exclusion),
                "rotations": "per cloud: roll, pitch ~ U(-L, L) deg, yaw ~ U(-180, 180) deg, about the "
                "sensor, identical for every method",
            },
            "levelling": levelling_summary(use_gravity and sequence.gravity is not None),
            "methods": per_method,
            "n_failed": failures,
            "method_details": {m.name: m.summary() for m in detectors},
        }
    )
