"""Simulator benchmark: HDL-64 scans per second (1 worker vs 2, same run) and the realism check.

Throughput is the marginal rate (frames N minus a short warm-up run, so world building and Embree
scene setup are left out; both are printed too). The realism check compares kitti00_head with a
simulated HDL-64 town drive: points per scan, range histogram, ground fraction, DEM occupancy and
the DEM's zstd-19 size (real median 11.4 kB; the simulator must land within +-30 %), and writes a
side-by-side DEM figure and a range-histogram figure.

Usage: python benchmarks/sim.py [--frames N] [--realism] [--real DIR] [--figures DIR] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from findernet.io import Sequence
from findernet.runtime import limit_threads
from findernet.sim import simulate_sequence
from findernet.sim.realism import RANGE_BINS, scan_statistics, summarize

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_head"
REAL_MEDIAN_DEM_BYTES = 11400


def _timed_run(folder: Path, frames: int, workers: int, seed: int) -> float:
    start = time.perf_counter()
    simulate_sequence(
        folder, world="town", sensor="hdl64", trajectory="loop", frames=frames, seed=seed, workers=workers
    )
    return time.perf_counter() - start


def throughput(frames: int, warmup: int, seed: int) -> dict:
    """Marginal scans/s for 1 and 2 workers, plus setup time and peak memory."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            short = _timed_run(Path(tmp) / f"w{workers}_short", warmup, workers, seed)
            full = _timed_run(Path(tmp) / f"w{workers}_full", frames, workers, seed)
            out[f"workers_{workers}"] = {
                "scans_per_s": (frames - warmup) / (full - short),
                "setup_s": short - warmup * (full - short) / (frames - warmup),
                "total_s": full,
            }
        bytes_on_disk = sum(p.stat().st_size for p in (Path(tmp) / "w2_full" / "velodyne").iterdir())
    out["peak_rss_mb_parent"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["peak_rss_mb_worker"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    out["mb_per_scan_on_disk"] = bytes_on_disk / frames / 1e6
    out["speedup_2_over_1"] = out["workers_2"]["scans_per_s"] / out["workers_1"]["scans_per_s"]
    return out


def cpu_per_scan(scans: int, seed: int) -> dict:
    """CPU ms per HDL-64 scan in one process (robust to other load on the machine), against the
    generic trimesh ray API (``RayMeshIntersector.intersects_location``) on the same rays as baseline."""
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from findernet.io.kitti import write_kitti_bin
    from findernet.sim import Raycaster, WorldConfig, build_world, car_loop, get_sensor

    world = build_world(WorldConfig(seed=seed))
    vertices, faces, materials = world.mesh(0)
    caster = Raycaster(vertices, faces, materials, albedo_seed=seed)
    sensor = get_sensor("hdl64")
    poses = car_loop(world.grid, world.terrain, scans, np.random.default_rng(seed)).poses
    with tempfile.TemporaryDirectory() as tmp:
        start = time.process_time()
        for k, pose in enumerate(poses):
            write_kitti_bin(Path(tmp) / f"{k:06d}.bin", caster.scan(sensor, pose, np.random.default_rng(k)))
        ours = (time.process_time() - start) / scans * 1000
    intersector = RayMeshIntersector(trimesh.Trimesh(vertices, faces, process=False))
    directions = sensor.directions[sensor.fired]
    start = time.process_time()
    for pose in poses[: max(1, scans // 4)]:
        rays = directions @ pose[:3, :3].T
        intersector.intersects_location(np.broadcast_to(pose[:3, 3], rays.shape), rays, multiple_hits=False)
    baseline = (time.process_time() - start) / max(1, scans // 4) * 1000
    return {
        "cpu_ms_per_scan": ours,
        "rays_per_scan": int(len(directions)),
        "trimesh_intersects_location_cpu_ms": baseline,
        "ideal_scans_per_s_on_2_cores": 2000.0 / ours,
    }


def _stats(sequence: Sequence, indices) -> list[dict]:
    return [scan_statistics(sequence.scan(k)) for k in indices]


def realism(real_dir: Path, figures: Path | None, seeds: tuple[int, ...], frames: int) -> dict:
    """Real kitti00_head vs simulated HDL-64 town drives (scans spread over each drive)."""
    real = Sequence.open(real_dir)
    real_stats = _stats(real, range(len(real)))
    sim_stats = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            seq = Sequence.open(simulate_sequence(Path(tmp) / f"s{seed}", frames=frames, seed=seed, workers=2))
            sim_stats += _stats(seq, np.linspace(0, len(seq) - 1, 8).astype(int))
    result = {
        "real": summarize(real_stats),
        "sim": summarize(sim_stats),
        "seeds": list(seeds),
        "real_reference_dem_bytes": REAL_MEDIAN_DEM_BYTES,
    }
    result["dem_bytes_ratio_to_reference"] = result["sim"]["dem_zstd_bytes"] / REAL_MEDIAN_DEM_BYTES
    result["dem_bytes_ratio_to_measured_real"] = result["sim"]["dem_zstd_bytes"] / result["real"]["dem_zstd_bytes"]
    result["dem_bytes_within_30_percent"] = bool(abs(result["dem_bytes_ratio_to_reference"] - 1) <= 0.3)
    if figures is not None:
        _figures(figures, real_stats, sim_stats, result)
    return result


def _figures(folder: Path, real_stats, sim_stats, result) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(18, 6.4))
    picks = [
        ("real KITTI 00, frame 0", real_stats[0]),
        ("simulated town (HDL-64)", sim_stats[2]),
        ("simulated town (HDL-64)", sim_stats[9]),
    ]
    for ax, (title, stats) in zip(axes, picks, strict=True):
        ax.imshow(np.clip(stats["heights"], 0, 4), cmap="viridis", vmin=0, vmax=4)
        ax.set_title(
            f"{title}\n{stats['dem_zstd_bytes'] / 1000:.1f} kB zstd-19, occupancy {stats['dem_occupancy']:.3f}"
        )
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("DEMs, 500 x 500 cells at 0.1 m (heights 0-4 m); sensor at the centre, +x down the rows")
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(folder / "realism_dem.png", dpi=80)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    centres = np.arange(len(RANGE_BINS) - 1)
    ax.bar(centres - 0.2, result["real"]["range_histogram"], 0.4, label="real kitti00_head")
    ax.bar(centres + 0.2, result["sim"]["range_histogram"], 0.4, label="simulated town, HDL-64")
    ax.set_xticks(centres, [f"{a:.0f}-{b:.0f}" for a, b in zip(RANGE_BINS[:-1], RANGE_BINS[1:], strict=True)])
    ax.set_xlabel("range (m)")
    ax.set_ylabel("share of points")
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "realism_ranges.png", dpi=80)
    plt.close(fig)


def main() -> None:
    limit_threads()  # single-threaded BLAS/OpenMP: numpy was imported before findernet
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200, help="frames per throughput run (default 200)")
    parser.add_argument("--warmup", type=int, default=20, help="frames of the short run subtracted (default 20)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--realism", action="store_true", help="also run the realism check against kitti00_head")
    parser.add_argument("--real", type=Path, default=REAL, help="real KITTI sequence folder")
    parser.add_argument("--figures", type=Path, default=None, help="write realism_dem.png / realism_ranges.png here")
    parser.add_argument("--json", type=Path, default=None, help="write all numbers here")
    args = parser.parse_args()
    report = {"cpu": cpu_per_scan(40, args.seed), "throughput": throughput(args.frames, args.warmup, args.seed)}
    c = report["cpu"]
    print(
        f"HDL-64 town scan ({c['rays_per_scan']} rays, cast + return model + write): {c['cpu_ms_per_scan']:.1f} "
        f"CPU ms;  baseline trimesh intersects_location alone: {c['trimesh_intersects_location_cpu_ms']:.1f} CPU ms "
        f"({c['trimesh_intersects_location_cpu_ms'] / c['cpu_ms_per_scan']:.1f}x);  "
        f"=> {c['ideal_scans_per_s_on_2_cores']:.0f} scans/s on 2 free cores"
    )
    t = report["throughput"]
    print(f"HDL-64 town loop, {args.frames} frames (marginal rate, setup excluded):")
    for workers in (1, 2):
        w = t[f"workers_{workers}"]
        print(
            f"  {workers} worker(s): {w['scans_per_s']:.1f} scans/s  (setup {w['setup_s']:.1f} s, "
            f"total {w['total_s']:.1f} s)"
        )
    print(
        f"  2 workers / 1 worker: {t['speedup_2_over_1']:.2f}x;  peak RSS parent {t['peak_rss_mb_parent']:.0f} MB, "
        f"worker {t['peak_rss_mb_worker']:.0f} MB;  "
        f"{t['mb_per_scan_on_disk']:.2f} MB per scan on disk"
    )
    if args.realism:
        r = realism(args.real, args.figures, (1, 2, 3), 240)
        report["realism"] = r
        print(f"realism ({r['real']['scans']} real vs {r['sim']['scans']} simulated scans, medians):")
        for key in (
            "points",
            "range_median_m",
            "ground_fraction",
            "dem_occupancy",
            "dem_zstd_bytes",
            "intensity_median",
        ):
            print(f"  {key:<18} real {r['real'][key]:>10.3f}   sim {r['sim'][key]:>10.3f}")
        print(
            f"  DEM zstd-19 size / 11.4 kB reference: {r['dem_bytes_ratio_to_reference']:.2f} "
            f"({'within' if r['dem_bytes_within_30_percent'] else 'OUTSIDE'} +-30 %)"
        )
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
