"""The DYT's development drives: six simulated drives that look like the real NCLT keyframes, and the yaw error of
every DYT variant on them (what the ``search`` variant's settings were chosen on, findernet.models.dyt).

    python benchmarks/dyt_dev.py [--work DIR] [--pairs 100] [--synthetic 20] [--kitti-poses DIR]
    python benchmarks/dyt_dev.py --detection [--weights W ...] [--work DIR]

Each drive is an HDL-32E sequence of 1 m voxel clouds (``findernet simulate --sensor hdl32 --voxel 1``) whose scans
then lose the sensor-frame sectors NCLT's Segway keyframes lack (behind the robot beyond +-140 deg, and 75-100 deg to
its left); street loops (seeds 330-333) and two KITTI paths with revisits (08: opposite directions, 00; every 10th
pose, seeds 334-335). Neither training (``findernet.train.RECIPE_SEQUENCES``) nor the suite
(``findernet.eval.heldout``) uses these seeds. Printed per drive and in all: mean / p95 yaw error of the revisit
pairs, pairs more than 5 deg off, flips (> 90 deg) and the mean error of same-scan turns.

``--detection``: instead, P1 AP (``eval detection --past-only``, 50-frame exclusion) of FinderNet and the network alone
with each ``--weights`` file (default: the shipped ones), and of Scan Context as its authors' code does it from the
same run, per drive and the mean over the drives: the development sets training variants are chosen on.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from findernet.experiments.dyt import run_dyt_experiment
from findernet.models.dyt import VARIANTS
from findernet.runtime import limit_threads
from findernet.sim import simulate_sequence

DEFAULT_KITTI_POSES = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_head" / "poses"
# (world, trajectory, seed, frames, stride)
DRIVES = (
    ("suburb", "loop", 330, 400, 1),
    ("town", "loop", 331, 400, 1),
    ("park", "loop", 332, 400, 1),
    ("suburb", "loop", 333, 400, 1),
    ("suburb", "kitti:08", 334, 407, 10),
    ("town", "kitti:00", 335, 454, 10),
)


def blind(points: np.ndarray) -> np.ndarray:
    """The scan without the sectors NCLT's keyframes lack (sensor azimuth beyond +-140 deg and 75-100 deg)."""
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    return points[(np.abs(azimuth) < 140) & ~((azimuth > 75) & (azimuth < 100))]


def make_drive(work: Path, world: str, trajectory: str, seed: int, frames: int, stride: int, kitti_poses) -> Path:
    """The drive's blinded sequence under ``work`` (kept: a rerun reuses it)."""
    out = work / f"{world}_{trajectory.replace(':', '')}_s{seed}_blind"
    if (out / "poses.txt").is_file():
        return out
    full = simulate_sequence(
        work / f"{world}_{trajectory.replace(':', '')}_s{seed}",
        world=world,
        sensor="hdl32",
        trajectory=trajectory,
        frames=frames,
        seed=seed,
        kitti_poses=kitti_poses if trajectory.startswith("kitti") else None,
        stride=stride,
        voxel=1.0,
        progress=True,
    )
    (out / "velodyne").mkdir(parents=True, exist_ok=True)
    for scan in sorted((full / "velodyne").glob("*.bin")):
        blind(np.fromfile(scan, dtype=np.float32).reshape(-1, 4)).tofile(out / "velodyne" / scan.name)
    for name in ("calib.txt", "times.txt", "world.json", "poses.txt"):  # poses last: they mark the copy complete
        if (full / name).is_file():
            shutil.copy(full / name, out / name)
    return out


def detection(paths: list[Path], weights: list[Path | None]) -> None:
    """Print P1 AP of FinderNet / the network alone per weights file, and Scan Context's, on every drive."""
    from findernet.eval.detection import evaluate_detection
    from findernet.eval.methods import MethodOptions
    from findernet.eval.metrics import Exclusion

    for k, weight in enumerate(weights):
        methods = "findernet,findernet-network" + (",scancontext" if k == 0 else "")  # the baseline once
        label = "shipped" if weight is None else str(weight)
        aps: dict[str, list[float]] = {}
        for path in paths:
            report = evaluate_detection(
                path, methods, Exclusion(past_only=True), options=MethodOptions(weights=weight), progress=False
            ).report
            row = {name: metrics["ap_p1"] for name, metrics in report["methods"].items()}
            for name, ap in row.items():
                aps.setdefault(name, []).append(ap)
            print(f"{label:24s} {path.name:28s} " + "  ".join(f"{n} {ap:.3f}" for n, ap in row.items()), flush=True)
        print(f"{label:24s} {'mean of the drives':28s} " + "  ".join(f"{n} {np.mean(v):.3f}" for n, v in aps.items()))


def main(argv=None) -> int:
    limit_threads(1)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("dyt-dev"), help="where the drives are kept")
    parser.add_argument("--pairs", type=int, default=100, help="revisit pairs per drive")
    parser.add_argument("--synthetic", type=int, default=20, help="same-scan turns per drive")
    parser.add_argument("--kitti-poses", type=Path, default=DEFAULT_KITTI_POSES, help="folder holding KITTI NN.txt")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    parser.add_argument("--detection", action="store_true", help="P1 AP of detection instead of the DYT's errors")
    parser.add_argument("--weights", type=Path, nargs="+", default=[None], help="--detection: weights files to compare")
    args = parser.parse_args(argv)
    if not args.kitti_poses.is_dir():
        parser.error(f"--kitti-poses {args.kitti_poses}: no such folder (the KITTI drives need 08.txt and 00.txt)")
    if args.detection:
        detection([make_drive(args.work, *drive, args.kitti_poses) for drive in DRIVES], args.weights)
        return 0
    rows = {variant: [] for variant in VARIANTS}
    for drive in DRIVES:
        path = make_drive(args.work, *drive, args.kitti_poses)
        report = run_dyt_experiment(path, pairs=args.pairs, synthetic=args.synthetic, progress=False).report
        for variant in VARIANTS:
            revisit, turned = report["variants"][variant]["revisit"], report["variants"][variant]["synthetic"]
            over_5 = round((1 - revisit["within_5deg"]) * revisit["n"])
            rows[variant].append((path.name, revisit, over_5, turned))
            print(
                f"{path.name:28s} {variant:8s} revisits {revisit['n']:3d}: mean {revisit['mean_deg']:6.2f} p95 "
                f"{revisit['p95_deg']:6.2f}  > 5 deg {over_5:3d}  flips {revisit['over_90deg']:2d} | same-scan turns "
                f"mean {turned.get('mean_deg', float('nan')):.2f}",
                flush=True,
            )
    print("\nall drives (mean of the drives' means; counts summed):")
    for variant, drive_rows in rows.items():
        print(
            f"  {variant:8s} mean {np.mean([r[1]['mean_deg'] for r in drive_rows]):.3f}  > 5 deg "
            f"{sum(r[2] for r in drive_rows)}  flips {sum(r[1]['over_90deg'] for r in drive_rows)}  same-scan turns "
            f"{np.nanmean([r[3].get('mean_deg', np.nan) for r in drive_rows]):.3f}"
        )
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
