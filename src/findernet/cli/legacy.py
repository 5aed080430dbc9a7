"""Commands not yet moved into their own module of findernet.cli (each is moved whole)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from findernet.cli.options import (
    BITS,
    COUNT,
    METRES,
    NON_NEGATIVE,
    SECONDS,
    add_model,
    add_rerun,
    add_submap,
    float_list,
    integer,
    number,
    submap_config,
)
from findernet.config import MAX_DEM_SIZE
from findernet.errors import FinderNetError

_add_rerun = add_rerun
_add_model_options = add_model
_add_submap_options = add_submap
_submap_config = submap_config
_float_list = float_list


def _add_dem(commands, experiment, evaluate):
    p = commands.add_parser("dem", help="canonicalise one scan and write its Digital Elevation Map")
    p.add_argument("scan", type=Path, help="point-cloud file (.bin .pcd .ply .npy .npz .las .laz)")
    p.add_argument("--out", type=Path, default=Path("dem.png"),
                   help="PNG path, or an existing folder to write SCAN-NAME.png into; the raw heights go beside "
                   "it as .npy (default dem.png)")
    p.add_argument("--size", type=integer(8, MAX_DEM_SIZE), default=500,
                   help=f"cells per side, a multiple of 4 up to {MAX_DEM_SIZE} (default 500)")
    p.add_argument("--resolution", type=METRES, default=0.1, help="metres per cell (default 0.1)")
    p.add_argument("--height-reference", choices=["local", "plane"], default="local",
                   help="heights above a local ground grid (robust to slopes) or above the fitted plane")
    p.set_defaults(func=_run_dem, out_kind="any")


def _run_dem(args):
    from findernet.config import DEMConfig
    from findernet.dem import dem_from_points, save_dem_png
    from findernet.errors import ConfigError
    from findernet.io import read_scan

    out = args.out / f"{args.scan.stem}.png" if args.out.is_dir() else args.out
    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out {args.out}: give a .png path or an existing folder")
    points = read_scan(args.scan)
    canonical, dem = dem_from_points(points, DEMConfig(size=args.size, resolution=args.resolution,
                                                       height_reference=args.height_reference))
    save_dem_png(dem, out)
    print(f"{args.scan}: {len(points)} points, roll {canonical.roll_deg:+.2f} deg, "
          f"pitch {canonical.pitch_deg:+.2f} deg, sensor {canonical.sensor_height:.2f} m above ground, "
          f"{dem.occupancy:.1%} cells occupied")
    print(f"wrote {out} and {out.with_suffix('.npy')}")


def _add_demo(commands, experiment, evaluate):
    p = commands.add_parser("demo", help="run findernet end to end on bundled data (no network needed)")
    p.add_argument("--out", type=Path, default=Path("findernet-demo"), help="output folder (default findernet-demo/)")
    p.add_argument("--frames", type=COUNT, default=600, help="scans in the simulated town drive (default 600)")
    p.add_argument("--seed", type=int, default=3, help="seed of the simulated world and drive (default 3)")
    p.add_argument("--frontend-only", action="store_true", help="only canonicalise and rasterise the KITTI frames")
    _add_rerun(p)
    p.set_defaults(func=_run_demo)


def _run_demo(args):
    from findernet.demo import run_demo

    run_demo(args.out, frames=args.frames, seed=args.seed, full=not args.frontend_only, rerun=args.rerun)


def _add_canonicalizer(commands, experiment, evaluate):
    p = experiment.add_parser("canonicalizer", help="roll/pitch error of coarse vs fine ground alignment (seed 7.5.1)")
    p.add_argument("--sequence", type=Path, required=True, help="KITTI-layout sequence folder")
    p.add_argument("--pairs", type=COUNT, default=100, help="pairs of scans < 4 m apart to rotate (default 100)")
    p.add_argument("--max-deg", type=number(0, 90), default=60.0,
                   help="roll/pitch drawn uniformly in +-this, 0-90 (default 60)")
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


def _add_detection_arguments(p):
    """Flags shared by 'eval detection' and 'experiment six-dof'."""
    p.add_argument("--sequence", type=Path, required=True, help="KITTI-layout sequence folder with poses")
    p.add_argument("--methods", default="findernet,scancontext,scancontext-levelled,m2dp",
                   help="comma-separated methods: findernet, findernet-network (without the DEM verification), "
                   "scancontext (as its authors' released code: mean-height ring key, sector-key shift window), "
                   "scancontext-paper (occupancy ring key, every shift), scancontext-levelled, m2dp")
    p.add_argument("--exclusion", type=NON_NEGATIVE, default=50,
                   help="a query may not match scans within this many frames of it (default 50)")
    p.add_argument("--exclusion-seconds", type=SECONDS, default=None,
                   help="exclude by time instead (e.g. 30; needs times.txt)")
    p.add_argument("--past-only", action="store_true", help="match only earlier scans (online SLAM setting)")
    p.add_argument("--stride", type=COUNT, default=1, help="use every K-th scan (default 1)")
    p.add_argument("--max-frames", type=COUNT, default=None, help="use at most N scans (after --stride)")
    p.add_argument("--candidates", type=COUNT, default=10,
                   help="candidates pre-selected per query by ring key / global descriptor (default 10)")
    _add_model_options(p)
    p.add_argument("--device", default="cpu", help="torch device for FinderNet (default cpu)")
    p.add_argument("--p2-max-pairs", type=NON_NEGATIVE, default=5_000_000,
                   help="compute a baseline's P2 (full distance matrix) only up to this many pairs")
    p.add_argument("--p2-max-model-pairs", type=NON_NEGATIVE, default=20000,
                   help="compute FinderNet's P2 (all pairs, one network pass each) only up to this many pairs")
    p.add_argument("--out", type=Path, required=True, help="output folder for report.json and the plot")


def _detection_setup(args):
    from findernet.eval.methods import MethodOptions
    from findernet.eval.metrics import Exclusion

    exclusion = Exclusion(frames=args.exclusion, seconds=args.exclusion_seconds, past_only=args.past_only)
    options = MethodOptions(config=args.model, weights=args.weights, device=args.device,
                            candidates=args.candidates, max_p2_pairs=args.p2_max_pairs,
                            max_p2_model_pairs=args.p2_max_model_pairs)
    return exclusion, options


def _print_detection_table(report, metrics=("ap_p1", "max_f1_p1", "recall_at_1", "ap_p2", "max_f1_logg3d")):
    def cell(value):
        if isinstance(value, list):
            return " ".join(cell(v) for v in value)
        return "  n/a" if value is None else f"{value:.3f}"

    print(f"{report['n_queries']} queries, {report['n_revisits']} with a revisit < 4 m "
          f"({report['protocol']['exclusion']})")
    for name, values in report["methods"].items():
        print(f"  {name:22s} " + "  ".join(f"{m} {cell(values[m])}" for m in metrics))


def _add_eval_detection(commands, experiment, evaluate):
    p = evaluate.add_parser("detection", help="loop detection: P1, P2, LoGG3D-Net variant, Recall@1 (SPEC 3)")
    _add_detection_arguments(p)
    p.set_defaults(func=_run_eval_detection)


def _run_eval_detection(args):
    from findernet.eval.detection import evaluate_detection

    exclusion, options = _detection_setup(args)
    report = evaluate_detection(args.sequence, args.methods, exclusion, args.stride, args.max_frames, options,
                                args.out)
    _print_detection_table(report)
    print(f"wrote {args.out}/report.json and {args.out}/pr_curves.png")


def _add_six_dof(commands, experiment, evaluate):
    p = experiment.add_parser("six-dof", help="detection under random roll/pitch (+-L) and yaw (seed 7.6, Fig 11)")
    _add_detection_arguments(p)
    p.add_argument("--levels", default="0,10,20,30,40,50,60", help="roll/pitch levels L in degrees")
    p.add_argument("--seed", type=int, default=0, help="seed of the rotations (the same for every method)")
    p.set_defaults(func=_run_six_dof)


def _run_six_dof(args):
    from findernet.eval.six_dof import run_six_dof

    exclusion, options = _detection_setup(args)
    report = run_six_dof(args.sequence, args.levels, args.methods, exclusion, args.stride, args.max_frames,
                         args.seed, options, args.out)
    print(f"levels {report['levels']}")
    _print_detection_table(report, metrics=("ap_p1",))
    print(f"wrote {args.out}/report.json and {args.out}/six_dof.png")


# Each entry adds one sub-command: fn(commands, experiment_commands, eval_commands).
def _parse_drift(text: str) -> float:
    """A drift fraction: 0.01 or 1%."""
    value = float(text[:-1]) / 100.0 if text.endswith("%") else float(text)
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"drift must be a fraction in [0, 1) such as 0.01 or 1%, got {text!r}")
    return value


def _add_slam(commands, experiment, evaluate):
    p = commands.add_parser(
        "slam", help="LiDAR SLAM: KISS-ICP odometry + FinderNet loop closures on a GTSAM iSAM2 pose graph",
        description="Odometry (KISS-ICP, or your own: a trajectory file with --odometry FILE, a bag's topic with "
        "--odometry-topic), keyframes, FinderNet "
        "loop candidates within 15 m of the current estimate (growing with the distance since the last loop, "
        "plus the best by global descriptor), "
        "closure, robust loop factors and iSAM2. Writes optimized/odometry trajectories (KITTI and TUM), "
        "pose_graph.g2o, loops.csv, report.json and trajectory.png to --out.")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--sequence", type=Path, help="KITTI-layout sequence folder (SPEC section 2)")
    source.add_argument("--bag", type=Path, help="ROS1 .bag, or ROS2 bag folder / .mcap / .db3, of PointCloud2")
    p.add_argument("--topic", default="/points", help="PointCloud2 topic of --bag (default /points)")
    p.add_argument("--odometry-topic", default=None, metavar="TOPIC",
                   help="needs --bag: your odometry from this nav_msgs/Odometry (pose.pose) or "
                   "geometry_msgs/PoseStamped (pose) topic of the same bag, interpolated at each scan's stamp; loops "
                   "are closed on it as with --odometry FILE (docs/odometry.md)")
    p.add_argument("--out", type=Path, default=Path("slam-out"), help="output folder (default slam-out)")
    def odometry(text: str):
        """kiss | poses | an existing trajectory file (a missing file is an error here, before any work)."""
        from findernet.slam import ODOMETRY_KINDS

        if text in ODOMETRY_KINDS:
            return text
        if not Path(text).is_file():
            raise argparse.ArgumentTypeError(f"expected kiss, poses or an existing KITTI / TUM trajectory file, "
                                             f"got {text!r}")
        return Path(text)

    p.add_argument("--odometry", type=odometry, default=None, metavar="{kiss,poses,FILE}",
                   help="kiss: KISS-ICP on the scans (default); poses: ground truth with --drift injected "
                   "(controlled tests); FILE: your own odometry as a KITTI (12 numbers per line) or TUM "
                   "(t x y z qx qy qz qw) trajectory, one pose per scan or, TUM, interpolated at times.txt or a bag's "
                   "stamps (docs/odometry.md)")
    p.add_argument("--drift", type=_parse_drift, default=0.01,
                   help="drift injected by --odometry poses, a fraction or a percentage (default 0.01 = 1%%)")
    p.add_argument("--loops", choices=["findernet", "ground-truth", "none"], default="findernet",
                   help="loop source: FinderNet with the shipped weights (default), an oracle from the ground "
                   "truth, or none (odometry only)")
    p.add_argument("--model", choices=["cpu", "paper"], default="cpu",
                   help="model configuration with shipped weights (default cpu)")
    p.add_argument("--device", default="cpu", help="torch device for the model (default cpu)")
    p.add_argument("--threshold", type=number(), default=None,
                   help="place-distance threshold of a loop (default: the detector's calibrated one)")
    p.add_argument("--closure-dem", choices=["raw", "decoded"], default="raw",
                   help="close loops on the rasterised DEMs or on the autoencoder's decoded ones (seed 7.5.3)")
    p.add_argument("--yaw-search", action="store_true",
                   help="closure searches every yaw (Fourier-Mellin) instead of a window around DYT's estimate")
    p.add_argument("--kernel", choices=["cauchy", "dcs", "none"], default="cauchy",
                   help="robust kernel of loop factors (default cauchy)")
    p.add_argument("--keyframe-distance", type=METRES, default=2.0, help="metres between keyframes (default 2)")
    p.add_argument("--loop-radius", type=METRES, default=15.0,
                   help="candidate search radius in metres right after a loop (default 15)")
    p.add_argument("--loop-radius-growth", type=number(low=0.0), default=0.1,
                   help="metres of search radius per metre travelled since the last accepted loop (default 0.1)")
    p.add_argument("--loop-radius-max", type=METRES, default=100.0,
                   help="largest search radius in metres (default 100)")
    p.add_argument("--max-range", type=METRES, default=100.0, help="KISS-ICP max range in metres (default 100)")
    p.add_argument("--voxel-size", type=METRES, default=None, help="KISS-ICP voxel size (default max-range / 100)")
    p.add_argument("--max-speed", type=number(positive=True), default=40.0,
                   help="odometry health: a step faster than this (m/s) is suspect (default 40)")
    p.add_argument("--max-residual", type=METRES, default=1.5,
                   help="odometry health: KISS-ICP median registration residual (m) above which a step is suspect "
                   "(default 1.5)")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N scans")
    p.add_argument("--seed", type=int, default=0, help="seed of the injected drift and oracle noise")
    p.add_argument("--skip-invalid", action=argparse.BooleanOptionalAction, default=True,
                   help="a scan that cannot be read is posed by the odometry's prediction alone and listed in "
                   "report.json (default); --no-skip-invalid stops there, writing the outputs so far")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_rerun(p)
    p.set_defaults(func=_run_slam)


def _run_slam(args):
    from findernet.errors import ConfigError
    from findernet.odometry import KissOdometryConfig, OdometryHealthConfig
    from findernet.slam import SlamConfig, open_source, slam

    if args.odometry_topic is not None and args.bag is None:
        raise ConfigError("--odometry-topic needs --bag: the odometry is read from the scans' bag")
    if args.odometry_topic is not None and args.odometry is not None:
        raise ConfigError("--odometry-topic and --odometry both give the odometry: choose one")
    source = open_source(sequence=args.sequence, bag=args.bag, topic=args.topic, max_frames=args.max_frames)
    config = SlamConfig(keyframe_distance=args.keyframe_distance, loop_radius=args.loop_radius,
                        loop_radius_growth=args.loop_radius_growth, loop_radius_max=args.loop_radius_max,
                        kernel=args.kernel, distance_threshold=args.threshold)
    kiss = KissOdometryConfig(max_range=args.max_range, voxel_size=args.voxel_size)
    health = OdometryHealthConfig(max_speed_mps=args.max_speed, max_residual_m=args.max_residual)
    result, report = slam(source, args.out, odometry=args.odometry or "kiss", drift=args.drift, loops=args.loops,
                     config=config, model=args.model, device=args.device, seed=args.seed, closure_dem=args.closure_dem,
                     dyt_yaw=not args.yaw_search, kiss_config=kiss, health=health, progress=not args.quiet,
                     skip_invalid=args.skip_invalid, odometry_topic=args.odometry_topic)
    for scan in report["skipped"]["scans"]:
        print(f"findernet: warning: scan {scan['frame']} skipped: {scan['reason']}", file=sys.stderr)
    odometry_health = report["odometry_health"]
    for segment in odometry_health["suspect_segments"]:
        print(f"findernet: warning: odometry suspect at frames {segment['first_frame']}-{segment['last_frame']} "
              f"({', '.join(segment['reasons'])}; largest step {segment['max_step_m']:.2f} m): the trajectory there "
              "may have diverged", file=sys.stderr)
    odometry_file = report["config"]["odometry_file"]
    if odometry_file is not None and args.odometry_topic is not None:
        print(f"odometry {odometry_file['topic']} of {odometry_file['path']} ({odometry_file['message_type']}, "
              f"{odometry_file['poses_in_file']} poses, by-timestamp); corrected trajectory: "
              f"{args.out}/{odometry_file['optimized']}")
    elif odometry_file is not None:
        print(f"odometry {odometry_file['path']} ({odometry_file['format'].upper()}, {odometry_file['matching']}); "
              f"corrected trajectory in its format: {args.out}/{odometry_file['optimized']}")
    print(f"{source.name}: {report['frames']} scans, {report['keyframes']} keyframes, "
          f"{report['loops_accepted']} loops accepted ({sum(report['loops_rejected'].values())} rejected)")
    print(f"odometry health {odometry_health['status']}: {len(odometry_health['suspect_segments'])} suspect "
          f"segments, {odometry_health['n_suspect_steps']} suspect steps")
    if report["ate_odometry_m"] is not None:
        print(f"ATE odometry {report['ate_odometry_m']:.3f} m -> optimized {report['ate_optimized_m']:.3f} m "
              f"({report['ate_reduction']:.1%} lower); loops correct {report['loops_correct']}"
              f"/{report['loops_accepted']}")
    search = report["loop_search"]
    print(f"loop search radius up to {search['max_radius_m'] or args.loop_radius:.0f} m; accepted loops by candidate "
          f"source: {search['accepted_by_source']}")
    print(f"back-end {report['backend_ms']['mean']:.1f} ms per keyframe (p95 {report['backend_ms']['p95']:.1f}); "
          f"wrote {args.out}/")
    if args.rerun:
        from findernet.viewer import log_slam

        print(f"wrote {log_slam(result, args.rerun, source.scans())}")


def _add_simulate(commands, experiment, evaluate):
    p = commands.add_parser(
        "simulate", help="simulate a LiDAR sequence (KITTI layout + world.json) in a procedural world",
        description="Ray-cast a seeded procedural world and write SEQ/velodyne/*.bin, poses.txt, calib.txt, "
        "times.txt and world.json (every parameter and the seed). Same seed -> byte-identical output.")
    p.add_argument("--world", default="town", help="town | suburb | park | forest (default town)")
    p.add_argument("--sensor", default=None,
                   help="hdl64 | hdl32 | vlp16 | os0-128 | os1-64 | livox (70 deg forward cone, non-repetitive "
                   "rosette) (default: hdl64, hard preset: vlp16, drones only: os0-128)")
    p.add_argument("--trajectory", default="loop",
                   help="loop (car on the street grid, revisits same/opposite direction and at 90 deg), "
                   "kitti:NN or kitti:PATH (a car on a KITTI ground-truth path), drone (6-DOF flight), "
                   "multi (2-3 robots, one folder each)")
    p.add_argument("--frames", type=COUNT, default=1000, help="scans per robot (default 1000; kitti: at most the "
                   "pose file's length / stride)")
    p.add_argument("--seed", type=int, default=0, help="fixes the world, the route and all noise (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output sequence folder SEQ")
    p.add_argument("--preset", default="default", help="default | hard (look-alike houses, dense vegetation, "
                   "scene change, other-lane revisits, VLP-16)")
    p.add_argument("--workers", type=COUNT, default=2, help="ray-casting processes (default 2)")
    p.add_argument("--stride", type=COUNT, default=1, help="kitti trajectories: use every STRIDE-th pose")
    p.add_argument("--kitti-poses", type=Path, default=None, help="folder holding KITTI poses NN.txt")
    p.add_argument("--robots", type=integer(2, 3), default=3, help="multi: number of robots, 2 or 3 (default 3)")
    p.add_argument("--platforms", default=None, help="multi: one of car | drone per robot, comma-separated "
                   "(default car,car,drone); later robots of robot_a's kind share part of its route")
    p.add_argument("--drone-altitude", default=None, metavar="MIN,MAX",
                   help="drone altitude range above the terrain in metres (default 2,30)")
    p.add_argument("--drone-tilt", type=number(0, 90), default=None, metavar="DEG",
                   help="drone maximum roll and pitch in degrees (default 60)")
    p.add_argument("--blocks", type=COUNT, default=None, help="street-grid blocks per side (default 4; fewer = "
                   "smaller, faster world)")
    p.add_argument("--motion-distortion", action="store_true", help="fire each column from the pose along "
                   "the sweep (uncorrected rolling-shutter scans); off by default")
    p.add_argument("--terrain", default=None, help="rolling (default) | flat | hilly (~9 m relief, ~10 %% grades)")
    p.add_argument("--voxel", type=number(low=0.0), default=0.0, metavar="M",
                   help="write every scan voxel-downsampled to one point per M-metre voxel (sparse keyframe-like "
                   "clouds; default 0 = every point)")
    p.set_defaults(func=_run_simulate)


def _run_simulate(args):
    from findernet.sim import simulate_sequence

    trajectory_options = {}
    if args.drone_altitude:
        trajectory_options["altitude"] = tuple(_float_list(args.drone_altitude, "--drone-altitude", count=2))
    if args.drone_tilt is not None:
        trajectory_options["max_tilt_deg"] = args.drone_tilt
    platforms = tuple(p.strip() for p in args.platforms.split(",")) if args.platforms else None
    out = simulate_sequence(args.out, world=args.world, sensor=args.sensor, trajectory=args.trajectory,
                            frames=args.frames, seed=args.seed, workers=args.workers, preset=args.preset,
                            sensor_options={"motion_distortion": True} if args.motion_distortion else None,
                            world_options={"blocks": args.blocks} if args.blocks else None,
                            trajectory_options=trajectory_options or None, kitti_poses=args.kitti_poses,
                            stride=args.stride, robots=args.robots, platforms=platforms, progress=True,
                            voxel=args.voxel, terrain=args.terrain)
    print(f"wrote {out} (world.json holds every parameter)")


def _add_closure_model_arguments(p):
    p.add_argument("--model", choices=["none", "cpu", "paper"], default="none",
                   help="none (default): register the raw DEMs, yaw by Fourier-Mellin; cpu | paper: the shipped "
                   "weights, DYT yaw prior and the autoencoder's decoded DEMs (seed 7.5.3)")
    p.add_argument("--weights", type=Path, default=None, help="safetensors weights instead of the shipped ones")
    p.add_argument("--grid", choices=["cpu", "paper"], default="cpu",
                   help="DEM grid without a model: cpu = 200 x 200 at 0.25 m (default), paper = 500 x 500 at 0.1 m")
    p.add_argument("--device", default="cpu", help="torch device of the model (default cpu)")


def _closure_model_and_grid(args):
    from findernet.models import ModelConfig, load_model

    if args.model == "none":
        return None, ModelConfig.named(args.grid).dem
    model = load_model(args.model, device=args.device, weights=args.weights)
    return model, model.config.dem


def _add_close(commands, experiment, evaluate):
    p = commands.add_parser(
        "close", help="6-DOF relative pose of two scans of the same place (DEM registration + GICP)",
        description="Canonicalise both scans, register their DEMs (yaw, x, y) and compose the SE(3) pose "
        "T_ab that maps points of SCAN_B into SCAN_A's sensor frame; optionally refine it with GICP. Prints "
        "the pose and its verification score; writes registration.png (seed Fig. 8: query orange, retrieved "
        "blue) and report.json to --out.")
    p.add_argument("scan_a", type=Path, help="query scan (.bin .pcd .ply .npy .npz .las .laz)")
    p.add_argument("scan_b", type=Path, help="retrieved scan of the same place")
    p.add_argument("--out", type=Path, default=Path("close-out"), help="output folder (default close-out)")
    p.add_argument("--icp", action=argparse.BooleanOptionalAction, default=True,
                   help="refine the DEM pose with GICP on the raw clouds (default on; --no-icp: DEM only)")
    _add_closure_model_arguments(p)
    _add_rerun(p)
    p.set_defaults(func=_run_close)


def _run_close(args):
    import json

    import numpy as np

    from findernet.apps.close import plot_registration
    from findernet.closure import ClosureConfig, close_inputs, prepare_scan
    from findernet.io import read_scan

    model, grid = _closure_model_and_grid(args)
    config = ClosureConfig(icp=args.icp)
    points_a, points_b = read_scan(args.scan_a), read_scan(args.scan_b)
    a = prepare_scan(points_a, model, config, grid, name=str(args.scan_a))
    b = prepare_scan(points_b, model, config, grid, name=str(args.scan_b))
    closure = close_inputs(a, b, model, config)
    x, y, z, roll, pitch, yaw = closure.xyzrpy
    with np.printoptions(precision=6, suppress=True):
        print(f"T_ab (maps {args.scan_b.name} points into {args.scan_a.name}'s sensor frame):\n{closure.T}")
    print(f"x {x:+.3f} m  y {y:+.3f} m  z {z:+.3f} m  roll {roll:+.2f} deg  pitch {pitch:+.2f} deg  "
          f"yaw {yaw:+.2f} deg")
    print(f"stage {closure.stage}: fitness {closure.fitness:.3f} -> {'ACCEPTED' if closure.accepted else 'REJECTED'}"
          f" (DEM structure agreement {closure.dem_fitness:.3f}, correlation peak {closure.peak:.3f}, "
          f"peak-to-sidelobe {closure.psr:.1f})")
    args.out.mkdir(parents=True, exist_ok=True)
    figure = plot_registration(points_a, points_b, closure.T, args.out / "registration.png",
                               f"{args.scan_a.name} (orange) + {args.scan_b.name} (blue), {closure.stage}, "
                               f"fitness {closure.fitness:.2f}")
    from findernet.runtime import __version__

    report = {"sequence": None, "scans": [str(args.scan_a), str(args.scan_b)],
              "config": {"closure": config.to_dict(), "dem": grid.to_dict(), "model": args.model},
              "findernet_version": __version__, **closure.to_dict()}
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {figure} and {args.out / 'report.json'}")
    if args.rerun:
        from findernet.viewer import log_closure

        print(f"wrote {log_closure(points_a, points_b, closure, args.rerun, a.heights, b.heights)}")


def _add_eval_closure(commands, experiment, evaluate):
    p = evaluate.add_parser(
        "closure", help="closure accuracy on every ground-truth loop pair < 4 m of a sequence",
        description="For all pairs closer than --max-distance outside the exclusion window: relative pose by "
        "DEM registration alone and after GICP, against the ground truth. Success = translation < 2 m and "
        "rotation < 5 deg; mean errors over successful and over all pairs; results per revisit heading "
        "(same, orthogonal, opposite). Writes report.json, pairs.json and closure_errors.png to --out.")
    p.add_argument("--sequence", type=Path, required=True, help="KITTI-layout sequence folder with poses")
    p.add_argument("--out", type=Path, default=Path("closure-eval"), help="output folder (default closure-eval)")
    p.add_argument("--max-pairs", type=COUNT, default=None, help="evaluate at most N pairs (seeded uniform draw)")
    p.add_argument("--max-distance", type=METRES, default=4.0, help="loop pairs closer than this, m (default 4)")
    p.add_argument("--exclusion", type=NON_NEGATIVE, default=50, help="skip pairs within N frames (default 50)")
    p.add_argument("--exclusion-seconds", type=SECONDS, default=None,
                   help="skip pairs within this many seconds instead of frames (needs times.txt)")
    p.add_argument("--negatives", type=NON_NEGATIVE, default=100,
                   help="also close N random pairs > 20 m apart and report how often verification accepts "
                   "them (default 100; 0 = skip)")
    p.add_argument("--seed", type=int, default=0, help="seed of the --max-pairs and --negatives draws (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_closure_model_arguments(p)
    p.set_defaults(func=_run_eval_closure)


def _run_eval_closure(args):
    from findernet.closure import ClosureConfig
    from findernet.eval.closure import evaluate_closure
    from findernet.eval.metrics import Exclusion

    report = evaluate_closure(args.sequence, args.out, model_name=args.model, config=ClosureConfig(),
                              exclusion=Exclusion(args.exclusion, args.exclusion_seconds),
                              max_distance=args.max_distance, max_pairs=args.max_pairs, seed=args.seed,
                              device=args.device, weights=args.weights, grid=args.grid,
                              negatives=args.negatives, progress=not args.quiet)
    print(f"{args.sequence}: {report['n_pairs']} of {report['n_pairs_total']} loop pairs "
          f"(< {args.max_distance:g} m, {report['config']['exclusion']})")
    for stage, label in (("dem", "DEM only  "), ("icp", "DEM + GICP")):
        s = report[stage]
        print(f"{label}: success {s['success_rate']:.1%}, mean error {s['rte_m']:.3f} m / {s['rre_deg']:.3f} deg "
              f"(successful), {s['rte_all_m']:.3f} m / {s['rre_all_deg']:.3f} deg (all), "
              f"{report['ms_per_pair'][stage]['median']:.1f} ms per pair")
    if report["verification"] and report["verification"]["n_negatives"]:
        v = report["verification"]
        print(f"verification on {v['n_negatives']} pairs > {v['min_distance_m']:g} m apart: accepted with a wrong "
              f"pose DEM only {v['dem_false_accept_rate']:.1%}, DEM + GICP {v['icp_false_accept_rate']:.1%} "
              f"(accepted at all {v['dem_accept_rate']:.1%} / {v['icp_accept_rate']:.1%}); loop pairs accepted "
              f"{report['dem']['accept_rate']:.1%} / {report['icp']['accept_rate']:.1%}")
    print(f"wrote {args.out}/report.json and closure_errors.png")


def _add_agent(commands, experiment, evaluate):
    p = commands.add_parser(
        "agent", help="multi-robot agent over Zenoh: share keyframes, find and close inter-robot loops",
        description="Run one robot's agent (seed 7.5.3). It turns its own sequence into keyframes "
        "(canonicalisation + quantised latent, about 1-2 kB each), publishes them on "
        "findernet/<robot>/keyframes/<id> (--publish), receives the other robots' keyframes, catches up on "
        "missed ones through their queryables, matches them against its own (--detect), closes loops on "
        "the decoded DEMs and publishes them on findernet/<robot>/loops. Peer mode on loopback by default "
        "with multicast scouting off: start one agent with --listen tcp/127.0.0.1:7447 and the others with "
        "--connect tcp/127.0.0.1:7447, or --connect a Zenoh router. Without --trust the exchange is "
        "unauthenticated; see docs/multirobot-security.md for signed messages (--key, --trust; keys from "
        "'findernet keys') and TLS with mutual authentication and access control (--zenoh-config).")
    p.add_argument("--robot", required=True, help="this robot's id (1-32 of A-Z a-z 0-9 _ -), unique on the network")
    p.add_argument("--sequence", type=Path, default=None, help="this robot's KITTI-layout sequence folder")
    p.add_argument("--publish", action="store_true",
                   help="publish this robot's keyframes (those of --sequence, and serve those held in --state)")
    p.add_argument("--detect", action="store_true", help="receive the others' keyframes and detect loops")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, repeatable (default tcp/127.0.0.1:0, loopback only, or the "
                   "--zenoh-config file's)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="peer or router endpoint to connect to, repeatable (e.g. tcp/127.0.0.1:7447)")
    p.add_argument("--mode", choices=["peer", "client"], default=None,
                   help="Zenoh mode: peer (default) or client of a router given by --connect")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="Zenoh json5 configuration (TLS certificates, mutual authentication, access control); "
                   "--mode, --listen and --connect override its settings when given")
    p.add_argument("--key", type=Path, default=None, metavar="FILE",
                   help="this robot's Ed25519 private key (findernet keys): sign every keyframe, manifest and loop")
    p.add_argument("--trust", type=Path, default=None, metavar="FILE",
                   help="trust file (robot id -> public key): accept only messages signed by the robots it lists")
    _add_model_options(p)
    p.add_argument("--bits", type=BITS, default=8, help="latent quantisation bits on the wire, 1-8 (default 8)")
    p.add_argument("--max-bytes", type=NON_NEGATIVE, default=2048,
                   help="per-keyframe budget: quantise more coarsely (down to 1 bit) when a message would exceed "
                   "it (default 2048; 0 = no budget)")
    p.add_argument("--every", type=COUNT, default=1, help="one keyframe every N scans (default 1)")
    p.add_argument("--period", type=SECONDS, default=0.0,
                   help="seconds between own keyframes (default 0: as fast as the front-end runs)")
    p.add_argument("--threshold", type=number(), default=None,
                   help="learned distance at or below which a candidate is a loop when nothing is verified "
                   "(--verify 0; default: the detector's calibrated one)")
    p.add_argument("--verified-threshold", type=number(), default=None,
                   help="verification score (1 - DEM fitness + 0.05 per metre of offset) at or below which a "
                   "verified candidate is closed (default 0.75, the inter-robot detector's)")
    p.add_argument("--top-k", type=COUNT, default=None,
                   help="descriptor candidates re-ranked per keyframe (default 300, the inter-robot detector's)")
    p.add_argument("--verify", type=NON_NEGATIVE, default=None,
                   help="best re-ranked candidates verified on their decoded DEMs (default 60, the inter-robot "
                   "detector's)")
    p.add_argument("--max-closures", type=COUNT, default=3,
                   help="closures tried per keyframe, best distances first (default 3)")
    _add_submap_options(p)
    p.add_argument("--no-dyt-prior", action="store_true",
                   help="search the closure yaw over the full circle instead of around the DYT yaw")
    p.add_argument("--sync-period", type=number(positive=True), default=2.0,
                   help="seconds between catch-up checks of the other robots' manifests (default 2)")
    p.add_argument("--catch-up-rate", type=number(positive=True), default=500.0, metavar="N",
                   help="keyframes per second requested from one robot at most while catching up, in requests "
                   "of at most 256 ids, one in flight per robot (default 500)")
    p.add_argument("--duration", type=SECONDS, default=None, help="stop after this many seconds (default: never)")
    p.add_argument("--state", type=Path, default=None,
                   help="folder keeping every robot's keyframes across restarts (default: a temporary one)")
    p.add_argument("--events", type=Path, default=None, help="append machine-readable events (JSON lines) here")
    p.add_argument("-v", "--verbose", action="store_true", help="also log every keyframe received and catch-up")
    p.set_defaults(func=_run_agent)


def _inter_robot_detection(args):
    """The inter-robot detector's settings, with whichever of --top-k, --verify and the thresholds were given."""
    from dataclasses import replace

    from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION

    given = {name: getattr(args, name, None) for name in ("top_k", "verify", "threshold", "verified_threshold")}
    return replace(INTER_ROBOT_DETECTION, **{name: value for name, value in given.items() if value is not None})


