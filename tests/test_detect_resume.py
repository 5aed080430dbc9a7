"""Resumable, forgiving ``findernet detect``: skipped scans, partial results, settings checks, and a run
killed with SIGKILL midway that --resume completes into the uninterrupted run's exact loops.csv."""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from findernet.cli import main
from findernet.database import PlaceDatabase
from findernet.detect import LoopDetector
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import write_poses
from findernet.models import FinderNet, ModelConfig, save_weights
from test_detect import synthetic_scan


def ground_less_scan() -> np.ndarray:
    """Points all above the sensor: no ground plane to level the scan on."""
    sky = np.random.default_rng(0).normal(size=(5000, 3)) * 10
    sky[:, 2] = np.abs(sky[:, 2]) + 1.0
    return np.c_[sky, np.zeros(len(sky))].astype(np.float32)


def write_sequence(root: Path, places: list, n_ground: int = 4000) -> Path:
    """One synthetic scan per entry, 30 m apart per place along x; "empty" writes a 0-byte file (unreadable),
    "sky" a scan without ground (cannot be levelled); both are posed at the origin."""
    (root / "velodyne").mkdir(parents=True)
    poses = []
    for k, place in enumerate(places):
        path = root / "velodyne" / f"{k:06d}.bin"
        if place == "empty":
            path.write_bytes(b"")
        else:
            write_kitti_bin(path, ground_less_scan() if place == "sky" else synthetic_scan(place, n_ground, seed=k))
        pose = np.eye(4)
        pose[0, 3] = 30.0 * place if isinstance(place, int) else 0.0
        poses.append(pose)
    write_poses(root / "poses.txt", np.array(poses))
    return root


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return save_weights(FinderNet(ModelConfig.cpu()).eval(), tmp_path_factory.mktemp("w") / "random.safetensors")


@pytest.fixture(scope="module")
def small(weights, tmp_path_factory) -> tuple[list, Path]:
    """Detect options on eight scans, and the output of an uninterrupted run. Scan 3 revisits scan 0; scan 5
    is unreadable; scan 7 revisits scan 4, three frames back: outside the window of 2 frames only because the
    window counts the skipped scan (the last two keyframes before scan 7 are 4 and 6)."""
    root = tmp_path_factory.mktemp("small")
    sequence = write_sequence(root / "seq", [0, 1, 2, 0, 4, "empty", 6, 4])
    options = [
        "--sequence",
        str(sequence),
        "--weights",
        str(weights),
        "--exclusion",
        "2",
        "--threshold",
        "1e9",
        "--use-poses",
        "--verify",
        "0",
    ]
    assert main(["detect", "--out", str(root / "whole"), *options]) == 0
    return options, root / "whole"


