"""The ``findernet close`` runner: the relative pose of two scans and its seed Fig. 8 picture."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from findernet.apps.output import RunResult, figure, write_report
from findernet.closure import ClosureConfig, close_inputs, prepare_scan
from findernet.config import DEMConfig
from findernet.geometry import transform_points
from findernet.io import read_scan


def run(
    *,
    scan_a: Path,
    scan_b: Path,
    out: Path,
    model=None,
    model_name: str = "none",
    grid: DEMConfig,
    config: ClosureConfig = ClosureConfig(),
    rerun: Path | None = None,
) -> RunResult:
    """T_ab of two scans of one place (``model``: decoded DEMs and the DYT's yaw; None: the raw DEMs on
    ``grid``), written to ``out`` as report.json and registration.png."""
    points_a, points_b = read_scan(scan_a), read_scan(scan_b)
    a = prepare_scan(points_a, model, config, grid, name=str(scan_a))
    b = prepare_scan(points_b, model, config, grid, name=str(scan_b))
    closure = close_inputs(a, b, model, config)
    x, y, z, roll, pitch, yaw = closure.xyzrpy
    with np.printoptions(precision=6, suppress=True):
        lines = [f"T_ab (maps {scan_b.name} points into {scan_a.name}'s sensor frame):\n{closure.T}"]
    lines += [
        f"x {x:+.3f} m  y {y:+.3f} m  z {z:+.3f} m  roll {roll:+.2f} deg  pitch {pitch:+.2f} deg  yaw {yaw:+.2f} deg",
        f"stage {closure.stage}: fitness {closure.fitness:.3f} -> "
        f"{'ACCEPTED' if closure.accepted else 'REJECTED'} (DEM structure agreement {closure.dem_fitness:.3f}, "
        f"correlation peak {closure.peak:.3f}, peak-to-sidelobe {closure.psr:.1f})",
    ]
    out.mkdir(parents=True, exist_ok=True)
    picture = plot_registration(
        points_a,
        points_b,
        closure.T,
        out / "registration.png",
        f"{scan_a.name} (orange) + {scan_b.name} (blue), {closure.stage}, fitness {closure.fitness:.2f}",
    )
    report = {
        "sequence": None,
        "scans": [str(scan_a), str(scan_b)],
        "config": {"closure": config.to_dict(), "dem": grid.to_dict(), "model": model_name},
        **closure.to_dict(),
    }
    path = write_report(out, report)
    lines.append(f"wrote {picture} and {path}")
    files = [picture, path]
    if rerun is not None:
        from findernet.viewer import log_closure

        files.append(log_closure(points_a, points_b, closure, rerun, a.heights, b.heights))
        lines.append(f"wrote {files[-1]}")
    return RunResult(report, lines, files)


def plot_registration(
    points_a: np.ndarray,
    points_b: np.ndarray,
    T: np.ndarray,
    path,
    title: str = "",
    radius: float = 40.0,
    max_points: int = 60000,
    seed: int = 0,
):
    """Seed Fig. 8: both clouds from above after registration, query (a) orange, retrieved (b, moved) blue."""
    rng = np.random.default_rng(seed)
    with figure(path, 1, 1, dpi=120, figsize=(7, 7)) as (fig, ax):
        for points, transform, colour, label in (
            (points_a, np.eye(4), "tab:orange", "query (a)"),
            (points_b, T, "tab:blue", "retrieved (b), registered"),
        ):
            xyz = transform_points(np.asarray(transform), np.asarray(points)[:, :3])
            xyz = xyz[np.hypot(xyz[:, 0], xyz[:, 1]) < radius]
            if len(xyz) > max_points:
                xyz = xyz[rng.choice(len(xyz), max_points, replace=False)]
            ax.scatter(xyz[:, 1], xyz[:, 0], s=0.2, c=colour, alpha=0.6, linewidths=0, label=label, rasterized=True)
        ax.set_xlim(radius, -radius)  # +y (left of the sensor) drawn on the left, +x (forward) up
        ax.set_ylim(-radius, radius)
        ax.set_aspect("equal")
        ax.set_xlabel("y in frame a (m)")
        ax.set_ylabel("x in frame a (m)")
        ax.set_title(title or "loop closure (top-down)")
        ax.legend(loc="upper right", markerscale=20)
        fig.tight_layout()
    return path
