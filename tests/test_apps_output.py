"""The runner layer's shared outputs: reports stamped with the version, figures always closed, results rewritable."""

import json

import pytest

from findernet.apps.output import figure, write_config, write_report
from findernet.io import sample_sequence_path
from findernet.runtime import __version__


def test_report_is_stamped_and_config_round_trips(tmp_path):
    import yaml

    path = write_report(tmp_path / "new", {"a": 1, "nested": {"b": [1, 2]}})
    assert json.loads(path.read_text()) == {"a": 1, "nested": {"b": [1, 2]}, "findernet_version": __version__}
    config = write_config(tmp_path / "new", {"command": "detect", "options": {"top_k": 10, "out": "x"}})
    assert yaml.safe_load(config.read_text()) == {"command": "detect", "options": {"top_k": 10, "out": "x"}}


def test_figure_is_saved_on_success_and_closed_on_failure(tmp_path):
    import matplotlib.pyplot as plt

    with figure(tmp_path / "ok.png", 1, 2, figsize=(4, 2)) as (fig, axes):
        axes[0].plot([0, 1], [1, 0])
    assert (tmp_path / "ok.png").stat().st_size > 0
    with pytest.raises(ValueError), figure(tmp_path / "broken.png") as (fig, ax):
        raise ValueError("drawing failed")
    assert not (tmp_path / "broken.png").exists()
    assert plt.get_fignums() == []


def test_a_runner_returns_its_report_lines_and_files(tmp_path):
    from findernet.apps import close
    from findernet.models import ModelConfig

    scan_a, scan_b = sorted((sample_sequence_path() / "velodyne").glob("*.bin"))
    result = close.run(scan_a=scan_a, scan_b=scan_b, out=tmp_path / "out", grid=ModelConfig.cpu().dem)
    assert all(path.is_file() for path in result.files)
    assert result.summary().splitlines()[-1] == f"wrote {result.files[0]} and {result.files[1]}"
    assert json.loads((tmp_path / "out" / "report.json").read_text()) == {
        **result.report,
        "findernet_version": __version__,
    }
    copy = result.write(tmp_path / "copy")
    assert json.loads(copy.read_text()) == json.loads((tmp_path / "out" / "report.json").read_text())
