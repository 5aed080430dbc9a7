"""``findernet dem``: one scan canonicalized and rasterized into its Digital Elevation Map."""

from __future__ import annotations

from pathlib import Path

from findernet.cli.options import METRES, integer
from findernet.config import MAX_DEM_SIZE


def register(commands, experiment, evaluate):
    p = commands.add_parser("dem", help="canonicalize one scan and write its Digital Elevation Map")
    p.add_argument("scan", type=Path, help="point-cloud file (.bin .pcd .ply .npy .npz .las .laz)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("dem.png"),
        help="PNG path, or an existing folder to write SCAN-NAME.png into; the raw heights go beside "
        "it as .npy (default dem.png)",
    )
    p.add_argument(
        "--size",
        type=integer(8, MAX_DEM_SIZE),
        default=500,
        help=f"cells per side, a multiple of 4 up to {MAX_DEM_SIZE} (default 500)",
    )
    p.add_argument("--resolution", type=METRES, default=0.1, help="metres per cell (default 0.1)")
    p.add_argument(
        "--height-reference",
        choices=["local", "plane"],
        default="local",
        help="heights above a local ground grid (robust to slopes) or above the fitted plane",
    )
    p.set_defaults(func=_run_dem, out_kind="any")


def _run_dem(args):
    from findernet.apps import dem
    from findernet.config import DEMConfig

    config = DEMConfig(size=args.size, resolution=args.resolution, height_reference=args.height_reference)
    print(dem.run(scan=args.scan, out=args.out, config=config).summary())
