"""Fixtures shared by the model tests."""

from __future__ import annotations

import numpy as np
import pytest
from town import box_town


@pytest.fixture(scope="session")
def town() -> np.ndarray:
    return box_town()
