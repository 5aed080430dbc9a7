"""Reruns of the paper's experiments: each computes its report (and what its figure needs); the runners of
``findernet.apps.experiments`` write them."""