def _run_agent(args):
    import logging

    from findernet.errors import ConfigError
    from findernet.multirobot.agent import AgentOptions, run_agent
    from findernet.multirobot.keyframes import get_model

    if not (args.publish or args.detect):
        raise ConfigError("agent: give --publish, --detect or both")
    if args.publish and args.sequence is None and args.state is None:
        raise ConfigError("agent: --publish needs --sequence (the keyframes to publish) or --state (a folder "
                          "holding this robot's keyframes, to serve)")
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    logging.getLogger("findernet.agent").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    if args.trust is None:
        print("findernet: warning: no --trust file: the multi-robot exchange is unauthenticated (any peer can "
              "publish as any robot)", file=sys.stderr)
    options = AgentOptions(
        robot=args.robot, sequence=args.sequence, publish=args.publish, detect=args.detect, mode=args.mode,
        listen=None if args.listen is None else tuple(args.listen),
        connect=None if args.connect is None else tuple(args.connect), zenoh_config=args.zenoh_config,
        key=args.key, trust=args.trust, bits=args.bits,
        max_bytes=args.max_bytes or None, period=args.period, every=args.every,
        sync_period=args.sync_period, catch_up_rate=args.catch_up_rate, duration=args.duration, state=args.state,
        events=args.events,
        detection=_inter_robot_detection(args), dyt_prior=not args.no_dyt_prior,
        max_closures=args.max_closures, submap=_submap_config(args))
    agent = run_agent(options, get_model(args.model, args.weights))
    received = ", ".join(f"{r}: {len(agent.detector.known(r))}" for r in agent.detector.robots() if r != args.robot)
    print(f"agent {args.robot}: {len(agent.own_ids)} own keyframes; received {received or 'none'}; "
          f"{len(agent.loops)} loops; {agent.rejected} messages rejected; {agent.conflicts} conflicting copies; "
          f"{agent.detector.backlog} received keyframes still to match")


