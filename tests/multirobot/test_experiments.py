"""Bandwidth and multi-robot experiments: report keys, sizes on real KITTI frames, closure through the wire."""

from __future__ import annotations

import json

import numpy as np
import pytest
from multirobot_world import box_world, pooling_model, sensor_pose, write_sequence

from findernet.cli import main
from findernet.experiments.bandwidth import dem_bytes, range_image, run_bandwidth


def test_range_image_keeps_the_nearest_return_per_pixel():
    points = np.array([[10.0, 0.0, 0.0, 0.0], [5.0, 0.0, 0.0, 0.0], [0.0, -20.0, -3.0, 0.0]], np.float32)
    image = range_image(points)
    assert image.shape == (64, 1024) and image.dtype == np.uint16
    assert sorted(image[image > 0].tolist()) == [500, round(np.hypot(20, 3) * 100)]


def test_dem_bytes_compresses_an_empty_grid_to_almost_nothing():
    assert dem_bytes(np.zeros((500, 500), np.float32)) < 100
    assert dem_bytes(np.random.default_rng(0).uniform(0, 20, (500, 500))) > 100_000


def test_bandwidth_on_real_kitti_frames_meets_the_wire_target(kitti_head):
    """Two real HDL-64 scans: the 4-bit wire message stays under 2 kB, ~1000x below the raw scan."""
    report = run_bandwidth(kitti_head, pooling_model(), scans=2, bits=4, bits_sweep=(8, 4))
    b = report["bytes"]
    assert report["n_scans"] == 2 and report["ap_p1_float"] is None  # kitti00_head holds no loop
    assert b["raw"] > 1_800_000 and 5_000 < report["dem_paper_grid"] < 20_000
    assert b["latent_wire"] <= 2048 and b["raw"] / b["latent_wire"] >= 950
    assert b["latent_wire"] < b["dem"] < b["range_image"] < b["raw"] and b["latent_wire"] < b["latent_fp32"]
    assert report["wire_by_bits"]["4"]["bytes"] < report["wire_by_bits"]["8"]["bytes"]


@pytest.fixture(scope="module")
def revisit_sequence(tmp_path_factory):
    """A drive out and back: scan 6 revisits scan 1 (0.8 m off, turned 180 degrees)."""
    world = box_world(3)
    poses = [sensor_pose(-30.0 + 12.0 * k, 0.0) for k in range(6)] + [sensor_pose(-17.2, 0.4, 180.0)]
    return write_sequence(tmp_path_factory.mktemp("revisit") / "seq", world, poses, seed=5)


def test_bandwidth_command_writes_report_and_table(tmp_path, revisit_sequence, model_weights):
    out = tmp_path / "out"
    assert (
        main(
            [
                "experiment",
                "bandwidth",
                "--sequence",
                str(revisit_sequence),
                "--scans",
                "7",
                "--exclusion",
                "2",
                "--bits-sweep",
                "2",
                "--weights",
                str(model_weights),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    for key in ("sequence", "config", "findernet_version", "n_scans", "bytes", "ap_p1_float", "ap_p1_wire"):
        assert key in report
    assert set(report["bytes"]) == {"raw", "range_image", "dem", "latent_fp32", "latent_wire"}
    assert report["n_scans"] == 7 and report["n_revisits"] >= 1
    assert 0.0 <= report["ap_p1_wire"] <= 1.0 and 0.0 <= report["ap_p1_float"] <= 1.0
    assert set(report["wire_by_bits"]) == {"8", "2"}
    assert "| latent on the wire (8-bit) |" in (out / "table.md").read_text()


def test_bandwidth_command_rejects_bad_bit_widths(tmp_path, revisit_sequence, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["experiment", "bandwidth", "--sequence", str(revisit_sequence), "--bits", "9", "--out", str(tmp_path)])
    assert exit_.value.code == 2 and "--bits: must be in 1..8" in capsys.readouterr().err
    assert (
        main(
            [
                "experiment",
                "bandwidth",
                "--sequence",
                str(revisit_sequence),
                "--bits-sweep",
                "8,9",
                "--out",
                str(tmp_path),
            ]
        )
        == 2
    )
    assert "1..8 bits" in capsys.readouterr().err


def test_multi_robot_command_detects_and_closes_the_planted_revisit(tmp_path, robot_sequences, model_weights):
    out = tmp_path / "out"
    assert (
        main(
            [
                "experiment",
                "multi-robot",
                "--database",
                str(robot_sequences["A"]),
                "--queries",
                str(robot_sequences["B"]),
                "--weights",
                str(model_weights),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    for key in ("sequence", "config", "findernet_version", "ap_p1", "rte_m", "rre_deg", "n_queries"):
        assert key in report
    assert report["n_queries"] == 5 and report["n_revisits"] == 1
    closure = report["closure_ground_truth_pairs"]
    assert closure["success_rate"] == 1.0 and report["rte_m"] < 1.0 and report["rre_deg"] < 2.0
    assert report["bytes_per_keyframe"]["queries"] < 2048


def test_multi_robot_command_builds_submap_keyframes_when_asked(tmp_path, robot_sequences, model_weights):
    out = tmp_path / "out"
    assert (
        main(
            [
                "experiment",
                "multi-robot",
                "--database",
                str(robot_sequences["A"]),
                "--queries",
                str(robot_sequences["B"]),
                "--weights",
                str(model_weights),
                "--submap-scans",
                "2",
                "--submap-drift",
                "1%",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    submap = {
        "scans": 2,
        "step": 1,
        "centred": False,
        "drift": 0.01,
        "yaw_drift_deg_per_m": None,
        "scale_drift": 0.0,
        "drift_seed": 0,
    }
    assert report["config"]["submap"] == submap and report["n_queries"] == 5
    assert "keyframes of 2 scans, 1 apart, merged with 1.0% odometry drift" in (out / "summary.md").read_text()
    with pytest.raises(SystemExit) as exit_:
        main(
            [
                "experiment",
                "multi-robot",
                "--database",
                str(robot_sequences["A"]),
                "--queries",
                str(robot_sequences["B"]),
                "--submap-step",
                "0",
                "--out",
                str(out),
            ]
        )
    assert exit_.value.code == 2


def test_distractor_maps_grow_the_database_without_a_false_ground_truth(tmp_path, robot_sequences, model_weights):
    """B's queries searched against A plus a copy of B itself moved 10 km away: the copy is the most similar
    place for every query, and never a true one, so the database grows by its keyframes and no revisit is added."""
    out = tmp_path / "out"
    arguments = ["experiment", "multi-robot", "--database", str(robot_sequences["A"])]
    arguments += ["--queries", str(robot_sequences["B"]), "--weights", str(model_weights), "--out", str(out)]
    assert main([*arguments, "--distractors", str(robot_sequences["B"])]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["n_database"] == report["n_database_own"] + report["n_queries"]
    assert report["n_revisits"] == 1 and report["config"]["distractors"] == [str(robot_sequences["B"])]
    assert report["descriptor_recall"]["n_revisits"] == 1
    assert report["descriptor_recall"]["recall_at_1"] == 0.0  # its own copy ranks first
    assert report["query_ms"]["median"] > 0
    assert "search per query" in (out / "summary.md").read_text()
