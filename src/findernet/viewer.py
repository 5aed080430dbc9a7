"""3D recordings of finished results for the Rerun viewer (``--rerun FILE.rrd``; ``rerun FILE.rrd`` opens one).

Each function writes one ``.rrd`` file (application id "findernet") from results already computed, so a
recording never changes what a command computes. Recordings stay small: at most ``MAX_SCANS`` scans per
recording, each randomly downsampled to ``MAX_SCAN_POINTS`` points (float32 xyz, about 0.25 MB a scan).
The ``rerun-sdk`` package is optional (``pip install findernet[viewer]``); ``import findernet`` never needs it.
"""

from __future__ import annotations

from collections.abc import Iterable
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from findernet.errors import ConfigError, FinderNetError
from findernet.geometry import transform_points

APPLICATION_ID = "findernet"
MAX_SCANS = 8
MAX_SCAN_POINTS = 20000
GREEN, RED, ORANGE, BLUE, GREY = (40, 180, 60), (220, 40, 40), (255, 140, 0), (30, 110, 220), (140, 140, 140)


def require_rerun():
    """The ``rerun`` module, or a ConfigError saying how to install it (checked before a command does any work)."""
    try:
        import rerun
    except ImportError:
        raise ConfigError("--rerun needs the rerun-sdk package: pip install findernet[viewer]") from None
    return rerun


@contextmanager
def _recording(path):
    """A recording stream saving to ``path`` (no viewer is spawned); flushed and closed on exit."""
    rr = require_rerun()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APPLICATION_ID)
    rec.save(path)
    try:
        yield rr, rec
    finally:
        rec.flush()
        rec.disconnect()


def _downsample(points: np.ndarray, seed: int = 0) -> np.ndarray:
    """At most MAX_SCAN_POINTS xyz rows of a cloud, float32 (a seeded random subset)."""
    xyz = np.asarray(points)[:, :3]
    if len(xyz) > MAX_SCAN_POINTS:
        xyz = xyz[np.random.default_rng(seed).choice(len(xyz), MAX_SCAN_POINTS, replace=False)]
    return xyz.astype(np.float32)


def _edges(positions: np.ndarray, pairs) -> list[np.ndarray]:
    """One two-point strip per (i, j) pair of rows of ``positions``."""
    return [positions[[i, j]] for i, j in pairs]


def _log_edges(rr, rec, entity: str, strips: list[np.ndarray], colour) -> None:
    if strips:
        rec.log(entity, rr.LineStrips3D(strips, colors=[colour]), static=True)


def _log_dem(rr, rec, entity: str, heights: np.ndarray) -> None:
    """A DEM as a colour-mapped image whose values are heights in metres."""
    rec.log(entity, rr.DepthImage(np.asarray(heights, dtype=np.float32), meter=1.0, colormap="viridis"), static=True)


def log_slam(result, path, scans: Iterable | None = None) -> Path:
    """Write a SLAM run to ``path``: odometry, optimized (and ground-truth) trajectories, keyframes, loop edges by
    status, the sensor pose on the "frame" timeline, and up to MAX_SCANS evenly spaced keyframe scans in the map.

    ``scans`` is the run's ``(timestamp, points)`` stream again (``SlamSource.scans()``); without it no scans are
    logged. Estimates are SE(3)-aligned onto the ground truth when known, as in trajectory.png.
    """
    from findernet.eval.trajectory import align_trajectory

    odometry, optimized = result.odometry, result.optimized
    if result.ground_truth is not None and len(odometry) >= 3:
        odometry = align_trajectory(odometry, result.ground_truth)
        optimized = align_trajectory(optimized, result.ground_truth)
    frames = result.keyframe_frames
    keyframes = optimized[frames, :3, 3]
    with _recording(path) as (rr, rec):
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if result.ground_truth is not None:
            rec.log("world/ground_truth", rr.LineStrips3D([result.ground_truth[:, :3, 3]], colors=[GREY]), static=True)
        rec.log("world/odometry", rr.LineStrips3D([odometry[:, :3, 3]], colors=[RED]), static=True)
        rec.log("world/optimized", rr.LineStrips3D([optimized[:, :3, 3]], colors=[BLUE]), static=True)
        rec.log("world/keyframes", rr.Points3D(keyframes, radii=0.3, labels=[str(f) for f in frames]), static=True)
        accepted, wrong, rejected = [], [], []
        for index, record in enumerate(result.loops):
            bucket = (
                rejected
                if record.status != "accepted"
                else (wrong if result.loop_correct and not result.loop_correct[index] else accepted)
            )
            bucket.append((record.a, record.b))
        for name, pairs, colour in (
            ("accepted", accepted, GREEN),
            ("accepted_wrong", wrong, RED),
            ("rejected", rejected, ORANGE),
        ):
            _log_edges(rr, rec, f"world/loops/{name}", _edges(keyframes, pairs), colour)
        rec.send_columns(
            "world/sensor",
            indexes=[rr.TimeColumn("frame", sequence=np.arange(len(optimized)))],
            columns=rr.Transform3D.columns(translation=optimized[:, :3, 3], mat3x3=optimized[:, :3, :3]),
        )
        if scans is not None:
            wanted = set(frames[np.unique(np.linspace(0, len(frames) - 1, min(MAX_SCANS, len(frames))).astype(int))])
            for frame, (_, points) in enumerate(scans):
                if frame > max(wanted, default=-1):
                    break
                if frame in wanted and not isinstance(points, FinderNetError):
                    rec.set_time("frame", sequence=frame)
                    rec.log(
                        f"world/scans/{frame:06d}",
                        rr.Points3D(transform_points(optimized[frame], _downsample(points, frame)), radii=0.05),
                    )
    return Path(path)


