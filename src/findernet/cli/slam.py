"""``findernet slam``: odometry and FinderNet loop closures on an iSAM2 pose graph, over a sequence or a bag."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from findernet.cli.options import (
    METRES,
    add_config_options,
    add_device,
    add_gravity,
    add_imu_options,
    add_model,
    add_out,
    add_precision,
    add_rerun,
    add_seed,
    add_sequence,
    config_from_options,
    imu_rotation,
    number,
    parse_drift,
)
from findernet.odometry import KissOdometryConfig
from findernet.slam import ODOMETRY_KINDS, SlamConfig

SLAM_OPTIONS = {
    "keyframe_distance": "metres between keyframes (default 2)",
    "loop_radius": "candidate search radius in metres right after a loop (default 15)",
    "loop_radius_growth": "metres of search radius per metre travelled since the last accepted loop (default 0.1)",
    "loop_radius_max": "largest search radius in metres (default 100)",
}
KISS_OPTIONS = {
    "max_range": "KISS-ICP max range in metres (default 100)",
    "voxel_size": "KISS-ICP voxel size (default max-range / 100)",
}


def parse_odometry(text: str):
    """kiss | poses | an existing trajectory file (a missing file is an error here, before any work)."""
    if text in ODOMETRY_KINDS:
        return text
    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(
            f"expected kiss, poses or an existing KITTI / TUM trajectory file, got {text!r}"
        )
    return Path(text)


def register(commands, experiment, evaluate):
    p = commands.add_parser(
        "slam",
        help="LiDAR SLAM: KISS-ICP odometry + FinderNet loop closures on a GTSAM iSAM2 pose graph",
        description="Odometry (KISS-ICP, or your own: a trajectory file with --odometry FILE, a bag's topic with "
        "--odometry-topic), keyframes, FinderNet "
        "loop candidates within 15 m of the current estimate (growing with the distance since the last loop, "
        "plus the best by global descriptor), "
        "closure, robust loop factors and iSAM2. Writes optimized/odometry trajectories (KITTI and TUM), "
        "pose_graph.g2o, loops.csv, report.json and trajectory.png to --out.",
    )
    source = p.add_mutually_exclusive_group(required=True)
    add_sequence(source, required=False)
    source.add_argument("--bag", type=Path, help="ROS1 .bag, or ROS2 bag folder / .mcap / .db3, of PointCloud2")
    p.add_argument("--topic", default="/points", help="PointCloud2 topic of --bag (default /points)")
    p.add_argument(
        "--odometry-topic",
        default=None,
        metavar="TOPIC",
        help="needs --bag: your odometry from this nav_msgs/Odometry (pose.pose) or "
        "geometry_msgs/PoseStamped (pose) topic of the same bag, interpolated at each scan's stamp; loops "
        "are closed on it as with --odometry FILE (docs/odometry.md)",
    )
    add_imu_options(p)
    add_out(p, default=Path("slam-out"))
    p.add_argument(
        "--odometry",
        type=parse_odometry,
        default=None,
        metavar="{kiss,poses,FILE}",
        help="kiss: KISS-ICP on the scans (default); poses: ground truth with --drift injected "
        "(controlled tests); FILE: your own odometry as a KITTI (12 numbers per line) or TUM "
        "(t x y z qx qy qz qw) trajectory, one pose per scan or, TUM, interpolated at times.txt or a bag's "
        "stamps (docs/odometry.md)",
    )
    p.add_argument(
        "--drift",
        type=parse_drift,
        default=0.01,
        help="drift injected by --odometry poses, a fraction or a percentage (default 0.01 = 1%%)",
    )
    p.add_argument(
        "--loops",
        choices=["findernet", "ground-truth", "none"],
        default="findernet",
        help="loop source: FinderNet with the shipped weights (default), an oracle from the ground "
        "truth, or none (odometry only)",
    )
    add_model(p)
    add_precision(p)
    add_gravity(p)
    add_device(p)
    p.add_argument(
        "--threshold",
        type=number(),
        default=None,
        help="place-distance threshold of a loop (default: the detector's calibrated one)",
    )
    p.add_argument(
        "--closure-dem",
        choices=["raw", "decoded"],
        default="raw",
        help="close loops on the rasterized DEMs or on the autoencoder's decoded ones (seed 7.5.3)",
    )
    p.add_argument(
        "--yaw-search",
        action="store_true",
        help="closure searches every yaw (Fourier-Mellin) instead of a window around DYT's estimate",
    )
    p.add_argument(
        "--kernel",
        choices=["cauchy", "dcs", "none"],
        default="cauchy",
        help="robust kernel of loop factors (default cauchy)",
    )
    add_config_options(
        p,
        SlamConfig,
        SLAM_OPTIONS,
        types={
            "keyframe_distance": METRES,
            "loop_radius": METRES,
            "loop_radius_growth": number(low=0.0),
            "loop_radius_max": METRES,
        },
    )
    add_config_options(p, KissOdometryConfig, KISS_OPTIONS, types={"max_range": METRES, "voxel_size": METRES})
    p.add_argument(
        "--max-speed",
        type=number(positive=True),
        default=40.0,
        help="odometry health: a step faster than this (m/s) is suspect (default 40)",
    )
    p.add_argument(
        "--max-residual",
        type=METRES,
        default=1.5,
        help="odometry health: KISS-ICP median registration residual (m) above which a step is suspect (default 1.5)",
    )
    p.add_argument("--max-frames", type=int, default=None, help="only the first N scans")
    add_seed(p, help="seed of the injected drift and oracle noise")
    p.add_argument(
        "--skip-invalid",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="a scan that cannot be read is posed by the odometry's prediction alone and listed in "
        "report.json (default); --no-skip-invalid stops there, writing the outputs so far",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_rerun(p)
    p.set_defaults(func=_run_slam)


def _run_slam(args):
    from findernet.apps import slam
    from findernet.errors import ConfigError
    from findernet.models import load_model
    from findernet.odometry import OdometryHealthConfig
    from findernet.slam import open_source

    if args.odometry_topic is not None and args.bag is None:
        raise ConfigError("--odometry-topic needs --bag: the odometry is read from the scans' bag")
    if args.odometry_topic is not None and args.odometry is not None:
        raise ConfigError("--odometry-topic and --odometry both give the odometry: choose one")
    if args.imu_topic is not None and args.bag is None:
        raise ConfigError("--imu-topic needs --bag: the IMU is read from the scans' bag (a folder has gravity.txt)")
    if args.imu_topic is not None and not args.gravity:
        raise ConfigError("--imu-topic and --no-gravity: levelling by the IMU is what --imu-topic asks for")
    source = open_source(
        sequence=args.sequence,
        bag=args.bag,
        topic=args.topic,
        max_frames=args.max_frames,
        imu_topic=args.imu_topic,
        imu_source=args.imu_gravity,
        imu_to_lidar=imu_rotation(args),
    )
    model = (
        load_model(args.model, device=args.device, weights=args.weights, precision=args.precision)
        if args.loops == "findernet"
        else None
    )
    result = slam.run(
        source=source,
        out=args.out,
        model=model,
        model_name=args.model,
        odometry=args.odometry or "kiss",
        drift=args.drift,
        loops=args.loops,
        config=config_from_options(
            SlamConfig, args, SLAM_OPTIONS, kernel=args.kernel, distance_threshold=args.threshold
        ),
        seed=args.seed,
        closure_dem=args.closure_dem,
        dyt_yaw=not args.yaw_search,
        kiss_config=config_from_options(KissOdometryConfig, args, KISS_OPTIONS),
        health=OdometryHealthConfig(max_speed_mps=args.max_speed, max_residual_m=args.max_residual),
        progress=not args.quiet,
        skip_invalid=args.skip_invalid,
        odometry_topic=args.odometry_topic,
        rerun=args.rerun,
        use_gravity=args.gravity,
    )
    for warning in result.warnings:
        print(warning, file=sys.stderr)
    print(result.summary())
