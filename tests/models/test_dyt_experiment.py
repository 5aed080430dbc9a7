"""``findernet experiment dyt`` on real KITTI frames: report keys, figure, and small yaw errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

KITTI = Path(__file__).resolve().parents[3] / "shared" / "data" / "kitti00_head"


@pytest.mark.skipif(not KITTI.is_dir(), reason="kitti00_head not available")
def test_dyt_experiment_on_kitti(tmp_path):
    from findernet.apps.experiments import run_dyt
    from findernet.runtime import __version__

    report = run_dyt(KITTI, out=tmp_path, pairs=2, synthetic=2, progress=False).report
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved == {**report, "findernet_version": __version__}
    for key in ("sequence", "config", "findernet_version", "n", "yaw_error_deg", "yaw_error_deg_p95"):
        assert key in saved
    assert report["n"] == 2 and report["n_synthetic"] == 2
    assert report["pairs"].startswith("nearby")  # kitti00_head holds no revisit
    assert report["variants"]["spectral"]["revisit"]["mean_deg"] < 2.0
    assert report["variants"]["spectral"]["synthetic"]["max_deg"] < 2.0  # 0 and 45 deg turns
    assert (tmp_path / "fig9_dyt.png").stat().st_size > 10_000
