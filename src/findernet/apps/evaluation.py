"""Runners of ``findernet eval detection``, ``eval closure`` and ``experiment six-dof``: each evaluates through
``findernet.eval``, writes report.json and its figure (and the closure's per-pair files) and returns the lines
the command prints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from findernet.apps.output import RunResult, figure, write_report
from findernet.config import SubmapConfig
from findernet.eval.closure import STAGES, SUCCESS_DEG, SUCCESS_M, evaluate_closure
from findernet.eval.detection import MethodResult, evaluate_detection
from findernet.eval.methods import MethodOptions
from findernet.eval.metrics import Exclusion
from findernet.eval.six_dof import evaluate_six_dof

DEFAULT_METHODS = "findernet,scancontext,scancontext-levelled,m2dp"
TABLE_METRICS = ("ap_p1", "max_f1_p1", "recall_at_1", "ap_p2", "max_f1_logg3d")


def run_detection(
    *,
    sequence,
    out,
    methods: str = DEFAULT_METHODS,
    exclusion: Exclusion = Exclusion(),
    stride: int = 1,
    max_frames: int | None = None,
    options: MethodOptions = MethodOptions(),
    progress: bool = True,
    use_gravity: bool = True,
    submap: SubmapConfig = SubmapConfig(),
) -> RunResult:
    """Every method on ``sequence``: OUT/report.json and the P1 / P2 curves in OUT/pr_curves.png."""
    evaluation = evaluate_detection(
        sequence, methods, exclusion, stride, max_frames, options, progress, use_gravity, submap
    )
    report, out = evaluation.report, Path(out)
    files = [
        write_report(out, report),
        plot_pr_curves(
            evaluation.results,
            out / "pr_curves.png",
            f"{Path(sequence).name}: {report['n_frames']} scans, {report['n_revisits']} revisit queries",
        ),
    ]
    lines = [*detection_table(report), f"wrote {out}/report.json and {out}/pr_curves.png"]
    return RunResult(report, lines, files)


def run_six_dof(*, out, **options) -> RunResult:
    """Every method at every roll / pitch level (``options``: those of ``eval.six_dof.evaluate_six_dof``):
    OUT/report.json and Fig 11 in OUT/six_dof.png."""
    report = evaluate_six_dof(**options)
    out = Path(out)
    files = [write_report(out, report), plot_levels(report, out / "six_dof.png")]
    lines = [
        f"levels {report['levels']}",
        *detection_table(report, metrics=("ap_p1",)),
        f"wrote {out}/report.json and {out}/six_dof.png",
    ]
    return RunResult(report, lines, files)


def run_closure(*, out, **options) -> RunResult:
    """Closure on the loop pairs of a sequence (``options``: those of ``eval.closure.evaluate_closure``):
    OUT/report.json, pairs.json, negatives.json (when any negative pair closed) and the error histograms in
    closure_errors.png."""
    evaluation = evaluate_closure(**options)
    max_distance = evaluation.report["config"]["max_distance_m"]
    report, out = evaluation.report, Path(out)
    files = [write_report(out, report), _write_rows(out / "pairs.json", evaluation.pairs)]
    if evaluation.negatives:
        files.append(_write_rows(out / "negatives.json", evaluation.negatives))
    files.append(
        plot_histograms(
            evaluation.errors,
            out / "closure_errors.png",
            f"{Path(report['sequence']).name}: closure errors over {report['n_pairs']} loop pairs < {max_distance:g} m",
        )
    )
    return RunResult(
        report,
        [*closure_lines(report, options["sequence"], max_distance), f"wrote {out}/report.json and closure_errors.png"],
        files,
    )


def _write_rows(path: Path, rows: list[dict]) -> Path:
    path.write_text(json.dumps(rows, indent=1))
    return path


def detection_table(report: dict, metrics=TABLE_METRICS) -> list[str]:
    """The query counts, then one line per method with its ``metrics`` (lists: one value per level)."""

    def cell(value):
        if isinstance(value, list):
            return " ".join(cell(v) for v in value)
        return "  n/a" if value is None else f"{value:.3f}"

    lines = [
        f"{report['n_queries']} queries, {report['n_revisits']} with a revisit < 4 m "
        f"({report['protocol']['exclusion']})"
    ]
    for name, values in report["methods"].items():
        lines.append(f"  {name:22s} " + "  ".join(f"{m} {cell(values[m])}" for m in metrics))
    return lines


def closure_lines(report: dict, sequence, max_distance: float) -> list[str]:
    """Success rates and mean errors of both stages, then the verification's false accepts when measured."""
    lines = [
        f"{sequence}: {report['n_pairs']} of {report['n_pairs_total']} loop pairs "
        f"(< {max_distance:g} m, {report['config']['exclusion']})"
    ]
    for stage, label in (("dem", "DEM only  "), ("icp", "DEM + GICP")):
        s = report[stage]
        lines.append(
            f"{label}: success {s['success_rate']:.1%}, mean error {s['rte_m']:.3f} m / "
            f"{s['rre_deg']:.3f} deg (successful), {s['rte_all_m']:.3f} m / {s['rre_all_deg']:.3f} deg "
            f"(all), {report['ms_per_pair'][stage]['median']:.1f} ms per pair"
        )
    v = report["verification"]
    if v and v["n_negatives"]:
        lines.append(
            f"verification on {v['n_negatives']} pairs > {v['min_distance_m']:g} m apart: accepted with a "
            f"wrong pose DEM only {v['dem_false_accept_rate']:.1%}, DEM + GICP "
            f"{v['icp_false_accept_rate']:.1%} (accepted at all {v['dem_accept_rate']:.1%} / "
            f"{v['icp_accept_rate']:.1%}); loop pairs accepted {report['dem']['accept_rate']:.1%} / "
            f"{report['icp']['accept_rate']:.1%}"
        )
    return lines


