"""``findernet demo``: the pipeline end to end on data it makes or ships (no network, no GPU).

1. the front-end on two real KITTI frames bundled in the package;
2. a small simulated town drive with revisits (same and opposite direction, other lane);
3. loop detection on it with the shipped cpu weights, beside levelled Scan Context in the same run;
4. loop closure (decoded-DEM registration, then GICP) on its ground-truth loop pairs;
5. pose-graph SLAM with drifting odometry, before and after FinderNet loop closures;
   with ``rerun`` a 3D recording of it for the Rerun viewer (docs/viewer.md).
"""

from __future__ import annotations

import time
from pathlib import Path

from findernet.apps.dem import save_dem_png
from findernet.apps.output import RunResult, write_report
from findernet.config import DEMConfig
from findernet.dem import dem_from_points
from findernet.io import Sequence, sample_sequence_path


def run_frontend(out_dir: Path) -> list[dict]:
    """Canonicalize and rasterize each bundled real KITTI frame, writing its DEM picture."""
    sequence = Sequence.open(sample_sequence_path())
    rows = []
    for k in range(len(sequence)):
        points = sequence.scan(k)
        start = time.perf_counter()
        canonical, dem = dem_from_points(points, DEMConfig())
        elapsed_ms = (time.perf_counter() - start) * 1000
        png = save_dem_png(dem, out_dir / f"dem_kitti_{sequence.frame_ids[k]:06d}.png")
        rows.append(
            {
                "frame": int(sequence.frame_ids[k]),
                "points": int(len(points)),
                "roll_deg": round(canonical.roll_deg, 3),
                "pitch_deg": round(canonical.pitch_deg, 3),
                "sensor_height_m": round(canonical.sensor_height, 3),
                "dem_occupancy": round(dem.occupancy, 4),
                "frontend_ms": round(elapsed_ms, 1),
                "png": png.name,
            }
        )
    return rows


def _stage(name: str):
    print(f"\n== {name}", flush=True)
    return time.perf_counter()


