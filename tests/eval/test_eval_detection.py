"""``findernet eval detection`` end to end on a tiny synthetic circuit (and on real KITTI frames)."""

import json

import numpy as np
import pytest

from findernet.cli import main
from findernet.errors import ConfigError
from findernet.eval import methods as methods_lib
from findernet.eval.methods import MethodOptions, build_methods
from findernet.io import Sequence

REPORT_KEYS = {"ap_p1", "max_f1_p1", "recall_at_1", "ap_p2", "max_f1_logg3d"}


def test_eval_detection_end_to_end_with_scan_context(circuit_sequence, tmp_path):
    out = tmp_path / "report"
    code = main(
        [
            "eval",
            "detection",
            "--sequence",
            str(circuit_sequence),
            "--methods",
            "scancontext,scancontext-levelled",
            "--exclusion",
            "10",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert {"sequence", "config", "findernet_version", "n_queries", "n_revisits", "methods"} <= set(report)
    assert report["n_queries"] == 32 and report["n_revisits"] == 32  # frame k revisits frame k +- 16
    for name in ("scancontext", "scancontext-levelled"):
        metrics = report["methods"][name]
        assert REPORT_KEYS <= set(metrics)
        assert metrics["ap_p2"] > 0.9, metrics
        assert metrics["ap_p1"] > 0.7 and metrics["recall_at_1"] > 0.7, metrics
    assert (out / "pr_curves.png").stat().st_size > 1000


def test_stride_and_max_frames(circuit_sequence, tmp_path):
    from findernet.eval.detection import evaluate_detection
    from findernet.eval.metrics import Exclusion

    # every 2nd frame of 32: 16 frames; frame 2k revisits 2k + 16 -> indices 8 apart
    report = evaluate_detection(circuit_sequence, "m2dp", Exclusion(frames=10), stride=2, progress=False).report
    assert report["n_frames"] == 16 and report["n_revisits"] == 16
    report = evaluate_detection(circuit_sequence, "m2dp", Exclusion(frames=10), max_frames=16, progress=False).report
    assert report["n_revisits"] == 0 and report["methods"]["m2dp"]["ap_p1"] is None


def test_findernet_method_runs_with_given_weights(circuit_sequence, tmp_path):
    torch = pytest.importorskip("torch")
    from findernet.models import FinderNet, ModelConfig, save_weights

    torch.manual_seed(0)
    weights = save_weights(FinderNet(ModelConfig.cpu()), tmp_path / "random.safetensors")
    out = tmp_path / "fn"
    code = main(
        [
            "eval",
            "detection",
            "--sequence",
            str(circuit_sequence),
            "--methods",
            "findernet",
            "--exclusion",
            "10",
            "--stride",
            "4",
            "--candidates",
            "2",
            "--weights",
            str(weights),
            "--p2-max-model-pairs",
            "10",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    metrics = report["methods"]["findernet"]
    assert 0.0 <= metrics["ap_p1"] <= 1.0  # random weights: any value, but computed
    assert metrics["ap_p2"] is None  # 8 x 8 pairs exceed the budget of 10
    assert report["method_details"]["findernet"]["p2"].startswith("skipped")


def test_shipped_findernet_weights(circuit_sequence, tmp_path):
    from findernet.errors import CheckpointError

    try:
        build_methods("findernet", MethodOptions())
    except CheckpointError as exc:
        pytest.skip(f"no shipped FinderNet weights yet: {exc}")
    code = main(
        [
            "eval",
            "detection",
            "--sequence",
            str(circuit_sequence),
            "--methods",
            "findernet,findernet-network",
            "--exclusion",
            "10",
            "--stride",
            "2",
            "--candidates",
            "3",
            "--p2-max-model-pairs",
            "0",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["methods"]["findernet"]["ap_p1"] > 0.5 and report["methods"]["findernet-network"]["ap_p1"] > 0.5
    assert "DEM registration of the best 3" in report["method_details"]["findernet"]["rerank"]
    assert "fitness" not in report["method_details"]["findernet-network"]["rerank"]


def test_real_kitti_frames_without_revisits_give_null_metrics(kitti_head, tmp_path):
    code = main(
        [
            "eval",
            "detection",
            "--sequence",
            str(kitti_head),
            "--methods",
            "scancontext",
            "--exclusion",
            "8",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    report = json.loads((tmp_path / "report.json").read_text())
    # 12 frames at 0.86 m per frame: frames more than 8 apart are >= 7.7 m apart, so no revisit
    assert report["n_queries"] == 12 and report["n_revisits"] == 0
    assert report["methods"]["scancontext"]["ap_p1"] is None


def test_bad_input_is_a_clear_error(circuit_sequence, tmp_path, capsys):
    with pytest.raises(ConfigError, match="unknown detection method"):
        build_methods("scancontext,nope")
    with pytest.raises(ConfigError, match="candidates"):
        MethodOptions(candidates=0)
    code = main(
        [
            "eval",
            "detection",
            "--sequence",
            str(circuit_sequence),
            "--methods",
            "scancontext",
            "--exclusion-seconds",
            "30",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0  # times.txt exists: the time window is accepted; the 3.2 s drive leaves no pair
    assert json.loads((tmp_path / "report.json").read_text())["n_revisits"] == 0
    code = main(["eval", "detection", "--sequence", str(tmp_path / "missing"), "--out", str(tmp_path)])
    assert code == 2 and "not a folder" in capsys.readouterr().err


def test_a_failing_scan_never_matches(circuit_sequence):
    from findernet.eval.detection import describe_frames, score_method
    from findernet.eval.metrics import Exclusion
    from findernet.io import Sequence

    class FailsOnOdd:
        name = "fails-on-odd"
        max_p2_pairs = 10**6

        def __init__(self):
            self.inner = build_methods("scancontext")[0]
            self.calls = 0

        def describe(self, points):
            self.calls += 1
            if self.calls % 2 == 0:
                raise ConfigError("synthetic failure")
            return self.inner.describe(points)

        def __getattr__(self, item):
            return getattr(self.inner, item)

    sequence = Sequence.open(circuit_sequence)
    indices = np.arange(len(sequence))
    described = describe_frames(sequence, indices, [FailsOnOdd()], progress=False)[0]
    assert described.valid.sum() == 16 and len(described.failures) == 16
    allowed = Exclusion(frames=10).allowed(sequence.frame_ids)
    result = score_method(described, sequence.positions, allowed, progress=False)
    # odd frames failed; their revisit partners (k + 16, also odd when k is) are gone too
    assert result.metrics["recall_at_1"] <= 0.5
    assert result.details["n_failed"] == 16


class Counter(methods_lib.ScanContextMethod):
    """Scan Context that keeps the size of every cloud and the up direction it is given."""

    seen: list = []

    def describe(self, points, gravity=None):
        Counter.seen.append((len(points), None if gravity is None else tuple(gravity)))
        return super().describe(points)


def test_eval_detection_describes_drifted_submaps_and_passes_the_imu_gravity(circuit_sequence, tmp_path, monkeypatch):
    monkeypatch.setitem(methods_lib.METHODS, "counter", Counter)
    root = tmp_path / "seq"
    root.mkdir()
    for name in ("velodyne", "poses.txt", "times.txt"):
        (root / name).symlink_to(circuit_sequence / name)
    np.savetxt(root / "gravity.txt", np.tile([0.0, 0.0, 2.0], (32, 1)))
    sizes = [len(s) for s in Sequence.open(root)]
    argv = ["eval", "detection", "--sequence", str(root), "--methods", "counter", "--exclusion", "10"]
    Counter.seen = []
    assert main([*argv, "--out", str(tmp_path / "single")]) == 0
    assert [n for n, _ in Counter.seen] == sizes and {g for _, g in Counter.seen} == {(0.0, 0.0, 1.0)}
    Counter.seen = []
    drift = ["--submap-scans", "3", "--submap-step", "2", "--submap-drift", "2%", "--no-gravity"]
    assert main([*argv, *drift, "--out", str(tmp_path / "submap")]) == 0
    expected = [sum(sizes[j] for j in (k, k - 2, k - 4) if j >= 0) for k in range(32)]
    assert [n for n, _ in Counter.seen] == expected and {g for _, g in Counter.seen} == {None}
    report = json.loads((tmp_path / "submap" / "report.json").read_text())
    submap = {"scans": 3, "step": 2, "centred": False, "drift": 0.02, "yaw_drift_deg_per_m": None, "scale_drift": 0.0}
    assert report["submap"] == {**submap, "drift_seed": 0}
    assert report["levelling"] == "ground plane"
    assert json.loads((tmp_path / "single" / "report.json").read_text())["levelling"].endswith("(gravity.txt)")
    Counter.seen = []  # centred: the scans 2 before and 2 after each one's, within the sequence
    assert main([*argv, *drift, "--submap-centred", "--out", str(tmp_path / "centred")]) == 0
    assert [n for n, _ in Counter.seen] == [sum(sizes[j] for j in (k - 2, k, k + 2) if 0 <= j < 32) for k in range(32)]
    assert json.loads((tmp_path / "centred" / "report.json").read_text())["submap"]["centred"] is True


def test_pair_distances_batch_each_query_alone_and_equal_the_paired_distances(tmp_path):
    """Pairs of several queries (runs longer and shorter than a batch) go through the network one query at a time,
    with the same distances as every pair on its own."""
    torch = pytest.importorskip("torch")
    from findernet.detect import DetectionConfig
    from findernet.models import FinderNet, ModelConfig, save_weights
    from findernet.models.finder import PEAK_WEIGHT

    torch.manual_seed(0)
    weights = save_weights(FinderNet(ModelConfig.cpu()), tmp_path / "random.safetensors")
    method = build_methods("findernet-network", MethodOptions(weights=weights))[0]
    method.batch_pairs = 4
    latents = torch.rand(7, 4, 50, 50)
    a = np.array([0] * 6 + [3] * 2 + [5])
    b = np.array([1, 2, 4, 5, 6, 3, 0, 1, 2])
    calls = []
    rank = method.model.rank_pairs
    method.model.rank_pairs = lambda x, y, by: calls.append((len(x), len(y), by)) or rank(x, y, by)
    batched = method.pair_distances((latents, None), a, b)
    assert calls == [(1, n, DetectionConfig().rerank) for n in (4, 2, 2, 1)]  # the detector's re-ranking
    with torch.no_grad():
        single = [float(rank(latents[[i]], latents[[j]], "combined")[1]) for i, j in zip(a, b, strict=True)]
        _, rotated, _, peak = method.model.yaw_transformer.search(latents[[0]], latents[[1]])
        learned = method.model.distance_aligned(rotated, latents[[1]])
    assert np.allclose(batched, single, atol=1e-5)
    assert single[0] == pytest.approx(float(learned - PEAK_WEIGHT * peak), abs=1e-5)  # learned less half the peak
    assert method.pair_distances((latents, None), a[:0], b[:0]).shape == (0,)