def log_detection(sequence, pairs: list[tuple[int, int]], path, dem_config=None, correct_m: float = 4.0) -> Path:
    """Write a detection run to ``path``: keyframe positions (from the sequence's poses, when it has them), the loop
    edges ``pairs`` of (query, match) frame ids, coloured correct (< ``correct_m`` apart) or incorrect, and the DEMs
    of the first loop's two scans (of the first scan without loops) as images."""
    from findernet.config import DEMConfig
    from findernet.dem import dem_from_points

    index = {int(f): i for i, f in enumerate(sequence.frame_ids)}
    with _recording(path) as (rr, rec):
        if sequence.poses is not None:
            positions = sequence.positions
            rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            rec.log("world/trajectory", rr.LineStrips3D([positions], colors=[GREY]), static=True)
            rec.log("world/keyframes", rr.Points3D(positions, radii=0.3), static=True)
            edges = _edges(positions, [(index[q], index[m]) for q, m in pairs])
            correct = [np.linalg.norm(a - b) < correct_m for a, b in edges]
            _log_edges(rr, rec, "world/loops/correct", [e for e, c in zip(edges, correct, strict=True) if c], GREEN)
            _log_edges(rr, rec, "world/loops/incorrect", [e for e, c in zip(edges, correct, strict=True) if not c], RED)
        shown = pairs[0] if pairs else (int(sequence.frame_ids[0]),)
        for role, frame in zip(("query", "match"), shown, strict=False):
            _, dem = dem_from_points(sequence.scan(index[frame]), dem_config or DEMConfig())
            _log_dem(rr, rec, f"dem/{role}_{frame:06d}", dem.heights)
    return Path(path)


def log_closure(
    points_a: np.ndarray,
    points_b: np.ndarray,
    closure,
    path,
    dem_a: np.ndarray | None = None,
    dem_b: np.ndarray | None = None,
) -> Path:
    """Write a loop closure to ``path``: both clouds in scan a's sensor frame after registration (query orange,
    retrieved blue, as registration.png), the pose and its verdict as text, and the two DEMs as images."""
    x, y, z, roll, pitch, yaw = closure.xyzrpy
    with _recording(path) as (rr, rec):
        rec.log("scan_a", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("scan_a/query", rr.Points3D(_downsample(points_a), colors=[ORANGE], radii=0.05), static=True)
        rec.log(
            "scan_a/retrieved",
            rr.Points3D(transform_points(np.asarray(closure.T), _downsample(points_b, 1)), colors=[BLUE], radii=0.05),
            static=True,
        )
        rec.log(
            "closure",
            rr.TextDocument(
                f"stage {closure.stage}, fitness {closure.fitness:.3f}: "
                f"{'ACCEPTED' if closure.accepted else 'REJECTED'}\n"
                f"x {x:+.3f} m, y {y:+.3f} m, z {z:+.3f} m, roll {roll:+.2f} deg, pitch {pitch:+.2f} deg, "
                f"yaw {yaw:+.2f} deg"
            ),
            static=True,
        )
        for name, heights in (("a", dem_a), ("b", dem_b)):
            if heights is not None:
                _log_dem(rr, rec, f"dem/{name}", heights)
    return Path(path)
