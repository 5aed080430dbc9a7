"""``findernet simulate``: a LiDAR sequence ray-cast in a seeded procedural world."""

from __future__ import annotations

from pathlib import Path

from findernet.cli.options import COUNT, float_list, integer, number


def register(commands, experiment, evaluate):
    p = commands.add_parser(
        "simulate",
        help="simulate a LiDAR sequence (KITTI layout + world.json) in a procedural world",
        description="Ray-cast a seeded procedural world and write SEQ/velodyne/*.bin, poses.txt, calib.txt, "
        "times.txt and world.json (every parameter and the seed). Same seed -> byte-identical output.",
    )
    p.add_argument("--world", default="town", help="town | suburb | park | forest (default town)")
    p.add_argument(
        "--sensor",
        default=None,
        help="hdl64 | hdl32 | vlp16 | os0-128 | os1-64 | livox (70 deg forward cone, non-repetitive "
        "rosette) (default: hdl64, hard preset: vlp16, drones or handheld only: os0-128, legged only: vlp16)",
    )
    p.add_argument(
        "--trajectory",
        default="loop",
        help="loop (car on the street grid, revisits same/opposite direction and at 90 deg), "
        "kitti:NN or kitti:PATH (a car on a KITTI ground-truth path), drone (6-DOF flight), "
        "legged (a quadruped trotting, sensor 0.5 m up, +-15 deg pitch), handheld (a person walking, sensor "
        "1.4 m up, tilted up to +-30 deg, looking around), multi (2-3 robots, one folder each)",
    )
    p.add_argument(
        "--frames",
        type=COUNT,
        default=1000,
        help="scans per robot (default 1000; kitti: at most the pose file's length / stride)",
    )
    p.add_argument("--seed", type=int, default=0, help="fixes the world, the route and all noise (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output sequence folder SEQ")
    p.add_argument(
        "--preset",
        default="default",
        help="default | hard (look-alike houses, dense vegetation, scene change, other-lane revisits, VLP-16)",
    )
    p.add_argument("--workers", type=COUNT, default=2, help="ray-casting processes (default 2)")
    p.add_argument("--stride", type=COUNT, default=1, help="kitti trajectories: use every STRIDE-th pose")
    p.add_argument("--kitti-poses", type=Path, default=None, help="folder holding KITTI poses NN.txt")
    p.add_argument("--robots", type=integer(2, 3), default=3, help="multi: number of robots, 2 or 3 (default 3)")
    p.add_argument(
        "--platforms",
        default=None,
        help="multi: one of car | drone | legged | handheld per robot, comma-separated "
        "(default car,car,drone); later robots of robot_a's kind share part of its route",
    )
    p.add_argument(
        "--drone-altitude",
        default=None,
        metavar="MIN,MAX",
        help="drone altitude range above the terrain in metres (default 2,30)",
    )
    p.add_argument(
        "--drone-tilt",
        type=number(0, 90),
        default=None,
        metavar="DEG",
        help="drone maximum roll and pitch in degrees (default 60)",
    )
    p.add_argument(
        "--blocks",
        type=COUNT,
        default=None,
        help="street-grid blocks per side (default 4; fewer = smaller, faster world)",
    )
    p.add_argument(
        "--motion-distortion",
        action="store_true",
        help="fire each column from the pose along the sweep (uncorrected rolling-shutter scans); off by default",
    )
    p.add_argument("--terrain", default=None, help="rolling (default) | flat | hilly (~9 m relief, ~10 %% grades)")
    p.add_argument(
        "--voxel",
        type=number(low=0.0),
        default=0.0,
        metavar="M",
        help="write every scan voxel-downsampled to one point per M-metre voxel (sparse keyframe-like "
        "clouds; default 0 = every point)",
    )
    p.add_argument(
        "--imu",
        type=number(low=0.0, high=10.0),
        default=None,
        metavar="DEG",
        help="also write gravity.txt: each scan's up direction as an IMU would give it, off by N(0, DEG) degrees "
        "about both tilt axes (e.g. 0.5; default: no gravity.txt)",
    )
    p.set_defaults(func=_run_simulate)


def _run_simulate(args):
    from findernet.sim import simulate_sequence

    trajectory_options = {}
    if args.drone_altitude:
        trajectory_options["altitude"] = tuple(float_list(args.drone_altitude, "--drone-altitude", count=2))
    if args.drone_tilt is not None:
        trajectory_options["max_tilt_deg"] = args.drone_tilt
    platforms = tuple(p.strip() for p in args.platforms.split(",")) if args.platforms else None
    out = simulate_sequence(
        args.out,
        world=args.world,
        sensor=args.sensor,
        trajectory=args.trajectory,
        frames=args.frames,
        seed=args.seed,
        workers=args.workers,
        preset=args.preset,
        sensor_options={"motion_distortion": True} if args.motion_distortion else None,
        world_options={"blocks": args.blocks} if args.blocks else None,
        trajectory_options=trajectory_options or None,
        kitti_poses=args.kitti_poses,
        stride=args.stride,
        robots=args.robots,
        platforms=platforms,
        progress=True,
        voxel=args.voxel,
        terrain=args.terrain,
        imu_noise_deg=args.imu,
    )
    print(f"wrote {out} (world.json holds every parameter)")