def _same_results(out: Path, reference: Path) -> None:
    for name in ("loops.csv", "best_matches.csv"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    resumed, whole = (json.loads((d / "report.json").read_text()) for d in (out, reference))
    assert resumed["completed"] and resumed["resumed_scans"] > 0
    ignore = ("resumed_scans", "database", "median_ms")
    assert {k: v for k, v in resumed.items() if k not in ignore} == {k: v for k, v in whole.items() if k not in ignore}


def test_skipped_scans_are_reported_and_keep_the_frame_window(small, capsys):
    _, whole = small
    report = json.loads((whole / "report.json").read_text())
    assert report["completed"] and report["error"] is None and report["n_keyframes"] == 7
    assert report["skipped"]["count"] == 1 and report["resumed_scans"] == 0
    (skipped,) = report["skipped"]["scans"]
    assert skipped["frame"] == 5 and skipped["file"].endswith("000005.bin") and "empty file" in skipped["reason"]
    assert skipped["error"] == "ScanReadError"
    assert [r.split(",")[:2] for r in (whole / "loops.csv").read_text().splitlines()[1:]] == [["3", "0"], ["7", "4"]]
    with PlaceDatabase(whole / "places.db", create=False) as database:
        assert database.ids.tolist() == [0, 1, 2, 3, 4, 6, 7]


def test_a_run_stopped_at_a_bad_scan_keeps_its_results_and_resumes(small, tmp_path, capsys):
    options, whole = small
    out = tmp_path / "out"
    assert main(["detect", "--out", str(out), "--no-skip-invalid", *options]) == 2
    assert "000005.bin" in capsys.readouterr().err
    partial = json.loads((out / "report.json").read_text())
    assert not partial["completed"] and "ScanReadError" in partial["error"] and partial["n_processed"] == 5
    assert partial["n_queries"] == 2 and (out / "loops.csv").read_text().splitlines()[1].startswith("3,0,")
    assert main(["detect", "--out", str(out), *options]) == 2  # the database is not silently reused
    assert "--resume" in capsys.readouterr().err
    assert main(["detect", "--out", str(out), "--resume", *options[:-1], "1"]) == 2  # another --verify
    assert "detection.verify: 0 -> 1" in capsys.readouterr().err
    assert main(["detect", "--out", str(out), "--resume", *options]) == 0
    printed = capsys.readouterr().out
    assert "resumed: 5 scans" in printed and "skipped 1 of 8 scans (1 ScanReadError)" in printed
    _same_results(out, whole)


def test_an_interrupted_run_keeps_its_results_and_resumes(small, tmp_path, monkeypatch, capsys):
    options, whole = small
    query, calls = LoopDetector.query, []

    def interrupted(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 3:  # the query of scan 6
            raise KeyboardInterrupt
        return query(self, *args, **kwargs)

    monkeypatch.setattr(LoopDetector, "query", interrupted)
    out = tmp_path / "out"
    assert main(["detect", "--out", str(out), *options]) == 130
    partial = json.loads((out / "report.json").read_text())
    assert not partial["completed"] and partial["error"].startswith("KeyboardInterrupt")
    assert partial["n_processed"] == 6 and partial["skipped"]["count"] == 1 and partial["loops"] == 1
    assert len((out / "loops.csv").read_text().splitlines()) == 2
    monkeypatch.setattr(LoopDetector, "query", query)
    assert main(["detect", "--out", str(out), "--resume", "--precision", "bfloat16", *options]) == 2
    assert "precision" in capsys.readouterr().err  # another arithmetic would not continue the same run
    assert main(["detect", "--out", str(out), "--resume", *options]) == 0
    _same_results(out, whole)


def _keyframes_stored(path: Path) -> int:
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as conn:
            return conn.execute("SELECT count(*) FROM keyframes").fetchone()[0]
    except sqlite3.Error:  # not created yet
        return 0


@pytest.mark.parametrize("n_scans", [120, pytest.param(300, marks=pytest.mark.slow)])
def test_run_killed_midway_resumes_to_the_uninterrupted_loops(n_scans, tmp_path):
    """Three laps over n/3 places (real revisits for the shipped weights), an unreadable scan before the kill
    and a ground-less one after it; the killed run's --resume must give byte-identical results."""
    laps = n_scans // 3
    places: list = [k % laps for k in range(n_scans)]
    places[n_scans // 4], places[3 * n_scans // 4] = "empty", "sky"
    sequence = write_sequence(tmp_path / "seq", places)
    command = [
        sys.executable,
        "-m",
        "findernet.cli",
        "detect",
        "--sequence",
        str(sequence),
        "--exclusion",
        str(laps // 2),
        "--threads",
        "1",
    ]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    started = time.perf_counter()
    reference = subprocess.Popen([*command, "--out", str(whole)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    victim = subprocess.Popen([*command, "--out", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while _keyframes_stored(killed / "places.db") < n_scans // 2 and victim.poll() is None:
            time.sleep(0.1)
    finally:
        victim.send_signal(signal.SIGKILL)
        victim.wait(timeout=60)
    assert victim.returncode == -signal.SIGKILL
    interrupted = json.loads((killed / "report.json").read_text())
    assert not interrupted["completed"]  # written when the run started
    resumed_started = time.perf_counter()
    resume = subprocess.run([*command, "--out", str(killed), "--resume"], capture_output=True, text=True, timeout=600)
    resumed_seconds = time.perf_counter() - resumed_started
    assert resume.returncode == 0, resume.stderr
    assert reference.wait(timeout=600) == 0, reference.stderr.read()
    print(
        f"{n_scans} scans: killed and resumed in {time.perf_counter() - started:.1f} s (resume {resumed_seconds:.1f} s)"
    )

    _same_results(killed, whole)
    report = json.loads((killed / "report.json").read_text())
    assert n_scans // 2 <= report["resumed_scans"] < n_scans
    assert [s["error"] for s in report["skipped"]["scans"]] == ["ScanReadError", "NoGroundPlaneError"]
    assert report["loops"] >= n_scans // 3 and report["loops_correct"] >= 0.9 * report["loops"]
    with PlaceDatabase(killed / "places.db", create=False) as database:
        frames = [k for k, place in enumerate(places) if isinstance(place, int)]
        assert database.ids.tolist() == frames  # no keyframe twice, none missing
