"""The ``findernet slam`` runner: odometry, loops and pose graph built from the options, driven over a source with a
progress bar, and every output written: trajectories (KITTI, TUM), pose_graph.g2o, loops.csv, report.json and
trajectory.png. Accuracy against the ground truth (ATE, loop correctness) belongs to the report, so it is here.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from findernet.apps.output import RunResult, figure, write_report
from findernet.errors import ConfigError, FinderNetError, InvalidScanError, ScanReadError, SlamError
from findernet.eval.detection import json_safe
from findernet.eval.trajectory import (
    align_trajectory,
    ate_rmse,
    write_g2o,
    write_kitti_trajectory,
    write_tum_trajectory,
)
from findernet.geometry import matrix_rpy, pose_error, relative_pose
from findernet.odometry import OdometryHealthConfig
from findernet.slam import LoopRecord, SlamConfig, SlamPipeline, SlamSource, make_loops, make_odometry

REJECTIONS = ("rejected_closure", "rejected_gate", "rejected_residual", "rejected_solver")
SOURCES = ("radius", "descriptor", "fallback")


@dataclass
class SlamResult:
    """Everything a SLAM run produced, per scan (trajectories) and per keyframe (graph)."""

    odometry: np.ndarray  # K x 4 x 4, per scan
    optimized: np.ndarray  # K x 4 x 4, per scan
    times: np.ndarray
    keyframe_frames: np.ndarray
    loops: list[LoopRecord]
    backend_ms: np.ndarray
    loop_ms: np.ndarray
    pipeline: SlamPipeline
    ground_truth: np.ndarray | None = None
    loop_correct: list[bool] = field(default_factory=list)  # per loop, vs ground truth (empty without)
    stopped: str | None = None  # why the run stopped before the last scan (a findernet error), None if it did not
    skipped: list[dict] = field(default_factory=list)  # scans posed by odometry alone: {frame, error, reason}

    def ate(self) -> tuple[float, float]:
        """(ATE odometry, ATE optimized) in metres after SE(3) alignment; NaN without ground truth."""
        if self.ground_truth is None or len(self.odometry) < 3:
            return float("nan"), float("nan")
        return ate_rmse(self.odometry, self.ground_truth), ate_rmse(self.optimized, self.ground_truth)


@dataclass
class SlamRun(RunResult):
    """``run``'s outcome: besides the report and printed lines, the run itself and the warnings for stderr."""

    slam: SlamResult | None = None
    warnings: list[str] = field(default_factory=list)


def loop_is_correct(
    record: LoopRecord, keyframe_frames: np.ndarray, ground_truth: np.ndarray, max_m: float = 2.0, max_deg: float = 5.0
) -> bool:
    """A loop measurement agrees with the ground truth (closure success: < 2 m and < 5 deg)."""
    truth = relative_pose(ground_truth[keyframe_frames[record.a]], ground_truth[keyframe_frames[record.b]])
    metres, degrees = pose_error(record.transform, truth)
    return bool(metres < max_m and degrees < max_deg)


def run_slam(
    scans: Iterable[tuple[float, np.ndarray | FinderNetError]],
    pipeline: SlamPipeline,
    ground_truth: np.ndarray | None = None,
    total: int | None = None,
    progress: bool = True,
    partial: bool = False,
    skip_invalid: bool = False,
) -> SlamResult:
    """Feed ``(timestamp, points)`` scans through the pipeline with a live progress bar.

    With ground truth (one pose per scan) the bar shows the current ATE and every loop is checked.
    A scan given as the ScanReadError of reading it, or with too few points, stops the run, or with
    ``skip_invalid`` is posed by the odometry's prediction alone (so trajectories keep one pose per scan)
    and listed in ``skipped``. A findernet error is raised, or with ``partial`` the result of the scans
    before it is returned with ``stopped`` set (so the caller can write it).
    """
    from tqdm import tqdm

    times, skipped = [], []
    stopped = None
    bar = tqdm(scans, total=total, desc="slam", unit="scan", disable=not progress)
    for timestamp, points in bar:
        keyframes_before = len(pipeline.keyframes)
        try:
            try:
                if isinstance(points, FinderNetError):
                    raise points
                pipeline.step(points, timestamp)
            except (ScanReadError, InvalidScanError) as exc:
                if not skip_invalid:
                    raise
                skipped.append({"frame": len(times), "error": type(exc).__name__, "reason": str(exc)})
                pipeline.step(None, timestamp)
        except FinderNetError as exc:
            if not partial or not pipeline.keyframes:
                raise
            stopped = f"{type(exc).__name__}: {exc}"
            break
        times.append(timestamp)
        if progress and len(pipeline.keyframes) != keyframes_before:
            postfix = {"keyframes": len(pipeline.keyframes), "loops": len(pipeline.accepted_loops())}
            if ground_truth is not None and len(times) >= 3:
                postfix["ATE"] = f"{ate_rmse(pipeline.trajectory(), ground_truth[: len(times)]):.2f}m"
            bar.set_postfix(postfix)
    bar.close()
    if ground_truth is not None and stopped is None and len(ground_truth) != len(times):
        raise ConfigError(f"run_slam: {len(ground_truth)} ground-truth poses for {len(times)} scans")
    if ground_truth is not None:
        ground_truth = ground_truth[: len(times)]
    keyframe_frames = np.array([k.frame for k in pipeline.keyframes], dtype=np.int64)
    result = SlamResult(
        np.stack(pipeline.odometry_poses),
        pipeline.trajectory(),
        np.asarray(times, np.float64),
        keyframe_frames,
        list(pipeline.loops),
        np.asarray(pipeline.backend_ms),
        np.asarray(pipeline.loop_ms),
        pipeline,
        ground_truth,
        stopped=stopped,
        skipped=skipped,
    )
    if ground_truth is not None:
        result.loop_correct = [loop_is_correct(r, keyframe_frames, ground_truth) for r in result.loops]
    return result


