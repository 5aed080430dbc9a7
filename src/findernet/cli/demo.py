"""``findernet demo``: the pipeline end to end on data it makes or ships (no network, no GPU)."""

from __future__ import annotations

from pathlib import Path

from findernet.cli.options import COUNT, add_rerun


def register(commands, experiment, evaluate):
    p = commands.add_parser("demo", help="run findernet end to end on bundled data (no network needed)")
    p.add_argument("--out", type=Path, default=Path("findernet-demo"), help="output folder (default findernet-demo/)")
    p.add_argument("--frames", type=COUNT, default=600, help="scans in the simulated town drive (default 600)")
    p.add_argument("--seed", type=int, default=3, help="seed of the simulated world and drive (default 3)")
    p.add_argument("--frontend-only", action="store_true", help="only canonicalize and rasterize the KITTI frames")
    add_rerun(p)
    p.set_defaults(func=_run_demo)


def _run_demo(args):
    from findernet.apps import demo

    result = demo.run(out=args.out, frames=args.frames, seed=args.seed, full=not args.frontend_only, rerun=args.rerun)
    print(result.summary())
