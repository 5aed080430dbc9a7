"""The in-memory search both experiments score with: the allowed mask is obeyed and a copy of a scan is found."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from findernet.models import load_model
from findernet.retrieval import best_matches


@pytest.mark.parametrize(
    ("verify", "top_k", "screen", "grid"),
    [(0, 5, 0, "search"), (2, 5, 0, "search"), (2, 2, 5, "search"), (2, 2, 5, "fast")],
)
def test_best_matches_obeys_the_mask_and_finds_a_copy(verify, top_k, screen, grid):
    """Also when the descriptor's five nearest are screened down to two by the coarse DYT (on either grid), as the
    detector does."""
    model = load_model("cpu")
    size = model.config.dem.size
    dems = np.random.default_rng(0).uniform(0, 3, (5, 1, size, size)).astype(np.float32)
    with torch.inference_mode():
        latents = model.encode(torch.from_numpy(dems)).numpy()
    latents = np.concatenate([latents, latents[:1]])  # scan 5 is a copy of scan 0
    allowed = np.zeros((6, 6), bool)
    allowed[5, :5] = True  # scan 5 may match any other; scan 4 only 1 and 2; the rest nothing
    allowed[4, 1:3] = True
    index, score = best_matches(model, latents, allowed, top_k=top_k, verify=verify, screen=screen, screen_grid=grid)
    assert index[:4].tolist() == [-1, -1, -1, -1] and np.isinf(score[:4]).all()
    assert index[4] in (1, 2) and np.isfinite(score[4])
    assert index[5] == 0