def slam_report(result: SlamResult, sequence: str, config: dict) -> dict:
    """The report.json content of ``slam`` (``write_report`` stamps the version)."""
    ate_odometry, ate_optimized = result.ate()
    accepted = [i for i, r in enumerate(result.loops) if r.status == "accepted"]
    has_truth = result.ground_truth is not None
    correct = sum(result.loop_correct[i] for i in accepted) if has_truth else None
    backend = result.backend_ms
    reduction = 1.0 - ate_optimized / ate_odometry if has_truth and ate_odometry > 0 else float("nan")
    return json_safe(
        {
            "sequence": sequence,
            "config": config,
            "frames": int(len(result.odometry)),
            "keyframes": int(len(result.keyframe_frames)),
            "ate_odometry_m": ate_odometry,
            "ate_optimized_m": ate_optimized,
            "ate_reduction": reduction,
            "loops_accepted": len(accepted),
            "loops_correct": correct,
            "loops_false": None if correct is None else len(accepted) - correct,
            "loops_rejected": {status: sum(r.status == status for r in result.loops) for status in REJECTIONS},
            "loop_search": {
                "radius_m_per_accepted_loop": [round(result.loops[i].search_radius, 2) for i in accepted],
                "max_radius_m": max((r.search_radius for r in result.loops), default=None),
                "accepted_by_source": {
                    source: sum(result.loops[i].source == source for i in accepted) for source in SOURCES
                },
                "accepted_without_kernel": sum(not result.loops[i].robust for i in accepted),
            },
            "odometry_health": result.pipeline.health.report(),
            "stopped": result.stopped,
            "skipped": {"count": len(result.skipped), "scans": result.skipped},
            "backend_ms": {
                "mean": float(backend.mean()),
                "p95": float(np.percentile(backend, 95)),
                "max": float(backend.max()),
                "per_keyframe": [round(float(v), 3) for v in backend],
            },
            "loop_ms": {"mean": float(result.loop_ms.mean()), "max": float(result.loop_ms.max())},
            "ate_convention": "RMSE of positions after SE(3) Umeyama alignment (no scale), every scan",
            "loop_correct_convention": "T_ab within 2 m and 5 deg of the ground-truth relative pose",
        }
    )


