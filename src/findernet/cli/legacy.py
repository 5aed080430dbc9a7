"""Commands not yet moved into their own module of findernet.cli (each is moved whole)."""

from __future__ import annotations

from pathlib import Path

from findernet.cli.options import (
    COUNT,
    add_model,
    add_rerun,
    add_submap,
    float_list,
    submap_config,
)

_add_rerun = add_rerun
_add_model_options = add_model
_add_submap_options = add_submap
_submap_config = submap_config
_float_list = float_list


def _add_demo(commands, experiment, evaluate):
    p = commands.add_parser("demo", help="run findernet end to end on bundled data (no network needed)")
    p.add_argument("--out", type=Path, default=Path("findernet-demo"), help="output folder (default findernet-demo/)")
    p.add_argument("--frames", type=COUNT, default=600, help="scans in the simulated town drive (default 600)")
    p.add_argument("--seed", type=int, default=3, help="seed of the simulated world and drive (default 3)")
    p.add_argument("--frontend-only", action="store_true", help="only canonicalize and rasterize the KITTI frames")
    _add_rerun(p)
    p.set_defaults(func=_run_demo)


def _run_demo(args):
    from findernet.demo import run_demo

    run_demo(args.out, frames=args.frames, seed=args.seed, full=not args.frontend_only, rerun=args.rerun)


# Each entry adds one sub-command: fn(commands, experiment_commands, eval_commands).
COMMANDS = [
    _add_demo,
]


def register(commands, experiment, evaluate):
    for add in COMMANDS:
        add(commands, experiment, evaluate)