def _add_keys(commands, experiment, evaluate):
    p = commands.add_parser(
        "keys", help="generate a robot's Ed25519 signing key and add its public key to a trust file",
        description="Write a new Ed25519 private key for a robot (PEM, mode 0600; an existing file is never "
        "overwritten) and print its public key; with --trust, also add or replace the robot's entry in that "
        "trust file (created when absent). Give the key to the robot's agent (--key) and the trust file to "
        "every agent (--trust). See docs/multirobot-security.md.")
    p.add_argument("--robot", required=True, help="the robot's id (1-32 of A-Z a-z 0-9 _ -)")
    p.add_argument("--key", type=Path, required=True, metavar="FILE", help="private key file to create")
    p.add_argument("--trust", type=Path, default=None, metavar="FILE", help="trust file to add the public key to")
    p.set_defaults(func=_run_keys)


def _run_keys(args):
    from findernet.multirobot.signing import add_to_trust, generate_key, load_trust, public_key_text
    from findernet.multirobot.wire import check_robot_id

    robot = check_robot_id(args.robot)
    if args.trust is not None and args.trust.exists():
        load_trust(args.trust)  # a malformed trust file fails before any key is written
    public_key = public_key_text(generate_key(args.key).public_key())
    if args.trust is not None:
        add_to_trust(args.trust, robot, public_key)
    print(f"robot {robot}: private key {args.key} (mode 0600), public key {public_key}"
          + (f", added to {args.trust}" if args.trust is not None else ""))


