import json

import numpy as np
import pytest

from findernet.apps.experiments import run_canonicalizer
from findernet.canonical import canonicalize
from findernet.config import CanonicalConfig
from findernet.errors import ConfigError, NoGroundPlaneError
from findernet.experiments.canonicalizer import run_canonicalizer_experiment, tilt_errors_deg
from findernet.geometry import rpy_matrix
from findernet.io import Sequence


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
        "ambiguous",
        "ambiguous_over_5deg",
        "ambiguous_over_30deg",
        "sequence",
        "config",
        "findernet_version",
    ):
        assert key in saved
    assert (tmp_path / "canonicalizer_errors.png").stat().st_size > 0
    assert (
        result.lines[0] == "6 pairs, rotations up to +-60 deg, levelled on the ground plane: mean |error| roll / pitch"
    )
    assert result.lines[-1] == f"wrote {tmp_path}/report.json"


def _with_gravity(kitti_head, root, tilt=np.eye(3)):
    """kitti_head's scans and poses with a gravity.txt: each scan's true up (-y of KITTI's camera world), tilted."""
    root.mkdir()
    for name in ("velodyne", "poses", "calib.txt", "times.txt"):
        (root / name).symlink_to(kitti_head / name)
    sequence = Sequence.open(root)
    up = np.tile([0.0, 0.0, 1.0], (sequence.frame_ids.max() + 1, 1))  # lines go by frame number
    up[sequence.frame_ids] = sequence.poses[:, :3, :3].transpose(0, 2, 1) @ (tilt @ np.array([0.0, -1.0, 0.0]))
    np.savetxt(root / "gravity.txt", up)
    return root


def test_experiment_levels_with_the_imu_gravity_rotated_with_each_scan(kitti_head, tmp_path):
    report = run_canonicalizer(_with_gravity(kitti_head, tmp_path / "imu"), out=tmp_path / "a", pairs=6).report
    assert report["levelling"] == "ground plane within the IMU's gravity (gravity.txt)"
    assert report["not_levelled"] == 0 and report["fine_roll_deg"] < 0.5 and report["fine_pitch_deg"] < 0.5
    wrong = _with_gravity(kitti_head, tmp_path / "wrong", rpy_matrix(np.radians(90.0), 0.0, 0.0))  # up: sideways
    with pytest.raises(NoGroundPlaneError, match="no pair could be levelled"):
        run_canonicalizer(wrong, out=tmp_path / "b", pairs=6)
    assert run_canonicalizer(wrong, out=tmp_path / "c", pairs=6, use_gravity=False).report["not_levelled"] == 0


def test_bad_parameters(kitti_head):
    with pytest.raises(ConfigError):
        run_canonicalizer_experiment(kitti_head, pairs=0)


def test_pairs_refused_as_ambiguous_are_counted_and_measured_apart(kitti_head):
    """With min_ground_share at the median share of the KITTI frames, about half of them are refused: their pairs
    leave the means, are counted as ambiguous and are still levelled to say how far off they would have been."""
    sequence = Sequence.open(kitti_head)
    shares = [canonicalize(sequence.scan(k)).ground_share for k in range(len(sequence))]
    config = CanonicalConfig(min_ground_share=float(np.median(shares)))
    report = run_canonicalizer_experiment(kitti_head, pairs=20, max_deg=30, config=config, progress=False).report
    assert 0 < report["ambiguous"] == report["not_levelled"] < 20
    assert report["n"] + report["not_levelled"] == 20
    assert report["ambiguous_over_5deg"] == report["ambiguous_over_30deg"] == 0  # KITTI levels well either way
    default = run_canonicalizer_experiment(kitti_head, pairs=20, max_deg=30, progress=False).report
    assert default["ambiguous"] == 0 and default["n"] == 20
