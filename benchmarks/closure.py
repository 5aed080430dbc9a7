"""Closure benchmark: ms per closure and success for DEM-only and DEM+GICP, beside GICP alone, one run.

    python benchmarks/closure.py [--sequence SEQ] [--max-pairs 40] [--grid cpu|paper] [--repeats 3]
                                 [--threads 1] [--out result.json]

Pairs: with ``--sequence``, its ground-truth loop pairs < 4 m outside a 50-frame exclusion (a seeded
draw of ``--max-pairs``); without it, real KITTI frames (shared/data/kitti00_head) against
re-subsampled copies of themselves moved by a known SE(3) -- yaw 0, 90, 180 deg and random, a few
metres, +-10 deg tilt -- so every revisit direction is present with an exact ground truth.

Methods on the same prepared scans (canonicalized, rasterized, GICP-preprocessed once; that cost is
reported separately): DEM registration only; DEM + GICP; GICP from the identity (what an ICP-only
closer does without a prior: it fails on opposite-direction revisits); GICP multi-start from 8 yaw
hypotheses, best structure fitness (a prior-free ICP that can handle any yaw, at 8 GICP runs).
Success = translation < 2 m and rotation < 5 deg. Ratios are against DEM-only, measured in this run.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from findernet.closure import ClosureConfig, close_inputs, prepare_scan, refine_closure, refine_icp, structure_fitness
from findernet.errors import FinderNetError
from findernet.eval.closure import heading_class, loop_pairs, subsample_pairs
from findernet.eval.metrics import Exclusion
from findernet.geometry import matrix_rpy, pose_error, relative_pose, rpy_matrix, se3, se3_inverse, transform_points
from findernet.io import Sequence, read_scan
from findernet.models import ModelConfig
from findernet.runtime import limit_threads

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_head"


def kitti_self_pairs(n_pairs: int, seed: int = 0):
    """(scan_a, scan_b, T_ab): KITTI frames vs moved, re-subsampled copies (yaw 0 / 90 / 180 / random)."""
    if not KITTI.is_dir():
        raise SystemExit(f"{KITTI} not found: pass --sequence SEQ with ground-truth loops")
    rng = np.random.default_rng(seed)
    paths = sorted((KITTI / "velodyne").glob("*.bin"))
    for k in range(n_pairs):
        scan = read_scan(paths[k % len(paths)])
        yaw = [0.0, 90.0, 180.0, rng.uniform(-180, 180)][k % 4] + rng.uniform(-5, 5)
        roll, pitch = rng.uniform(-10, 10, 2)
        x, y = rng.uniform(-3, 3, 2)
        truth = se3(rpy_matrix(*np.radians([roll, pitch, yaw])), [x, y, rng.uniform(-0.2, 0.2)])
        keep_a, keep_b = rng.random(len(scan)) < 0.7, rng.random(len(scan)) < 0.7
        yield scan[keep_a], transform_points(se3_inverse(truth), scan[keep_b]), truth


def sequence_pairs(path: Path, n_pairs: int, seed: int = 0):
    sequence = Sequence.open(path)
    poses = sequence.require_poses()
    pairs = loop_pairs(sequence.positions, sequence.frame_ids, sequence.times, Exclusion(50))
    for i, j in subsample_pairs(pairs, n_pairs, seed):
        yield sequence.scan(int(i)), sequence.scan(int(j)), relative_pose(poses[i], poses[j])


def multi_start_icp(a, b, config: ClosureConfig, starts: int = 8) -> np.ndarray:
    """GICP from `starts` yaw hypotheses about the sensor; the one with the best structure fitness."""
    best = (-1.0, np.eye(4))
    for yaw in np.arange(starts) * 2 * np.pi / starts:
        result = refine_icp(a.cloud, b.cloud, se3(rpy_matrix(0, 0, yaw)), config)
        fitness = structure_fitness(a.cloud, b.cloud, result.T_target_source, config)
        if fitness > best[0]:
            best = (fitness, np.asarray(result.T_target_source))
    return best[1]


def timed(repeats: int, fn, *args):
    """(result, median wall ms, median process-CPU ms) of fn(*args) over repeats calls.

    CPU time is what the call costs when it has a core to itself (wall time on a shared, oversubscribed
    machine includes waiting for one); both are reported.
    """
    wall, cpu, result = [], [], None
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = fn(*args)
        wall.append((time.perf_counter() - start) * 1000)
        cpu.append((time.process_time() - start_cpu) * 1000)
    return result, float(np.median(wall)), float(np.median(cpu))


def main(argv=None) -> int:
    limit_threads()  # single-threaded BLAS/OpenMP: numpy was imported before findernet
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sequence", type=Path, default=None, help="sequence with ground-truth loops")
    parser.add_argument("--max-pairs", type=int, default=40)
    parser.add_argument("--grid", choices=["cpu", "paper"], default="cpu")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats per pair (median)")
    parser.add_argument("--threads", type=int, default=1, help="GICP threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON")
    args = parser.parse_args(argv)

    grid = ModelConfig.named(args.grid).dem
    config = ClosureConfig(num_threads=args.threads)
    dem_only = replace(config, icp=False)
    pairs = (
        sequence_pairs(args.sequence, args.max_pairs, args.seed)
        if args.sequence
        else kitti_self_pairs(args.max_pairs, args.seed)
    )
    methods = ("dem", "dem+gicp", "gicp-identity", "gicp-8-starts")
    ms = {m: [] for m in methods}
    errors = {m: [] for m in methods}
    headings, prepare_ms, skipped = [], [], []
    for scan_a, scan_b, truth in pairs:
        start = time.perf_counter()
        try:
            a = prepare_scan(scan_a, None, config, grid)
            b = prepare_scan(scan_b, None, config, grid)
        except FinderNetError as exc:  # a scan the front-end rejects (e.g. no ground plane): not timed
            skipped.append(f"{type(exc).__name__}: {exc}")
            continue
        prepare_ms.append((time.perf_counter() - start) * 500)
        headings.append(heading_class(np.degrees(matrix_rpy(truth[:3, :3])[2])))
        closure, *ms_dem = timed(args.repeats, close_inputs, a, b, None, dem_only)
        refined, *ms_icp = timed(args.repeats, refine_closure, closure, a.cloud, b.cloud, config)
        identity, *ms_identity = timed(args.repeats, refine_icp, a.cloud, b.cloud, np.eye(4), config)
        multi, *ms_multi = timed(1, multi_start_icp, a, b, config)
        for method, T, t in (
            ("dem", closure.T, ms_dem),
            ("dem+gicp", refined.T, np.add(ms_dem, ms_icp)),
            ("gicp-identity", identity.T_target_source, ms_identity),
            ("gicp-8-starts", multi, ms_multi),
        ):
            ms[method].append(t)
            errors[method].append(pose_error(np.asarray(T), truth))

    headings = np.array(headings)
    source = str(args.sequence) if args.sequence else f"{KITTI} (self-pairs with known SE(3))"
    print(
        f"closure benchmark on {source}: {len(headings)} pairs, grid {args.grid} ({grid.size} x {grid.size} at "
        f"{grid.resolution} m), GICP threads {args.threads}; prepare {np.median(prepare_ms):.0f} ms per scan "
        "(canonicalize + DEM + GICP preprocessing, not in the times below)"
    )
    if skipped:
        print(f"skipped {len(skipped)} pairs whose scans the front-end rejected, e.g. {skipped[0]}")
    classes = [c for c in ("same", "orthogonal", "opposite") if (headings == c).any()]
    print(
        f"{'method':<15}{'wall ms':>9}{'cpu ms':>8}{'x DEM':>7}{'success':>9}"
        + "".join(f"{c:>12}" for c in classes)
        + f"{'mean m':>9}{'mean deg':>9}"
    )
    results = {
        "source": source,
        "n_pairs": int(len(headings)),
        "grid": args.grid,
        "threads": args.threads,
        "prepare_ms_per_scan": float(np.median(prepare_ms)),
        "skipped": skipped,
        "methods": {},
    }
    base = float(np.median(np.array(ms["dem"])[:, 0]))
    for method in methods:
        e = np.array(errors[method])
        ok = (e[:, 0] < 2.0) & (e[:, 1] < 5.0)
        per_class = {c: float(ok[headings == c].mean()) for c in classes}
        median, median_cpu = np.median(np.array(ms[method]), axis=0).tolist()
        mean_m = float(e[ok, 0].mean()) if ok.any() else float("nan")
        mean_deg = float(e[ok, 1].mean()) if ok.any() else float("nan")
        print(
            f"{method:<15}{median:>9.1f}{median_cpu:>8.1f}{median / base:>7.1f}{ok.mean():>9.1%}"
            + "".join(f"{per_class[c]:>12.0%}" for c in classes)
            + f"{mean_m:>9.3f}{mean_deg:>9.3f}"
        )
        results["methods"][method] = {
            "median_ms": median,
            "median_cpu_ms": median_cpu,
            "ratio_to_dem": median / base,
            "success_rate": float(ok.mean()),
            "success_by_heading": per_class,
            "mean_error_successful": [mean_m, mean_deg],
        }
    print("(ratio on wall ms; per-heading columns: success rate; mean errors over successful pairs)")
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
