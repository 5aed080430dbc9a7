"""Reruns of the paper's experiments: each writes report.json and its figure."""