def run(*, out: Path, frames: int = 600, seed: int = 3, full: bool = True, rerun: Path | None = None) -> RunResult:
    """Run every stage into ``out``; ``full=False`` stops after the front-end (a quick check); ``rerun``: a
    ``.rrd`` file to write the SLAM stage's 3D recording to."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "sequence": str(sample_sequence_path()),
        "config": {"model": "cpu", "frames": frames, "seed": seed},
        "stages_s": {},
    }
    start = _stage("front-end on bundled real KITTI frames")
    report["frontend"] = run_frontend(out)
    report["stages_s"]["frontend"] = round(time.perf_counter() - start, 1)
    if full:
        _run_pipeline(out, frames, seed, report, rerun)
    path = write_report(out, report)
    markdown = _markdown(report)
    (out / "report.md").write_text(markdown)
    return RunResult(
        report, ["", markdown, f"wrote {out}/report.json, report.md and the pictures"], [path, out / "report.md"]
    )


def _run_pipeline(out_dir: Path, frames: int, seed: int, report: dict, rerun: Path | None) -> None:
    from findernet.apps import slam
    from findernet.apps.evaluation import run_closure, run_detection
    from findernet.eval.closure import closure_model
    from findernet.sim import simulate_sequence
    from findernet.slam import open_source

    sequence_dir = out_dir / "town_drive"
    start = _stage(f"simulating a {frames}-scan HDL-64 town drive with revisits (seed {seed})")
    if not (sequence_dir / "poses.txt").is_file():
        simulate_sequence(
            sequence_dir, world="town", sensor="hdl64", trajectory="loop", frames=frames, seed=seed, progress=True
        )
    report["simulation"] = {"folder": str(sequence_dir), "frames": frames}
    report["stages_s"]["simulate"] = round(time.perf_counter() - start, 1)

    start = _stage("loop detection: FinderNet (shipped cpu weights) vs levelled Scan Context")
    detection = run_detection(
        sequence=sequence_dir, out=out_dir / "detection", methods="findernet,scancontext-levelled"
    ).report
    report["detection"] = {
        "n_queries": detection["n_queries"],
        "n_revisits": detection["n_revisits"],
        "methods": detection["methods"],
    }
    report["stages_s"]["detection"] = round(time.perf_counter() - start, 1)

    start = _stage("loop closure on the ground-truth loop pairs (decoded DEMs, then GICP)")
    model, grid = closure_model("cpu")
    closure = run_closure(
        sequence=sequence_dir, out=out_dir / "closure", model=model, grid=grid, model_name="cpu", max_pairs=40
    ).report
    report["closure"] = {key: closure[key] for key in ("n_pairs", "dem", "icp")}
    report["stages_s"]["closure"] = round(time.perf_counter() - start, 1)

    start = _stage("SLAM: odometry with 2% drift + FinderNet loop factors in an iSAM2 pose graph")
    source = open_source(sequence=sequence_dir)
    slam_run = slam.run(source=source, out=out_dir / "slam", model=model, odometry="poses", drift=0.02)
    result, slam_report = slam_run.slam, slam_run.report
    report["slam"] = {
        key: slam_report[key]
        for key in ("ate_odometry_m", "ate_optimized_m", "loops_accepted", "loops_correct", "keyframes")
    }
    report["stages_s"]["slam"] = round(time.perf_counter() - start, 1)
    if rerun is not None:
        from findernet.viewer import log_slam

        start = _stage(f"3D recording of the SLAM run: {rerun}")
        log_slam(result, rerun, source.scans())
        report["rerun"] = {"file": str(rerun), "bytes": Path(rerun).stat().st_size}
        report["stages_s"]["rerun"] = round(time.perf_counter() - start, 1)


def _markdown(report: dict) -> str:
    lines = [
        "# findernet demo",
        "",
        "## Front-end on real KITTI frames",
        "",
        "| frame | points | roll (deg) | pitch (deg) | sensor height (m) | DEM occupied | ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in report["frontend"]:
        lines.append(
            f"| {r['frame']} | {r['points']} | {r['roll_deg']:+.2f} | {r['pitch_deg']:+.2f} | "
            f"{r['sensor_height_m']:.2f} | {r['dem_occupancy']:.1%} | {r['frontend_ms']:.0f} |"
        )
    if "detection" in report:
        d = report["detection"]
        lines += [
            "",
            f"## Loop detection ({d['n_queries']} queries, {d['n_revisits']} with a true revisit)",
            "",
            "| method | P1 AP | P1 max F1 | Recall@1 |",
            "|---|---|---|---|",
        ]
        for name, m in d["methods"].items():
            lines.append(f"| {name} | {m['ap_p1']:.3f} | {m['max_f1_p1']:.3f} | {m['recall_at_1']:.3f} |")
        c = report["closure"]
        lines += [
            "",
            f"## Loop closure ({c['n_pairs']} ground-truth loop pairs)",
            "",
            "| stage | success (< 2 m, < 5 deg) | mean t error (m) | mean r error (deg) |",
            "|---|---|---|---|",
        ]
        for stage in ("dem", "icp"):
            s = c[stage]
            lines.append(f"| {stage} | {s['success_rate']:.1%} | {s['rte_m']:.3f} | {s['rre_deg']:.3f} |")
        s = report["slam"]
        reduction = 1 - s["ate_optimized_m"] / s["ate_odometry_m"] if s["ate_odometry_m"] else 0.0
        lines += [
            "",
            "## SLAM (odometry with 2% injected drift)",
            "",
            "| keyframes | loops accepted | loops correct | ATE odometry (m) | ATE optimized (m) | reduction |",
            "|---|---|---|---|---|---|",
            f"| {s['keyframes']} | {s['loops_accepted']} | {s['loops_correct']} | {s['ate_odometry_m']:.2f} | "
            f"{s['ate_optimized_m']:.2f} | {reduction:.0%} |",
            "",
            "Pictures: `detection/`, `closure/`, `slam/` (top view with loop edges).",
        ]
    lines += ["", "Stage times (s): " + ", ".join(f"{k} {v}" for k, v in report["stages_s"].items())]
    return "\n".join(lines) + "\n"
