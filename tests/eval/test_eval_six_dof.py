"""The 6-DOF experiment (seed 7.6): seeded rotations, identical for every method; report and plot."""

import json

import numpy as np
import pytest

from findernet.cli import main
from findernet.errors import ConfigError
from findernet.eval import methods as methods_lib
from findernet.eval.six_dof import level_rotations, parse_levels
from findernet.geometry import matrix_rpy


def test_level_rotations_are_seeded_and_bounded():
    a, b = level_rotations(50, 30.0, seed=3), level_rotations(50, 30.0, seed=3)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, level_rotations(50, 30.0, seed=4))
    angles = np.degrees([matrix_rpy(r) for r in a])  # roll, pitch, yaw
    assert np.all(np.abs(angles[:, :2]) < 30.0)
    assert np.abs(angles[:, :2]).max() > 20.0  # the range is used, not just a corner of it
    assert np.ptp(angles[:, 2]) > 300.0  # yaw spans the circle
    flat = np.degrees([matrix_rpy(r) for r in level_rotations(20, 0.0)])
    np.testing.assert_allclose(flat[:, :2], 0.0, atol=1e-9)


def test_parse_levels():
    assert parse_levels("0,10,60") == [0.0, 10.0, 60.0]
    for bad in ("", "a,b", "95", "-10"):
        with pytest.raises(ConfigError):
            parse_levels(bad)


class Recorder(methods_lib.ScanContextMethod):
    """Scan Context that keeps a fingerprint of every cloud it is given."""

    seen: dict = {}

    def describe(self, points):
        Recorder.seen.setdefault(self.name, []).append(points[:, :3].astype(np.float64).sum(axis=0))
        return super().describe(points)


def test_every_method_sees_the_same_rotated_clouds(circuit_sequence, tmp_path, monkeypatch):
    monkeypatch.setitem(methods_lib.METHODS, "rec-a", Recorder)
    monkeypatch.setitem(methods_lib.METHODS, "rec-b", Recorder)
    Recorder.seen = {}
    code = main(
        [
            "experiment",
            "six-dof",
            "--sequence",
            str(circuit_sequence),
            "--methods",
            "rec-a,rec-b",
            "--levels",
            "0,40",
            "--exclusion",
            "10",
            "--stride",
            "2",
            "--seed",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    a, b = np.array(Recorder.seen["rec-a"]), np.array(Recorder.seen["rec-b"])
    assert a.shape == (32, 3)  # 16 frames x 2 levels
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[:16], a[16:])  # a new draw at each level
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["levels"] == [0.0, 40.0] and report["sequence"] == str(circuit_sequence)  # the folder, no repr
    for name in ("rec-a", "rec-b"):
        assert all(
            len(report["methods"][name][key]) == 2
            for key in ("ap_p1", "max_f1_p1", "recall_at_1", "ap_p2", "max_f1_logg3d")
        )
    assert report["methods"]["rec-a"] == report["methods"]["rec-b"]
    assert {"sequence", "config", "findernet_version", "n_queries", "n_revisits"} <= set(report)
    assert (tmp_path / "six_dof.png").stat().st_size > 1000


def test_levelling_keeps_scan_context_working_under_roll_and_pitch(circuit_sequence):
    from findernet.eval.metrics import Exclusion
    from findernet.eval.six_dof import evaluate_six_dof

    report = evaluate_six_dof(
        circuit_sequence, "0,30", "scancontext,scancontext-levelled", Exclusion(frames=10), stride=1, progress=False
    )
    raw, levelled = report["methods"]["scancontext"]["ap_p2"], report["methods"]["scancontext-levelled"]["ap_p2"]
    assert levelled[1] > raw[1]  # at +-30 deg the raw descriptor degrades, the levelled one much less
    assert levelled[1] > 0.8
