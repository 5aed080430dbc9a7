"""``findernet convert``: a ROS bag's scans (with its odometry and IMU) as a KITTI-layout sequence folder."""

from __future__ import annotations

from pathlib import Path

from findernet.cli.options import COUNT, add_imu_options, add_out, imu_rotation


def register(commands, experiment, evaluate):
    p = commands.add_parser(
        "convert",
        help="write a ROS bag's PointCloud2 topic as a sequence folder (for detect, eval, dem, experiments)",
        description="Writes OUT/velodyne/*.bin and times.txt from the scans, poses.txt from --odometry-topic and "
        "gravity.txt from --imu-topic (each interpolated at the scans' stamps), and bag.json: each frame's "
        "message and stamp, and the scans left out (undecodable, outside the odometry's span, no IMU sample "
        "near). docs/sequence-format.md.",
    )
    p.add_argument("--bag", type=Path, required=True, help="ROS1 .bag, or ROS2 bag folder / .mcap / .db3")
    p.add_argument("--topic", default="/points", help="PointCloud2 topic (default /points)")
    p.add_argument(
        "--odometry-topic",
        default=None,
        metavar="TOPIC",
        help="nav_msgs/Odometry (pose.pose) or geometry_msgs/PoseStamped (pose) topic: poses.txt",
    )
    add_imu_options(p)
    p.add_argument("--max-frames", type=COUNT, default=None, help="stop after this many frames")
    add_out(p, help="new or empty folder for the sequence")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_convert)


def _run_convert(args):
    from findernet.apps.convert import run

    print(
        run(
            bag=args.bag,
            topic=args.topic,
            out=args.out,
            odometry_topic=args.odometry_topic,
            imu_topic=args.imu_topic,
            imu_source=args.imu_gravity,
            imu_to_lidar=imu_rotation(args),
            max_frames=args.max_frames,
            progress=not args.quiet,
        ).summary()
    )
