"""The inter-robot detector's decoded-DEM cache stays bounded and returns the same DEMs after eviction."""

from __future__ import annotations

import numpy as np
import torch

from findernet.models import FinderNet, ModelConfig
from findernet.multirobot import keyframes, wire


def test_decoded_dem_cache_is_bounded(tmp_path, monkeypatch):
    torch.manual_seed(0)
    model = FinderNet(ModelConfig.cpu()).eval()
    monkeypatch.setattr(keyframes, "DECODED_CACHE_BYTES", 2 * 200 * 200 * 4)  # two cpu DEMs
    detector = keyframes.InterRobotDetector(model, "A", tmp_path)
    rng = np.random.default_rng(0)
    frames = [
        wire.KeyframeMessage(
            "B", k, 0.0, rng.random((4, 50, 50), dtype=np.float32), 0.0, 0.0, np.zeros(4, np.float32), 1.8
        )
        for k in range(4)
    ]
    first = detector.decoded_dem(frames[0]).copy()
    for frame in frames[1:]:
        detector.decoded_dem(frame)
    assert len(detector._dems) == 2 and ("B", 0) not in detector._dems
    np.testing.assert_array_equal(detector.decoded_dem(frames[0]), first)
    detector.close_stores()


def test_received_keyframes_are_matched_behind_the_store_and_the_backlog_survives_a_restart(tmp_path):
    torch.manual_seed(0)
    model = FinderNet(ModelConfig.cpu()).eval()
    rng = np.random.default_rng(0)

    def frame(robot, k):
        return wire.KeyframeMessage(
            robot, k, 0.0, rng.random((4, 50, 50), dtype=np.float32), 0.0, 0.0, np.zeros(4, np.float32), 1.8
        )

    detector = keyframes.InterRobotDetector(model, "A", tmp_path)
    detector.add(frame("A", 0))
    detector.store([frame("B", k) for k in range(3)])
    detector.add(frame("A", 1))  # matched against B's three now: B's are matched against A/0 only, later
    assert detector.backlog == 3 and detector.known("B") == {0, 1, 2}
    detector.close_stores()
    restarted = keyframes.InterRobotDetector(model, "A", tmp_path)
    assert restarted.backlog == 3, "stored but not yet matched: still to match after a restart"
    assert [own for _, _, own in restarted._backlog] == [1, 1, 1], "each against the own keyframes held then"
    restarted.detect_backlog(budget_s=60.0)
    assert restarted.backlog == 0
    restarted.close_stores()
    again = keyframes.InterRobotDetector(model, "A", tmp_path)
    assert again.backlog == 0 and again.get("B", 2) is not None and again.get("B", 3) is None
    again.close_stores()
