import json

import numpy as np
import pytest

from findernet.apps.experiments import run_canonicalizer
from findernet.errors import ConfigError
from findernet.experiments.canonicalizer import run_canonicalizer_experiment, tilt_errors_deg
from findernet.geometry import rpy_matrix


def test_tilt_error_is_zero_for_exact_levelling_and_sees_a_wrong_one():
    known_a = rpy_matrix(0.3, -0.2, 1.0)
    known_b = rpy_matrix(-0.5, 0.4, -2.0)
    # exact levelling of each rotated scan = the inverse of its known rotation (up to any yaw)
    level_a = rpy_matrix(0, 0, 0.7) @ known_a.T
    level_b = known_b.T
    assert max(tilt_errors_deg(level_a, known_a, np.eye(3), known_b, level_b)) < 1e-9
    off = rpy_matrix(np.radians(2.0), 0, 0.7) @ known_a.T  # levelled a keeps a 2 deg roll
    roll, pitch = tilt_errors_deg(off, known_a, np.eye(3), known_b, level_b)
    assert roll == pytest.approx(2.0, abs=1e-6) and pitch < 1e-6


def test_experiment_on_real_kitti(kitti_head, tmp_path):
    result = run_canonicalizer(kitti_head, out=tmp_path, pairs=6, max_deg=60)
    report = result.report
    assert report["n"] == 6
    assert report["fine_roll_deg"] < 0.5 and report["fine_pitch_deg"] < 0.5
    saved = json.loads((tmp_path / "report.json").read_text())
    for key in (
        "n",
        "coarse_roll_deg",
        "coarse_pitch_deg",
        "fine_roll_deg",
        "fine_pitch_deg",
        "sequence",
        "config",
        "findernet_version",
    ):
        assert key in saved
    assert (tmp_path / "canonicalizer_errors.png").stat().st_size > 0
    assert result.lines[0] == "6 pairs, rotations up to +-60 deg: mean |error| roll / pitch"
    assert result.lines[-1] == f"wrote {tmp_path}/report.json"


def test_bad_parameters(kitti_head):
    with pytest.raises(ConfigError):
        run_canonicalizer_experiment(kitti_head, pairs=0)