def write_slam_outputs(result: SlamResult, out_dir, sequence: str, config: dict) -> dict:
    """Write trajectories (KITTI, TUM), pose_graph.g2o, loops.csv, report.json and trajectory.png; returns the
    report."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, poses in (("optimized", result.optimized), ("odometry", result.odometry)):
        write_kitti_trajectory(out / f"{name}_kitti.txt", poses)
        write_tum_trajectory(out / f"{name}_tum.txt", poses, result.times)
    write_g2o(out / "pose_graph.g2o", result.pipeline.keyframe_poses(), result.pipeline.graph_edges())
    _write_loops_csv(out / "loops.csv", result)
    report = slam_report(result, sequence, config)
    write_report(out, report)
    plot_top_view(result, out / "trajectory.png", title=sequence)
    return report


OUTPUT_FILES = (
    "optimized_kitti.txt",
    "optimized_tum.txt",
    "odometry_kitti.txt",
    "odometry_tum.txt",
    "pose_graph.g2o",
    "loops.csv",
    "report.json",
    "trajectory.png",
)


def _write_loops_csv(path, result: SlamResult) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(
            [
                "keyframe_a",
                "keyframe_b",
                "frame_a",
                "frame_b",
                "place_distance",
                "fitness",
                "gate_chi2",
                "status",
                "correct",
                "tx",
                "ty",
                "tz",
                "yaw_deg",
                "search_radius",
                "source",
                "robust",
            ]
        )
        for index, record in enumerate(result.loops):
            correct = result.loop_correct[index] if result.loop_correct else ""
            writer.writerow(
                [
                    record.a,
                    record.b,
                    result.keyframe_frames[record.a],
                    result.keyframe_frames[record.b],
                    f"{record.place_distance:.6g}",
                    f"{record.fitness:.4f}",
                    f"{record.gate_chi2:.4g}",
                    record.status,
                    correct,
                    *(f"{v:.4f}" for v in record.transform[:3, 3]),
                    f"{np.degrees(matrix_rpy(record.transform[:3, :3])[2]):.3f}",
                    f"{record.search_radius:.2f}",
                    record.source,
                    record.robust,
                ]
            )


def plot_top_view(result: SlamResult, path, title: str = "") -> None:
    """Top view (x, y) of odometry, optimized and ground-truth trajectories with accepted loop edges.

    Estimates are drawn SE(3)-aligned onto the ground truth when it is known, so drift is visible.
    """
    odometry, optimized = result.odometry, result.optimized
    if result.ground_truth is not None and len(odometry) >= 3:
        odometry = align_trajectory(odometry, result.ground_truth)
        optimized = align_trajectory(optimized, result.ground_truth)
    with figure(path, 1, 1, dpi=110, figsize=(7, 7)) as (fig, axes):
        if result.ground_truth is not None:
            axes.plot(*result.ground_truth[:, :2, 3].T, color="0.55", lw=2.5, label="ground truth")
        axes.plot(*odometry[:, :2, 3].T, color="tab:red", lw=1.2, label="odometry")
        axes.plot(*optimized[:, :2, 3].T, color="tab:blue", lw=1.2, label="optimized")
        for number, segment in enumerate(result.pipeline.health.segments()):
            axes.plot(
                *optimized[segment["first_frame"] - 1 : segment["last_frame"] + 1, :2, 3].T,
                color="tab:orange",
                lw=4,
                alpha=0.7,
                label=("odometry suspect" if number == 0 else None),
            )
        frames = result.keyframe_frames
        accepted = [(i, r) for i, r in enumerate(result.loops) if r.status == "accepted"]
        for number, (index, record) in enumerate(accepted):
            a, b = optimized[frames[record.a], :2, 3], optimized[frames[record.b], :2, 3]
            wrong = bool(result.loop_correct) and not result.loop_correct[index]
            axes.plot(
                [a[0], b[0]],
                [a[1], b[1]],
                color="black" if wrong else "tab:green",
                lw=0.8,
                label=("loop edge" if number == 0 else None),
            )
        axes.set_aspect("equal")
        axes.set_xlabel("x (m)")
        axes.set_ylabel("y (m)")
        ate_odometry, ate_optimized = result.ate()
        subtitle = ""
        if np.isfinite(ate_odometry):
            subtitle = f"ATE odometry {ate_odometry:.2f} m, optimized {ate_optimized:.2f} m"
        axes.set_title(f"{title}\n{subtitle}".strip())
        axes.legend(loc="best")
        fig.tight_layout()


def run(
    *,
    source: SlamSource,
    out,
    model=None,
    model_name: str = "cpu",
    odometry="kiss",
    drift: float = 0.01,
    loops: str = "findernet",
    config: SlamConfig = SlamConfig(),
    seed: int = 0,
    closure_dem: str = "raw",
    dyt_yaw: bool = True,
    kiss_config=None,
    health: OdometryHealthConfig = OdometryHealthConfig(),
    progress: bool = True,
    skip_invalid: bool = True,
    odometry_topic: str | None = None,
    rerun: Path | None = None,
) -> SlamRun:
    """Run the whole pipeline on a source and write every output to ``out`` (and a Rerun recording to ``rerun``).

    ``model``: the loaded FinderNet of ``loops="findernet"`` (``model_name`` its configuration, for the report).
    ``skip_invalid``: a scan that cannot be read is posed by the odometry alone (``run_slam``) instead of stopping
    the run. ``odometry_topic``: the odometry from that topic of the source's bag (``slam.make_odometry``). A run
    the pipeline cannot finish (SlamError) still writes the outputs of the scans before, then raises.
    """
    front_end = make_odometry(odometry, source, drift, seed, kiss_config, odometry_topic)
    pipeline = SlamPipeline(
        front_end, *make_loops(loops, source, model, seed, closure_dem, dyt_yaw), config=config, health=health
    )
    result = run_slam(
        source.scans(), pipeline, source.ground_truth, source.total, progress, partial=True, skip_invalid=skip_invalid
    )
    kiss = odometry == "kiss" and odometry_topic is None
    findernet = loops == "findernet"
    run_config = {
        "slam": config.to_dict(),
        "odometry": "topic" if odometry_topic else str(odometry),
        "odometry_topic": odometry_topic,
        "odometry_file": getattr(front_end, "file", None),
        "drift": drift if odometry == "poses" else None,
        "loops": loops,
        "model": model_name if findernet else None,
        "closure_dem": closure_dem if findernet else None,
        "dyt_yaw": dyt_yaw if findernet else None,
        "seed": seed,
        "kiss": (kiss_config.to_dict() if kiss_config else None) if kiss else None,
        "odometry_health": health.to_dict(),
    }
    report = write_slam_outputs(result, out, source.name, run_config)
    if result.stopped is not None:
        raise SlamError(
            f"{source.name}: SLAM stopped: {result.stopped}; outputs of the first {len(result.odometry)} "
            f"scans written to {out}"
        )
    files = [Path(out) / name for name in OUTPUT_FILES]
    lines = _summary(report, source.name, out, config.loop_radius)
    if rerun is not None:
        from findernet.viewer import log_slam

        files.append(log_slam(result, rerun, source.scans()))
        lines.append(f"wrote {files[-1]}")
    return SlamRun(report, lines, files, slam=result, warnings=_warnings(report))


def _warnings(report: dict) -> list[str]:
    """Skipped scans and suspect odometry segments, one line each for stderr."""
    lines = [
        f"findernet: warning: scan {scan['frame']} skipped: {scan['reason']}" for scan in report["skipped"]["scans"]
    ]
    for segment in report["odometry_health"]["suspect_segments"]:
        lines.append(
            f"findernet: warning: odometry suspect at frames {segment['first_frame']}-{segment['last_frame']} "
            f"({', '.join(segment['reasons'])}; largest step {segment['max_step_m']:.2f} m): the trajectory "
            "there may have diverged"
        )
    return lines


def _summary(report: dict, name: str, out, loop_radius: float) -> list[str]:
    """The lines ``findernet slam`` prints: the odometry used, counts, health, ATE, loop search, back-end time."""
    lines = []
    odometry_file = report["config"]["odometry_file"]
    if odometry_file is not None and report["config"]["odometry_topic"] is not None:
        lines.append(
            f"odometry {odometry_file['topic']} of {odometry_file['path']} ({odometry_file['message_type']}, "
            f"{odometry_file['poses_in_file']} poses, by-timestamp); corrected trajectory: "
            f"{out}/{odometry_file['optimized']}"
        )
    elif odometry_file is not None:
        lines.append(
            f"odometry {odometry_file['path']} ({odometry_file['format'].upper()}, "
            f"{odometry_file['matching']}); corrected trajectory in its format: "
            f"{out}/{odometry_file['optimized']}"
        )
    health = report["odometry_health"]
    lines.append(
        f"{name}: {report['frames']} scans, {report['keyframes']} keyframes, "
        f"{report['loops_accepted']} loops accepted ({sum(report['loops_rejected'].values())} rejected)"
    )
    lines.append(
        f"odometry health {health['status']}: {len(health['suspect_segments'])} suspect "
        f"segments, {health['n_suspect_steps']} suspect steps"
    )
    if report["ate_odometry_m"] is not None:
        lines.append(
            f"ATE odometry {report['ate_odometry_m']:.3f} m -> optimized {report['ate_optimized_m']:.3f} m "
            f"({report['ate_reduction']:.1%} lower); loops correct {report['loops_correct']}"
            f"/{report['loops_accepted']}"
        )
    search = report["loop_search"]
    lines.append(
        f"loop search radius up to {search['max_radius_m'] or loop_radius:.0f} m; accepted loops by "
        f"candidate source: {search['accepted_by_source']}"
    )
    backend = report["backend_ms"]
    lines.append(f"back-end {backend['mean']:.1f} ms per keyframe (p95 {backend['p95']:.1f}); wrote {out}/")
    return lines