def plot_pr_curves(results: list[MethodResult], path: Path, title: str) -> Path:
    """P1 and P2 precision-recall curves, one line per method."""
    with figure(path, 1, 2, dpi=120, figsize=(10, 4.2)) as (fig, axes):
        for ax, protocol in zip(axes, ("p1", "p2"), strict=True):
            for result in results:
                curve = getattr(result, protocol)
                if curve is None or len(curve.recall) == 0 or not np.all(np.isfinite(curve.recall)):
                    continue
                ap = curve.average_precision
                ax.step(curve.recall, curve.precision, where="pre", label=f"{result.name} (AP {ap:.3f})")
            ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1.02), ylim=(0, 1.02), title=protocol.upper())
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="lower left", fontsize=8)
        fig.suptitle(title)
        fig.tight_layout()
    return path


def plot_levels(report: dict, path: Path) -> Path:
    """Fig 11: P1 average precision against the rotation level, one line per method."""
    with figure(path, 1, 1, dpi=120, figsize=(6, 4)) as (fig, ax):
        for name, metrics in report["methods"].items():
            ap = [np.nan if v is None else v for v in metrics["ap_p1"]]
            ax.plot(report["levels"], ap, marker="o", label=name)
        ax.set(
            xlabel="roll / pitch level L (deg): uniform in (-L, L), random yaw",
            ylabel="average precision (P1)",
            ylim=(0, 1.02),
            title="6-DOF experiment (seed 7.6, Fig 11)",
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
    return path


def plot_histograms(errors: dict[str, np.ndarray], path: Path, title: str) -> Path:
    """Translation and rotation error histograms (log bins) of each stage, success thresholds marked."""
    with figure(path, 1, 2, dpi=110, figsize=(11, 4)) as (fig, axes):
        for column, (ax, unit, threshold) in enumerate(zip(axes, ("m", "deg"), (SUCCESS_M, SUCCESS_DEG), strict=True)):
            values = [errors[stage][:, column] for stage in STAGES]
            finite = np.concatenate([v[np.isfinite(v)] for v in values])
            low = max(1e-4, float(finite.min()) if len(finite) else 1e-3)
            high = max(threshold * 10, float(finite.max()) if len(finite) else 1.0)
            bins = np.logspace(np.log10(low), np.log10(high), 40)
            for stage, v in zip(STAGES, values, strict=True):
                ax.hist(
                    np.clip(v[np.isfinite(v)], low, high),
                    bins=bins,
                    alpha=0.6,
                    label=f"{'DEM only' if stage == 'dem' else 'DEM + GICP'} (n={np.isfinite(v).sum()})",
                )
            ax.axvline(threshold, color="k", ls="--", lw=1, label=f"success < {threshold:g} {unit}")
            ax.set_xscale("log")
            ax.set_xlabel(f"{'translation' if unit == 'm' else 'rotation'} error ({unit})")
            ax.set_ylabel("pairs")
            ax.legend(fontsize=8)
        fig.suptitle(title)
        fig.tight_layout()
    return path
