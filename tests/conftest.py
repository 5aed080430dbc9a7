"""Shared fixtures: the real KITTI frames (skipped when ../shared is absent) and the --run-slow switch."""
# ruff: noqa: I001  (findernet is imported first so its thread defaults apply before numpy loads)

from pathlib import Path

import findernet  # noqa: F401
import numpy as np
import pytest

KITTI_HEAD = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_head"


def pytest_addoption(parser):
    parser.addoption("--run-slow", action="store_true", help="also run tests marked slow (long fuzzing, training)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--run-slow"):
        return
    skip = pytest.mark.skip(reason="slow: enable with --run-slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def kitti_head() -> Path:
    if not (KITTI_HEAD / "velodyne" / "000000.bin").is_file():
        pytest.skip("real KITTI frames (../shared/data/kitti00_head) not available")
    return KITTI_HEAD


@pytest.fixture(scope="session")
def kitti_scan(kitti_head) -> np.ndarray:
    from findernet.io import read_scan

    return read_scan(kitti_head / "velodyne" / "000000.bin")
