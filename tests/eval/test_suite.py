"""The generalization suite: the small subset end to end (tiny held-out sets), resuming, the real sets when present."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from findernet.apps import suite
from findernet.cli import main
from findernet.eval.heldout import SMALL_SETS

NCLT = Path(__file__).resolve().parents[3] / "shared" / "data" / "nclt_keyframes"


@pytest.fixture(scope="module")
def small_suite(tmp_path_factory):
    """The small suite's held-out sets, every task, written once for the module."""
    out = tmp_path_factory.mktemp("suite")
    report = suite.run(
        out=out,
        sets=suite.held_out_sets(small=True),
        data_root=out / "no-data",
        progress=False,
        pairs=20,
        log=lambda _: None,
    ).report
    return out, report


def test_small_suite_writes_one_row_per_set_with_every_column(small_suite):
    out, report = small_suite
    assert [row["set"] for row in report["rows"]] == [s.name for s in SMALL_SETS]
    assert report["failures"] == {}
    for row in report["rows"]:
        for key, _ in suite.COLUMNS:
            assert key in row, key
        assert 0.0 <= row["p1_ap/findernet"] <= 1.0 and 0.0 <= row["p1_ap/scancontext"] <= 1.0
        assert 0.0 <= row["candidate_recall/findernet"] <= 1.0
        assert row["descriptor_recall@1/findernet"] <= row["candidate_recall/findernet"]
        assert row["candidate_recall/findernet"] <= row["descriptor_recall@50/findernet"] <= 1.0
        assert row["canonicalizer_fine_roll_deg"] < 1.0  # simulated ground, +-60 deg tilts
        assert row["kind"] == "held-out simulated"
    markdown = (out / "suite.md").read_text()
    assert markdown.count("\n") == 2 + len(SMALL_SETS)
    assert all(s.name in markdown for s in SMALL_SETS)
    assert json.loads((out / "report.json").read_text())["rows"] == report["rows"]
    for s in SMALL_SETS:
        for task in suite.TASKS:
            assert (out / s.name / task / "report.json").is_file()


def test_a_rerun_keeps_finished_tasks(small_suite, monkeypatch):
    out, report = small_suite

    def must_not_run(*args, **kwargs):
        raise AssertionError("a finished task was run again")

    monkeypatch.setattr(suite, "_run_task", must_not_run)
    again = suite.run(
        out=out,
        sets=suite.held_out_sets(small=True),
        data_root=out / "no-data",
        progress=False,
        pairs=20,
        log=lambda _: None,
    ).report
    assert again["rows"] == report["rows"]


def test_a_failing_task_is_reported_and_the_rest_still_runs(tmp_path, monkeypatch):
    from findernet.errors import SequenceError

    calls = []

    def flaky(task, *args, **kwargs):
        calls.append(task)
        raise SequenceError("no loop pairs")

    monkeypatch.setattr(suite, "_run_task", flaky)
    only = suite.SuiteSet(SMALL_SETS[0].name, "held-out simulated", ("dyt", "closure"), "tiny")
    report = suite.run(
        out=tmp_path / "out", sets=(only,), sim_root=tmp_path / "seq", progress=False, log=lambda _: None
    ).report
    assert calls == ["dyt", "closure"]
    assert set(report["failures"]) == {f"{only.name}/dyt", f"{only.name}/closure"}
    assert not (tmp_path / "out" / only.name / "dyt" / "report.json").exists()  # retried next time


def test_absent_real_sets_are_skipped_cleanly(tmp_path):
    report = suite.run(
        out=tmp_path / "out", sets=suite.REAL_SETS, data_root=tmp_path / "nowhere", progress=False, log=lambda _: None
    ).report
    assert report["rows"] == [] and report["skipped_sets"] == [s.name for s in suite.REAL_SETS]


def test_cli_rejects_unknown_sets_and_a_file_as_out(tmp_path, capsys):
    assert main(["eval", "suite", "--out", str(tmp_path / "o"), "--sets", "nope"]) == 2
    assert "unknown" in capsys.readouterr().err
    target = tmp_path / "file"
    target.write_text("x")
    assert main(["eval", "suite", "--out", str(target), "--sets", "kitti00_head"]) == 2
    assert "not a folder" in capsys.readouterr().err


@pytest.mark.skipif(not (NCLT / "velodyne").is_dir(), reason="real NCLT keyframes (../shared/data) not available")
def test_nclt_front_end_row(tmp_path):
    """The real set's front-end tasks through the suite (its detection runs in the full suite)."""
    front = suite.SuiteSet("nclt_keyframes", "real", ("canonicalizer", "dyt"), "NCLT", past_only=True)
    report = suite.run(
        out=tmp_path, sets=(front,), data_root=NCLT.parent, progress=False, pairs=30, log=lambda _: None
    ).report
    row = report["rows"][0]
    assert row["kind"] == "real" and report["failures"] == {}
    assert 0.0 <= row["canonicalizer_fine_roll_deg"] < 90.0 and 0.0 <= row["dyt_mean_deg"] <= 180.0
