"""Loop-detection evaluation: the protocols of docs/evaluation.md, baselines (Scan Context, M2DP), 6-DOF experiment."""

from findernet.eval.metrics import Exclusion, PRCurve, evaluate_pairs, evaluate_top1

__all__ = ["Exclusion", "PRCurve", "evaluate_pairs", "evaluate_top1"]
