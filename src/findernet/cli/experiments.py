"""``findernet experiment canonicalizer | dyt | bandwidth | multi-robot``: reruns of the paper's experiments."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from findernet.cli.options import (
    BITS,
    COUNT,
    METRES,
    NON_NEGATIVE,
    add_device,
    add_gravity,
    add_model,
    add_out,
    add_precision,
    add_rerank,
    add_screen,
    add_seed,
    add_sequence,
    add_submap,
    number,
    submap_config,
)
from findernet.errors import ConfigError


def register(commands, experiment, evaluate):
    _add_canonicalizer(experiment)
    _add_bandwidth(experiment)
    _add_multi_robot(experiment)
    _add_dyt(experiment)


def _add_canonicalizer(experiment):
    p = experiment.add_parser("canonicalizer", help="roll/pitch error of coarse vs fine ground alignment (seed 7.5.1)")
    add_sequence(p, help="KITTI-layout sequence folder")
    p.add_argument("--pairs", type=COUNT, default=100, help="pairs of scans < 4 m apart to rotate (default 100)")
    p.add_argument(
        "--max-deg", type=number(0, 90), default=60.0, help="roll/pitch drawn uniformly in +-this, 0-90 (default 60)"
    )
    add_seed(p)
    add_gravity(p)
    add_out(p, default=Path("canonicalizer"))
    p.set_defaults(func=_run_canonicalizer)


def _run_canonicalizer(args):
    from findernet.apps.experiments import run_canonicalizer

    result = run_canonicalizer(
        args.sequence, out=args.out, pairs=args.pairs, max_deg=args.max_deg, seed=args.seed, use_gravity=args.gravity
    )
    print(result.summary())


def _add_bandwidth(experiment):
    p = experiment.add_parser(
        "bandwidth",
        help="bytes per keyframe: raw cloud, range image, DEM, latent, latent on the wire (Table 6)",
        description="Seed 7.5.2 / Table 6 on your frames: mean bytes per keyframe of the raw cloud, a 64 x 1024 "
        "range image (uint16 cm + zstd-19), the DEM (uint8 0.1 m + zstd-19), the float32 latent and the wire "
        "message, with ratios to raw; plus P1 AP of the wire latent against the float latent for each "
        "quantization width, on --ap-sequence (default: --sequence, if it has revisits). Writes report.json "
        "and table.md.",
    )
    add_sequence(p, help="KITTI-layout folder whose scans are measured")
    p.add_argument("--scans", type=COUNT, default=100, help="scans measured from the start (default 100)")
    add_out(p)
    add_model(p)
    p.add_argument("--bits", type=BITS, default=8, help="wire quantization bits reported as latent_wire (default 8)")
    p.add_argument("--bits-sweep", default="8,6,4,3,2", help="other widths measured (default 8,6,4,3,2)")
    p.add_argument(
        "--budget",
        type=NON_NEGATIVE,
        default=2048,
        help="also report the widths rate control picks to fit this many bytes (default 2048)",
    )
    p.add_argument("--ap-sequence", type=Path, default=None, help="sequence with revisits for the P1 AP comparison")
    p.add_argument("--ap-stride", type=COUNT, default=1, help="use every K-th scan of the AP sequence (default 1)")
    p.add_argument("--ap-max-frames", type=COUNT, default=None, help="at most N scans of the AP sequence")
    p.add_argument("--exclusion", type=NON_NEGATIVE, default=50, help="P1 exclusion window in frames (default 50)")
    p.add_argument("--top-k", type=COUNT, default=5, help="descriptor candidates re-ranked per query (default 5)")
    p.set_defaults(func=_run_bandwidth)


def _run_bandwidth(args):
    from findernet.apps.experiments import run_bandwidth
    from findernet.eval.metrics import Exclusion
    from findernet.multirobot.keyframes import get_model

    try:
        sweep = [int(b) for b in args.bits_sweep.split(",") if b.strip()]
    except ValueError as exc:
        raise ConfigError(f"--bits-sweep must be comma-separated integers, got {args.bits_sweep!r}") from exc
    if not all(1 <= b <= 8 for b in sweep):
        raise ConfigError("quantization widths must lie in 1..8 bits")
    model = get_model(args.model, args.weights)
    result = run_bandwidth(
        args.sequence,
        model,
        out=args.out,
        weights=str(args.weights or f"shipped {args.model}"),
        scans=args.scans,
        bits=args.bits,
        bits_sweep=sweep,
        budget=args.budget,
        ap_sequence=args.ap_sequence,
        ap_stride=args.ap_stride,
        ap_max_frames=args.ap_max_frames,
        exclusion=Exclusion(frames=args.exclusion),
        top_k=args.top_k,
    )
    print(result.summary())


def _add_multi_robot(experiment):
    from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION

    p = experiment.add_parser(
        "multi-robot",
        help="inter-robot loop detection and closure: robot A's database, robot B's queries",
        description="Seed 7.5.3: every scan of both robots goes through the front-end and the wire format; "
        "each query of B is matched against all of A's keyframes (P1 AP, no exclusion), and loops are "
        "closed on the decoded DEMs (the DYT's yaw, no raw clouds). Both folders need poses in one shared "
        "world frame (e.g. 'findernet simulate --trajectory multi' writes robot_a/ and robot_b/). Writes "
        "report.json and summary.md.",
    )
    p.add_argument("--database", type=Path, required=True, help="robot A's sequence folder (the database)")
    p.add_argument("--queries", type=Path, required=True, help="robot B's sequence folder (the queries)")
    add_out(p)
    add_model(p)
    add_precision(p)
    p.add_argument("--bits", type=BITS, default=8, help="wire quantization bits, 1-8 (default 8)")
    p.add_argument(
        "--top-k",
        type=COUNT,
        default=None,
        help="candidates re-ranked per query, the best of --screen's screening (default "
        f"{INTER_ROBOT_DETECTION.top_k}, the inter-robot detector's)",
    )
    p.add_argument(
        "--verify",
        type=NON_NEGATIVE,
        default=None,
        help="best re-ranked candidates verified on their decoded DEMs (default "
        f"{INTER_ROBOT_DETECTION.verify}, as the agents' "
        "detector; 0 = the network's distance alone)",
    )
    add_rerank(p)
    add_screen(p)
    p.add_argument("--stride", type=COUNT, default=1, help="use every K-th scan of both robots (default 1)")
    p.add_argument("--max-frames", type=COUNT, default=None, help="at most N scans per robot (after --stride)")
    p.add_argument(
        "--no-dyt-prior", action="store_true", help="closure yaw found by the DEMs over the full circle, not the DYT's"
    )
    p.add_argument(
        "--distractors",
        nargs="+",
        type=Path,
        default=(),
        help="more sequence folders added to A's database as places B never visits (a larger map to search)",
    )
    add_submap(p, drift=True)
    p.set_defaults(func=_run_multi_robot)


def inter_robot_detection(args):
    """The inter-robot detector's settings, with whichever of --top-k, --screen, --screen-grid, --verify, --rerank
    and the thresholds were given."""
    from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION

    names = ("top_k", "screen", "screen_grid", "verify", "threshold", "verified_threshold", "rerank")
    given = {name: getattr(args, name, None) for name in names}
    return replace(INTER_ROBOT_DETECTION, **{name: value for name, value in given.items() if value is not None})


def _run_multi_robot(args):
    from findernet.apps.experiments import run_multi_robot
    from findernet.multirobot.keyframes import get_model

    model = get_model(args.model, args.weights, precision=args.precision)
    result = run_multi_robot(
        args.database,
        args.queries,
        model,
        out=args.out,
        weights=str(args.weights or f"shipped {args.model}"),
        bits=args.bits,
        detection=inter_robot_detection(args),
        stride=args.stride,
        max_frames=args.max_frames,
        dyt_prior=not args.no_dyt_prior,
        submap=submap_config(args),
        distractors=tuple(args.distractors),
    )
    print(result.summary())


def _add_dyt(experiment):
    p = experiment.add_parser("dyt", help="yaw error of every DYT variant on revisit pairs + known yaws (seed 7.5.1)")
    add_sequence(p, help="KITTI-layout sequence folder with poses")
    p.add_argument("--pairs", type=COUNT, default=100, help="scan pairs < 4 m apart (default 100)")
    p.add_argument(
        "--synthetic",
        type=NON_NEGATIVE,
        default=20,
        help="scans turned by a known yaw (0, 45, 90, 135, 180, 270 deg, then random; default 20)",
    )
    add_model(p)
    p.add_argument(
        "--exclusion", type=NON_NEGATIVE, default=50, help="revisits are > this many frames apart (default 50)"
    )
    p.add_argument("--max-distance", type=METRES, default=4.0, help="pair distance limit in metres (default 4)")
    add_seed(p)
    add_device(p)
    add_out(p, default=Path("dyt"))
    p.set_defaults(func=_run_dyt)


def _run_dyt(args):
    from findernet.apps.experiments import run_dyt

    result = run_dyt(
        args.sequence,
        out=args.out,
        model=args.model,
        weights=args.weights,
        pairs=args.pairs,
        synthetic=args.synthetic,
        max_distance=args.max_distance,
        exclusion=args.exclusion,
        seed=args.seed,
        device=args.device,
    )
    print(result.summary())
