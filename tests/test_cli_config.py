"""--config FILE fills a command's options, flags win over it, and a run's config.yaml repeats the run."""

import json

import pytest
import yaml

from findernet.cli import main
from findernet.io import sample_sequence_path

SCANS = sorted(str(p) for p in (sample_sequence_path() / "velodyne").glob("*.bin"))


def _last_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


def test_a_run_writes_its_options_and_the_file_repeats_it(tmp_path):
    out = tmp_path / "first"
    assert main(["close", *SCANS, "--out", str(out), "--no-icp"]) == 0
    written = yaml.safe_load((out / "config.yaml").read_text())
    assert written["command"] == "close"
    assert written["options"]["icp"] is False and written["options"]["scan_a"] == SCANS[0]
    again = tmp_path / "again"
    assert main(["close", "--config", str(out / "config.yaml"), "--out", str(again)]) == 0
    first, second = (json.loads((d / "report.json").read_text()) for d in (out, again))
    assert first == second and first["stage"] == "dem"  # --no-icp came from the file
    assert yaml.safe_load((again / "config.yaml").read_text())["options"]["out"] == str(again)


@pytest.mark.parametrize("suffix,text", [(".yaml", "icp: false\nmodel: none\n"), (".toml", "icp = false\n")])
def test_yaml_and_toml_files_and_flags_win(tmp_path, suffix, text):
    config = tmp_path / f"run{suffix}"
    config.write_text(text)
    out = tmp_path / "out"
    assert main(["close", *SCANS, "--config", str(config), "--out", str(out), "--icp"]) == 0
    assert json.loads((out / "report.json").read_text())["stage"] == "icp"  # the flag beat the file


@pytest.mark.parametrize(
    "text,expected",
    [
        ("no_such_option: 1\n", "has no option 'no_such_option'"),
        ("icp: maybe\n", "expected true or false"),
        ("grid: huge\n", "is not one of cpu, paper"),
        ("command: detect\noptions: {}\n", "written by 'findernet detect'"),
        ("[1, 2]\n", "expected a mapping"),
        ("icp: [\n", "not valid YAML"),
    ],
)
def test_bad_files_are_one_line_errors(tmp_path, capsys, text, expected):
    config = tmp_path / "bad.yaml"
    config.write_text(text)
    assert main(["close", *SCANS, "--config", str(config), "--out", str(tmp_path / "out")]) == 2
    assert expected in _last_error(capsys)
    assert not (tmp_path / "out").exists()


def test_a_model_name_given_to_config_points_to_model(tmp_path, capsys):
    assert main(["close", *SCANS, "--config", "cpu", "--out", str(tmp_path / "out")]) == 2
    assert "--model cpu" in _last_error(capsys)


def test_numbers_from_a_file_are_checked_as_flags_are(tmp_path, capsys):
    config = tmp_path / "run.yaml"
    config.write_text("exclusion: -5\n")
    assert main(["detect", "--sequence", "S", "--out", str(tmp_path / "o"), "--config", str(config)]) == 2
    assert "must be >= 0" in _last_error(capsys)


def test_required_options_may_come_from_the_file(tmp_path, capsys):
    config = tmp_path / "run.yaml"
    config.write_text(f"sequence: {tmp_path / 'missing'}\nout: {tmp_path / 'o'}\n")
    assert main(["detect", "--config", str(config)]) == 2
    assert "missing" in _last_error(capsys)  # got past argparse's required check to the missing folder


def test_threads_before_or_after_the_command(tmp_path):
    for argv, expected in ((["--threads", "2", "close"], 2), (["--threads", "2", "close", "--threads", "1"], 1)):
        out = tmp_path / f"t{expected}"
        assert main([*argv, *SCANS, "--out", str(out), "--no-icp"]) == 0
        assert yaml.safe_load((out / "config.yaml").read_text())["options"]["threads"] == expected
