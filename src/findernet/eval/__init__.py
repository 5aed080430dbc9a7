"""Evaluation helpers: detection metrics, baselines and trajectory accuracy."""
