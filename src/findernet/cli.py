"""The ``findernet`` command line: one sub-command per task, each a thin wrapper over the library."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from findernet import __version__
from findernet.errors import FinderNetError


def _add_dem(commands, experiment, evaluate):
    p = commands.add_parser("dem", help="canonicalise one scan and write its Digital Elevation Map")
    p.add_argument("scan", type=Path, help="point-cloud file (.bin .pcd .ply .npy .npz .las .laz)")
    p.add_argument("--out", type=Path, default=Path("dem.png"), help="PNG path; the raw heights go beside it as .npy")
    p.add_argument("--size", type=int, default=500, help="cells per side (default 500)")
    p.add_argument("--resolution", type=float, default=0.1, help="metres per cell (default 0.1)")
    p.add_argument("--height-reference", choices=["local", "plane"], default="local",
                   help="heights above a local ground grid (robust to slopes) or above the fitted plane")
    p.set_defaults(func=_run_dem)


def _run_dem(args):
    from findernet.canonical import canonicalize
    from findernet.config import DEMConfig
    from findernet.dem import rasterize, save_dem_png
    from findernet.io import read_scan

    points = read_scan(args.scan)
    canonical = canonicalize(points)
    dem = rasterize(canonical, DEMConfig(size=args.size, resolution=args.resolution,
                                         height_reference=args.height_reference))
    save_dem_png(dem, args.out)
    print(f"{args.scan}: {len(points)} points, roll {canonical.roll_deg:+.2f} deg, "
          f"pitch {canonical.pitch_deg:+.2f} deg, sensor {canonical.sensor_height:.2f} m above ground, "
          f"{dem.occupancy:.1%} cells occupied")
    print(f"wrote {args.out} and {args.out.with_suffix('.npy')}")


def _add_demo(commands, experiment, evaluate):
    p = commands.add_parser("demo", help="run findernet end to end on bundled data (no network needed)")
    p.add_argument("--out", type=Path, default=Path("findernet-demo"), help="output folder (default findernet-demo/)")
    p.set_defaults(func=_run_demo)


def _run_demo(args):
    from findernet.demo import run_demo

    run_demo(args.out)


def _add_canonicalizer(commands, experiment, evaluate):
    p = experiment.add_parser("canonicalizer", help="roll/pitch error of coarse vs fine ground alignment (seed 7.5.1)")
    p.add_argument("--sequence", type=Path, required=True, help="KITTI-layout sequence folder")
    p.add_argument("--pairs", type=int, default=100, help="pairs of scans < 4 m apart to rotate (default 100)")
    p.add_argument("--max-deg", type=float, default=60.0, help="roll/pitch drawn uniformly in +-this (default 60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("canonicalizer"), help="output folder")
    p.set_defaults(func=_run_canonicalizer)


def _run_canonicalizer(args):
    from findernet.experiments.canonicalizer import run_canonicalizer_experiment

    r = run_canonicalizer_experiment(args.sequence, args.pairs, args.max_deg, args.out, args.seed)
    print(f"{r['n']} pairs, rotations up to +-{r['max_deg']} deg: mean |error| roll / pitch")
    print(f"  coarse (RANSAC)       {r['coarse_roll_deg']:.3f} / {r['coarse_pitch_deg']:.3f} deg")
    print(f"  fine (least squares)  {r['fine_roll_deg']:.3f} / {r['fine_pitch_deg']:.3f} deg")
    print("  seed paper            coarse 3.249 / 4.158, fine 1.260 / 1.352 deg")
    print(f"wrote {args.out}/report.json")


# Each entry adds one sub-command: fn(commands, experiment_commands, eval_commands).
COMMANDS = [
    _add_demo,
    _add_dem,
    _add_canonicalizer,
    # findernet: more commands are registered here
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="findernet",
        description="LiDAR loop detection and closure (FinderNet) on a CPU. "
        "Run 'findernet demo' for an end-to-end example, or 'findernet COMMAND --help'.",
    )
    parser.add_argument("--version", action="version", version=f"findernet {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    experiment = commands.add_parser("experiment", help="rerun one of the paper's experiments")
    experiment_commands = experiment.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    evaluate = commands.add_parser("eval", help="evaluate detection or closure on a sequence")
    eval_commands = evaluate.add_subparsers(dest="evaluation", metavar="WHAT", required=True)
    for add in COMMANDS:
        add(commands, experiment_commands, eval_commands)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 1
    try:
        result = args.func(args)
    except FinderNetError as exc:
        print(f"findernet: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("findernet: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
