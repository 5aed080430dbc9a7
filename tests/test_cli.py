import json

from findernet.cli import main


def test_demo_writes_a_report(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--frontend-only"]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["findernet_version"]
    assert "frontend" in report and report["frontend"][0]["points"] == 124668
    assert "wrote" in capsys.readouterr().out


def test_dem_command(tmp_path, capsys):
    from findernet.io import sample_sequence_path

    scan = sample_sequence_path() / "velodyne" / "000000.bin"
    assert main(["dem", str(scan), "--out", str(tmp_path / "d.png"), "--size", "200", "--resolution", "0.25"]) == 0
    assert (tmp_path / "d.png").is_file() and (tmp_path / "d.npy").is_file()


def test_errors_are_reported_not_raised(tmp_path, capsys):
    bad = tmp_path / "broken.bin"
    bad.write_bytes(b"\x00" * 17)
    assert main(["dem", str(bad)]) == 2
    assert "broken.bin" in capsys.readouterr().err


def test_no_command_prints_help(capsys):
    assert main([]) == 1
    assert "findernet" in capsys.readouterr().out
