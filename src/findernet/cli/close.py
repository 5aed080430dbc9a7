"""``findernet close``: the 6-DOF relative pose of two scans of the same place."""

from __future__ import annotations

import argparse
from pathlib import Path

from findernet.cli.evaluate import add_closure_model, closure_model_and_grid
from findernet.cli.options import add_rerun


def register(commands, experiment, evaluate):
    p = commands.add_parser(
        "close",
        help="6-DOF relative pose of two scans of the same place (DEM registration + GICP)",
        description="Canonicalize both scans, register their DEMs (yaw, x, y) and compose the SE(3) pose "
        "T_ab that maps points of SCAN_B into SCAN_A's sensor frame; optionally refine it with GICP. Prints "
        "the pose and its verification score; writes registration.png (seed Fig. 8: query orange, retrieved "
        "blue) and report.json to --out.",
    )
    p.add_argument("scan_a", type=Path, help="query scan (.bin .pcd .ply .npy .npz .las .laz)")
    p.add_argument("scan_b", type=Path, help="retrieved scan of the same place")
    p.add_argument("--out", type=Path, default=Path("close-out"), help="output folder (default close-out)")
    p.add_argument(
        "--icp",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="refine the DEM pose with GICP on the raw clouds (default on; --no-icp: DEM only)",
    )
    add_closure_model(p)
    add_rerun(p)
    p.set_defaults(func=_run_close)


def _run_close(args):
    from findernet.apps import close
    from findernet.closure import ClosureConfig

    model, grid = closure_model_and_grid(args)
    result = close.run(
        scan_a=args.scan_a,
        scan_b=args.scan_b,
        out=args.out,
        model=model,
        model_name=args.model,
        grid=grid,
        config=ClosureConfig(icp=args.icp),
        rerun=args.rerun,
    )
    print(result.summary())