def _add_bandwidth(commands, experiment, evaluate):
    p = experiment.add_parser(
        "bandwidth", help="bytes per keyframe: raw cloud, range image, DEM, latent, latent on the wire (Table 6)",
        description="Seed 7.5.2 / Table 6 on your frames: mean bytes per keyframe of the raw cloud, a 64 x 1024 "
        "range image (uint16 cm + zstd-19), the DEM (uint8 0.1 m + zstd-19), the float32 latent and the wire "
        "message, with ratios to raw; plus P1 AP of the wire latent against the float latent for each "
        "quantisation width, on --ap-sequence (default: --sequence, if it has revisits). Writes report.json "
        "and table.md.")
    p.add_argument("--sequence", type=Path, required=True, help="KITTI-layout folder whose scans are measured")
    p.add_argument("--scans", type=COUNT, default=100, help="scans measured from the start (default 100)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    _add_model_options(p)
    p.add_argument("--bits", type=BITS, default=8, help="wire quantisation bits reported as latent_wire (default 8)")
    p.add_argument("--bits-sweep", default="8,6,4,3,2", help="other widths measured (default 8,6,4,3,2)")
    p.add_argument("--budget", type=NON_NEGATIVE, default=2048,
                   help="also report the widths rate control picks to fit this many bytes (default 2048)")
    p.add_argument("--ap-sequence", type=Path, default=None, help="sequence with revisits for the P1 AP comparison")
    p.add_argument("--ap-stride", type=COUNT, default=1, help="use every K-th scan of the AP sequence (default 1)")
    p.add_argument("--ap-max-frames", type=COUNT, default=None, help="at most N scans of the AP sequence")
    p.add_argument("--exclusion", type=NON_NEGATIVE, default=50, help="P1 exclusion window in frames (default 50)")
    p.add_argument("--top-k", type=COUNT, default=5, help="descriptor candidates re-ranked per query (default 5)")
    p.set_defaults(func=_run_bandwidth)


def _run_bandwidth(args):
    import json

    from findernet.errors import ConfigError
    from findernet.eval.metrics import Exclusion
    from findernet.experiments.bandwidth import markdown_table, run_bandwidth
    from findernet.multirobot.keyframes import get_model

    try:
        sweep = [int(b) for b in args.bits_sweep.split(",") if b.strip()]
    except ValueError as exc:
        raise ConfigError(f"--bits-sweep must be comma-separated integers, got {args.bits_sweep!r}") from exc
    if not all(1 <= b <= 8 for b in sweep):
        raise ConfigError("quantisation widths must lie in 1..8 bits")
    model = get_model(args.model, args.weights)
    report = run_bandwidth(args.sequence, model, args.scans, args.bits, sweep, args.ap_sequence, args.ap_stride,
                           args.ap_max_frames, Exclusion(frames=args.exclusion), args.top_k,
                           str(args.weights or f"shipped {args.model}"), args.budget)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    table = markdown_table(report)
    (args.out / "table.md").write_text(table)
    print(table)
    print(f"wrote {args.out}/report.json and table.md")


def _add_multi_robot(commands, experiment, evaluate):
    p = experiment.add_parser(
        "multi-robot", help="inter-robot loop detection and closure: robot A's database, robot B's queries",
        description="Seed 7.5.3: every scan of both robots goes through the front-end and the wire format; "
        "each query of B is matched against all of A's keyframes (P1 AP, no exclusion), and loops are "
        "closed on the decoded DEMs (DYT yaw prior, no raw clouds). Both folders need poses in one shared "
        "world frame (e.g. 'findernet simulate --trajectory multi' writes robot_a/ and robot_b/). Writes "
        "report.json and summary.md.")
    p.add_argument("--database", type=Path, required=True, help="robot A's sequence folder (the database)")
    p.add_argument("--queries", type=Path, required=True, help="robot B's sequence folder (the queries)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    _add_model_options(p)
    p.add_argument("--bits", type=BITS, default=8, help="wire quantisation bits, 1-8 (default 8)")
    p.add_argument("--top-k", type=COUNT, default=None, help="descriptor candidates re-ranked per query (default "
                   "300, as the agents' detector)")
    p.add_argument("--verify", type=NON_NEGATIVE, default=None,
                   help="best re-ranked candidates verified on their decoded DEMs (default 60, as the agents' "
                   "detector; 0 = the network's distance alone)")
    p.add_argument("--stride", type=COUNT, default=1, help="use every K-th scan of both robots (default 1)")
    p.add_argument("--max-frames", type=COUNT, default=None, help="at most N scans per robot (after --stride)")
    p.add_argument("--no-dyt-prior", action="store_true", help="closure yaw searched over the full circle")
    _add_submap_options(p)
    p.set_defaults(func=_run_multi_robot)


def _run_multi_robot(args):
    import json

    from findernet.experiments.multi_robot import markdown_summary, run_multi_robot
    from findernet.multirobot.keyframes import get_model

    model = get_model(args.model, args.weights)
    detection = _inter_robot_detection(args)
    report = run_multi_robot(args.database, args.queries, model, args.bits, detection.top_k, args.stride,
                             args.max_frames, dyt_prior=not args.no_dyt_prior,
                             weights=str(args.weights or f"shipped {args.model}"), verify=detection.verify,
                             submap=_submap_config(args))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    summary = markdown_summary(report)
    (args.out / "summary.md").write_text(summary)
    print(summary)
    print(f"wrote {args.out}/report.json and summary.md")


def _add_train(commands, experiment, evaluate):
    from findernet.train import add_train_arguments

    p = commands.add_parser("train", help="train FinderNet on sequences with poses (triplet + reconstruction loss)",
                            description="Triplets from ground-truth poses (positive < 3 m, negative > 20 m), "
                            "AdamW, per-epoch protocol-1 AP on --val, resumable checkpoints in --out.")
    add_train_arguments(p)
    p.set_defaults(func=_run_train)


def _run_train(args):

    from findernet.train import run_train

    run_train(args)


def _add_dyt(commands, experiment, evaluate):
    p = experiment.add_parser("dyt", help="yaw error of both DYT variants on revisit pairs + known yaws (seed 7.5.1)")
    p.add_argument("--sequence", type=Path, required=True, help="KITTI-layout sequence folder with poses")
    p.add_argument("--pairs", type=COUNT, default=100, help="scan pairs < 4 m apart (default 100)")
    p.add_argument("--synthetic", type=NON_NEGATIVE, default=20,
                   help="scans turned by a known yaw (0, 45, 90, 135, 180, 270 deg, then random; default 20)")
    _add_model_options(p)
    p.add_argument("--exclusion", type=NON_NEGATIVE, default=50,
                   help="revisits are > this many frames apart (default 50)")
    p.add_argument("--max-distance", type=METRES, default=4.0, help="pair distance limit in metres (default 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", type=Path, default=Path("dyt"), help="output folder")
    p.set_defaults(func=_run_dyt)


def _run_dyt(args):
    from findernet.experiments.dyt import run_dyt_experiment

    r = run_dyt_experiment(args.sequence, args.pairs, args.out, args.model, args.weights, args.seed,
                           args.max_distance, args.exclusion, args.synthetic, args.device)
    print(f"{r['n']} pairs ({r['pairs']}), {r['n_synthetic']} known yaws; mean / p95 |yaw error| in deg:")
    for variant, sets in r["variants"].items():
        line = "  ".join(f"{name} {s['mean_deg']:.2f} / {s['p95_deg']:.2f}" for name, s in sets.items() if s["n"])
        print(f"  {variant:9s}{' (default)' if variant == r['default_variant'] else '          '}  {line}")
    print("  seed paper: 3.12 deg mean")
    print(f"wrote {args.out}/report.json and fig9_dyt.png")


def _add_eval_suite(commands, experiment, evaluate):
    p = evaluate.add_parser(
        "suite", help="the generalisation suite: real NCLT / KITTI and held-out simulated sets, one table",
        description="Detection (P1/P2: FinderNet, the network alone, Scan Context as its authors' code does it, "
        "levelled Scan Context, M2DP; recall of the candidate stage), the canonicaliser (+-60 deg), DYT and "
        "closure on sets the shipped weights were never trained on and no setting was chosen on: "
        "nclt_keyframes and kitti00_head from --data (skipped when absent) and the held-out simulated sets "
        "(findernet.eval.heldout, generated under OUT/sequences on first use, 5-20 s each). Writes "
        "OUT/report.json, OUT/suite.md and each task's report under OUT/SET/TASK; a rerun keeps finished tasks.")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--small", action="store_true",
                   help="the tiny held-out sets instead of the full ones (about a minute in all, plus the real sets)")
    p.add_argument("--sets", default=None, help="comma-separated set names (default: all of the chosen suite)")
    p.add_argument("--data", type=Path, default=None,
                   help="folder holding nclt_keyframes/ and kitti00_head/ (default: ../shared/data beside the "
                   "checkout)")
    p.add_argument("--pairs", type=COUNT, default=100,
                   help="pairs for the canonicaliser, DYT and closure (default 100)")
    _add_model_options(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_eval_suite)


def _run_eval_suite(args):
    from findernet.eval.suite import REAL_SETS, held_out_sets, markdown_table, run_suite, suite_sets

    sets = suite_sets(small=args.small)
    if args.sets:
        wanted = [name.strip() for name in args.sets.split(",") if name.strip()]
        known = {s.name: s for s in REAL_SETS + held_out_sets(small=False) + held_out_sets(small=True)}
        unknown = sorted(set(wanted) - set(known))
        if unknown:
            raise FinderNetError(f"--sets: unknown {unknown}; known: {', '.join(sorted(known))}")
        sets = tuple(known[name] for name in wanted)
    report = run_suite(args.out, sets, data_root=args.data, config=args.model, weights=args.weights,
                       pairs=args.pairs, progress=not args.quiet)
    print(markdown_table(report["rows"]), end="")
    for name, reason in report["failures"].items():
        print(f"failed: {name}: {reason}")
    if report["skipped_sets"]:
        print(f"skipped (not found under {report['data_root']}): {', '.join(report['skipped_sets'])}")
    print(f"wrote {args.out}/report.json and suite.md")


COMMANDS = [
    _add_demo,
    _add_dem,
    _add_canonicalizer,
    _add_eval_detection,
    _add_six_dof,
    _add_slam,
    _add_simulate,
    _add_close,
    _add_eval_closure,
    _add_eval_suite,
    _add_agent,
    _add_bandwidth,
    _add_multi_robot,
    _add_train,
    _add_dyt,
    _add_keys,
]


def register(commands, experiment, evaluate):
    for add in COMMANDS:
        add(commands, experiment, evaluate)
