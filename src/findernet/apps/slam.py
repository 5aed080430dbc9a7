"""The ``findernet slam`` runner: odometry, loops and pose graph built from the options, driven over a source with a
progress bar; its outputs (findernet.apps.slam_outputs) written at the end, or when a scan stops the run."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from findernet.apps.output import RunResult
from findernet.apps.slam_outputs import OUTPUT_FILES, SlamResult, loop_is_correct, write_slam_outputs
from findernet.canonical import levelling_summary
from findernet.errors import ConfigError, FinderNetError, InvalidScanError, ScanReadError, SlamError
from findernet.eval.trajectory import (
    ate_rmse,
)
from findernet.io.imu import MAX_GAP_S, StampedGravity
from findernet.odometry import OdometryHealthConfig
from findernet.slam import SlamConfig, SlamPipeline, SlamSource, make_loops, make_odometry


@dataclass
class SlamRun(RunResult):
    """``run``'s outcome: besides the report and printed lines, the run itself and the warnings for stderr."""

    slam: SlamResult | None = None
    warnings: list[str] = field(default_factory=list)


def run_slam(
    scans: Iterable[tuple[float, np.ndarray | FinderNetError]],
    pipeline: SlamPipeline,
    ground_truth: np.ndarray | None = None,
    total: int | None = None,
    progress: bool = True,
    partial: bool = False,
    skip_invalid: bool = False,
    gravity: np.ndarray | StampedGravity | None = None,
) -> SlamResult:
    """Feed ``(timestamp, points)`` scans through the pipeline with a live progress bar.

    With ground truth (one pose per scan) the bar shows the current ATE and every loop is checked.
    A scan given as the ScanReadError of reading it, or with too few points, stops the run, or with
    ``skip_invalid`` is posed by the odometry's prediction alone (so trajectories keep one pose per scan)
    and listed in ``skipped``. A findernet error is raised, or with ``partial`` the result of the scans
    before it is returned with ``stopped`` set (so the caller can write it). ``gravity`` (the up direction in the
    sensor frame, one per scan or stamped): keyframes are levelled by it.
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
                pipeline.step(points, timestamp, _up_direction(gravity, len(times), timestamp))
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


def _up_direction(gravity, index: int, timestamp: float) -> np.ndarray | None:
    """Scan ``index``'s IMU up direction: its row of a per-scan array, or a stamped one's at its timestamp."""
    if gravity is None:
        return None
    return gravity.at(timestamp) if isinstance(gravity, StampedGravity) else gravity[index]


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
    use_gravity: bool = True,
) -> SlamRun:
    """Run the whole pipeline on a source and write every output to ``out`` (and a Rerun recording to ``rerun``).

    ``model``: the loaded FinderNet of ``loops="findernet"`` (``model_name`` its configuration, for the report).
    ``skip_invalid``: a scan that cannot be read is posed by the odometry alone (``run_slam``) instead of stopping
    the run. ``odometry_topic``: the odometry from that topic of the source's bag (``slam.make_odometry``). A run
    the pipeline cannot finish (SlamError) still writes the outputs of the scans before, then raises.
    ``use_gravity``: level keyframes by the source's gravity.txt when it has one.
    """
    front_end = make_odometry(odometry, source, drift, seed, kiss_config, odometry_topic)
    pipeline = SlamPipeline(
        front_end, *make_loops(loops, source, model, seed, closure_dem, dyt_yaw), config=config, health=health
    )
    gravity = source.gravity if use_gravity else None
    result = run_slam(
        source.scans(),
        pipeline,
        source.ground_truth,
        source.total,
        progress,
        partial=True,
        skip_invalid=skip_invalid,
        gravity=gravity,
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
        "levelling": levelling_summary(gravity is not None, "gravity.txt" if source.imu is None else "imu topic"),
        "imu": _imu_summary(source, gravity),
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


def _imu_summary(source: SlamSource, gravity) -> dict | None:
    """A bag's IMU topic as used (topic, source, messages, rotation into the LiDAR frame, scans it did not cover)."""
    if source.imu is None or gravity is None:
        return None
    return {**source.imu, "scans_without_imu": gravity.missed}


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
    imu = report["config"]["imu"]
    if imu is not None:
        lines.append(
            f"levelled within the gravity of {imu['topic']} ({imu['source']}, {imu['messages']} messages); "
            f"{imu['scans_without_imu']} scans without an IMU sample within {MAX_GAP_S} s, levelled without it"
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
