"""The inter-robot detector's decoded-DEM cache stays bounded and returns the same DEMs after eviction."""

from __future__ import annotations

import numpy as np
import torch

from findernet.models import FinderNet, ModelConfig
from findernet.multirobot import keyframes, wire


def test_decoded_dem_cache_is_bounded(tmp_path, monkeypatch):
    torch.manual_seed(0)
    model = FinderNet(ModelConfig.cpu()).eval()
    detector = keyframes.InterRobotDetector(model, "A", tmp_path)
    monkeypatch.setattr(keyframes, "DECODED_CACHE", 2)
    rng = np.random.default_rng(0)
    frames = [wire.Keyframe("B", k, 0.0, rng.random((4, 50, 50), dtype=np.float32), 0.0, 0.0,
                            np.zeros(4, np.float32), 1.8) for k in range(4)]
    first = detector.decoded_dem(frames[0]).copy()
    for frame in frames[1:]:
        detector.decoded_dem(frame)
    assert len(detector._dems) == 2 and ("B", 0) not in detector._dems
    np.testing.assert_array_equal(detector.decoded_dem(frames[0]), first)
    detector.close_stores()
