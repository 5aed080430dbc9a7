"""The shipped weights load, match their model cards, and rank real KITTI frames sensibly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from findernet.models import ModelConfig, load_model, weights_path

KITTI = Path(__file__).resolve().parents[3] / "shared" / "data" / "kitti00_head"  # beside the checkout


def _shipped(name: str) -> Path:
    path = weights_path(name)
    if not path.is_file():
        pytest.skip(f"no shipped weights {path}")
    return path


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_shipped_weights_load_and_match_their_card(name):
    path = _shipped(name)
    model = load_model(name)
    assert not model.training
    card = json.loads(path.with_suffix(".json").read_text())
    assert card["config"] == model.config.to_dict()
    expected = ModelConfig.named(name)
    assert (model.config.dem.size, model.config.dem.resolution) == (expected.dem.size, expected.dem.resolution)
    assert card["training"]["epochs"] >= 1 and "ap_p1" in card["validation"]
    assert all(torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_shipped_weights_rank_a_near_pair_above_a_far_pair_on_kitti(name):
    """kitti00_head: frame 2 is ~1.7 m from frame 0, frame 15 ~13 m; the near one must be closer."""
    _shipped(name)
    if not KITTI.is_dir():
        pytest.skip("kitti00_head not available")
    from findernet.dem import dem_from_points
    from findernet.io import Sequence

    sequence = Sequence.open(KITTI)
    index = {int(f): k for k, f in enumerate(sequence.frame_ids)}
    positions = sequence.positions
    assert np.linalg.norm(positions[index[0]] - positions[index[2]]) < 4
    assert np.linalg.norm(positions[index[0]] - positions[index[15]]) > 10
    model = load_model(name)
    dems = [dem_from_points(sequence.scan(index[f]), model.config.dem)[1].heights for f in (0, 2, 15)]
    with torch.no_grad():
        latents = model.encode(torch.from_numpy(np.stack(dems))[:, None])
        near, far = model.distance(latents[[0, 0]], latents[[1, 2]]).tolist()
    assert near < far, f"d(0, 2) = {near:.4f} should be below d(0, 15) = {far:.4f}"
