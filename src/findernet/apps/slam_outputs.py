"""What a SLAM run writes: the report (ATE and loop correctness against the ground truth), the trajectories
(KITTI, TUM), pose_graph.g2o, loops.csv and the top-view figure."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from findernet.apps.output import figure, write_report
from findernet.eval.detection import json_safe
from findernet.eval.trajectory import (
    align_trajectory,
    ate_rmse,
    write_g2o,
    write_kitti_trajectory,
    write_tum_trajectory,
)
from findernet.geometry import matrix_rpy, pose_error, relative_pose
from findernet.slam import LoopRecord, SlamPipeline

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


def loop_is_correct(
    record: LoopRecord, keyframe_frames: np.ndarray, ground_truth: np.ndarray, max_m: float = 2.0, max_deg: float = 5.0
) -> bool:
    """A loop measurement agrees with the ground truth (closure success: < 2 m and < 5 deg)."""
    truth = relative_pose(ground_truth[keyframe_frames[record.a]], ground_truth[keyframe_frames[record.b]])
    metres, degrees = pose_error(record.transform, truth)
    return bool(metres < max_m and degrees < max_deg)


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
                # keyframes that could not be levelled (AmbiguousGroundError and the like): never a query or candidate
                "keyframes_not_levelled": getattr(result.pipeline.proposer, "not_levelled", {}),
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
