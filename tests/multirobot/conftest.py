"""Fixtures of the multi-robot tests: robots in one box world, and the deterministic test model."""

from __future__ import annotations

import pytest
from agent_runner import Agents
from multirobot_world import box_world, pooling_model, sensor_pose, write_sequence

from findernet.models import save_weights


@pytest.fixture(scope="session")
def model_weights(tmp_path_factory):
    return save_weights(pooling_model(), tmp_path_factory.mktemp("weights") / "pooling.safetensors")


@pytest.fixture(scope="session")
def robot_sequences(tmp_path_factory):
    """Three robots in one world: A drives y = 0, B drives y = 90 and C y = -90 (no overlap), except one
    planted revisit each: B's scan 2 and C's scan 1 look at A's scans 3 and 1 from a shifted pose
    (C's turned by 180 degrees)."""
    world = box_world(7, extent=260.0, boxes=700)
    root = tmp_path_factory.mktemp("robots")
    a = [sensor_pose(-40.0 + 12.0 * k, 0.0, 5.0 * k) for k in range(6)]
    b = [sensor_pose(-40.0 + 12.0 * k, 90.0, 90.0) for k in range(5)]
    c = [sensor_pose(-40.0 + 12.0 * k, -90.0, -30.0) for k in range(4)]
    b[2] = sensor_pose(a[3][0, 3] + 1.0, 0.6, 15.0)
    c[1] = sensor_pose(a[1][0, 3] - 0.8, -0.5, 185.0)
    return {
        name: write_sequence(root / name, world, poses, seed)
        for seed, (name, poses) in enumerate({"A": a, "B": b, "C": c}.items())
    }


@pytest.fixture
def agents(tmp_path, model_weights):
    runner = Agents(tmp_path, model_weights)
    yield runner
    runner.stop()
