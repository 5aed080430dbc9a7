"""Options every command shares, defined once, and checked values: numbers finite and in range, output paths
writable, before any work starts."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from findernet.errors import ConfigError


def integer(low: int | None = None, high: int | None = None):
    """An argparse type: an integer in [low, high] (either bound may be open)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        _check_range(value, low, high, text)
        return value

    return parse


def number(low: float | None = None, high: float | None = None, positive: bool = False):
    """An argparse type: a finite float in [low, high]; ``positive`` excludes zero as well."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if positive and value <= 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
        _check_range(value, low, high, text)
        return value

    return parse


def _check_range(value, low, high, text: str) -> None:
    if (low is not None and value < low) or (high is not None and value > high):
        if high is None:
            bounds = f">= {low}"
        elif low is None:
            bounds = f"<= {high}"
        else:
            bounds = f"in {low}..{high}"
        raise argparse.ArgumentTypeError(f"must be {bounds}, got {text!r}")


COUNT = integer(1)  # frames, pairs, threads, strides: at least one
NON_NEGATIVE = integer(0)  # exclusion windows, optional counts where 0 means "none"
BITS = integer(1, 8)
METRES = number(positive=True)
SECONDS = number(low=0.0)


def check_output(path: Path, kind: str, option: str) -> None:
    """Refuse an output the command could not write, before it computes anything.

    ``kind`` is "folder", "file" or "any". An existing path must be of that kind and writable; a new one needs its
    nearest existing parent to be a writable folder. Raises ConfigError naming the option and the path.
    """
    path = Path(path)
    if path.exists():
        if kind == "folder" and not path.is_dir():
            raise ConfigError(f"{option} {path}: exists and is not a folder")
        if kind == "file" and path.is_dir():
            raise ConfigError(f"{option} {path}: is a folder, expected a file")
        if not os.access(path, os.W_OK):
            raise ConfigError(f"{option} {path}: not writable")
        return
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"{option} {path}: cannot be created, {parent} is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {path}: cannot be created, {parent} is not writable")


# Output options every command checks before it starts: destination -> what it must be.
OUTPUT_OPTIONS = {"out": "folder", "db": "file", "state": "folder", "events": "file", "rerun": "file"}
MODELS = ("cpu", "paper")


def add_sequence(parser, required: bool = True, help: str = "KITTI-layout sequence folder (docs/sequence-format.md)"):
    parser.add_argument("--sequence", type=Path, required=required, default=None, help=help)


def add_out(parser, default: Path | None = None, help: str = "output folder"):
    """``--out``: required unless a default is given (then named in the help)."""
    if default is None:
        parser.add_argument("--out", type=Path, required=True, help=help)
    else:
        parser.add_argument("--out", type=Path, default=default, help=f"{help} (default {default})")


def add_model(parser):
    """``--model cpu|paper`` and ``--weights``: the FinderNet configuration and its weights."""
    parser.add_argument("--model", choices=MODELS, default="cpu", help="model configuration (default cpu)")
    parser.add_argument("--weights", type=Path, default=None, help="safetensors weights (default: the shipped ones)")


def add_precision(parser):
    """``--precision``: the arithmetic of the network's re-ranking (FinderNet.set_precision)."""
    parser.add_argument(
        "--precision",
        choices=["float32", "bfloat16"],
        default="float32",
        help="arithmetic of the difference-volume CNN at re-ranking (default float32); bfloat16 made --model paper's "
        "queries 1.6x faster on a CPU with AVX512-BF16 (much slower on one without), distances within ~3e-3",
    )


def add_device(parser):
    parser.add_argument("--device", default="cpu", help="torch device of the model (default cpu)")


def add_seed(parser, help: str = "random seed (default 0)"):
    parser.add_argument("--seed", type=int, default=0, help=help)


def add_rerun(parser):
    parser.add_argument(
        "--rerun",
        type=Path,
        default=None,
        metavar="FILE.rrd",
        help="also write a 3D recording for the Rerun viewer (needs findernet[viewer]; docs/viewer.md)",
    )


def add_gravity(parser):
    """--gravity / --no-gravity: level by the sequence's IMU up directions (gravity.txt) when it has them."""
    parser.add_argument(
        "--gravity",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="level each scan on a ground plane within the IMU's gravity when the sequence has gravity.txt "
        "(one up direction per frame in the sensor frame, docs/sequence-format.md): no levelling on walls; a scan "
        "whose ground disagrees is refused (detect: skipped and listed; slam: no loop candidate; evaluations: "
        "counted as failed) (default); --no-gravity ignores the file",
    )


def add_imu_options(parser):
    """--imu-topic, --imu-gravity, --imu-rotation: gravity from a bag's sensor_msgs/Imu topic (io.rosbag)."""
    from findernet.io.rosbag import GRAVITY_SOURCES

    parser.add_argument(
        "--imu-topic",
        default=None,
        metavar="TOPIC",
        help="a sensor_msgs/Imu topic of the bag: each scan's up direction (the mean over its sweep), which levels "
        "it on a ground plane within it as a folder's gravity.txt does (no levelling on walls)",
    )
    parser.add_argument(
        "--imu-gravity",
        choices=GRAVITY_SOURCES,
        default="auto",
        help="what of each Imu message gives the up direction: orientation (the IMU's attitude filter, REP-145 "
        "z-up world; right in flight), acceleration (the accelerometer: right at rest, on cars and walking, wrong "
        "on a multirotor, which feels its thrust), auto: orientation when the messages carry one (default)",
    )
    parser.add_argument(
        "--imu-rotation",
        type=number(),
        nargs=4,
        default=None,
        metavar=("QX", "QY", "QZ", "QW"),
        help="the IMU frame's rotation in the LiDAR frame (a static transform lidar -> imu), taking IMU vectors "
        "into the LiDAR frame (default identity: an IMU built into the LiDAR)",
    )


def imu_rotation(args):
    """--imu-rotation as a 3 x 3 rotation (None without it); it needs --imu-topic and a non-zero quaternion."""
    if args.imu_rotation is None:
        return None
    if args.imu_topic is None:
        raise ConfigError("--imu-rotation needs --imu-topic")
    if sum(q * q for q in args.imu_rotation) < 1e-12:
        raise ConfigError(f"--imu-rotation {args.imu_rotation}: a zero quaternion is no rotation")
    from findernet.geometry import poses_from_quaternions

    return poses_from_quaternions([[0.0, 0.0, 0.0, *args.imu_rotation]])[0, :3, :3]


def parse_drift(text: str) -> float:
    """A drift fraction: 0.01 or 1%."""
    value = float(text[:-1]) / 100.0 if text.endswith("%") else float(text)
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"drift must be a fraction in [0, 1) such as 0.01 or 1%, got {text!r}")
    return value


def add_rerank(parser):
    """--rerank: what orders the inter-robot detector's candidates before verification."""
    from findernet.models.finder import RANKINGS
    from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION

    parser.add_argument(
        "--rerank",
        choices=RANKINGS,
        default=None,
        help="what orders the candidates for verification: 'distance', the learned distance, 'combined', it less "
        "half the DYT's correlation peak (the single robot's), or 'dyt', the DYT's correlation peak at the yaw it "
        f"finds, half the cost (default {INTER_ROBOT_DETECTION.rerank!r}, the inter-robot detector's)",
    )


def add_screen(parser):
    """--screen and --screen-grid: how deep the inter-robot detector's descriptor search goes before the DYT's coarse
    stage screens it, and on which grid."""
    from findernet.models.dyt import SCREEN_GRIDS
    from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION

    parser.add_argument(
        "--screen",
        type=NON_NEGATIVE,
        default=None,
        help="descriptor candidates screened by the DYT's coarse stage down to --top-k "
        f"(default {INTER_ROBOT_DETECTION.screen}, the inter-robot detector's; at most --top-k: no screening)",
    )
    parser.add_argument(
        "--screen-grid",
        choices=tuple(SCREEN_GRIDS),
        default=None,
        help="the screen's grid: 'search', the search's own coarse stage (about 0.5 ms a candidate, its peaks "
        "reused by the search), or 'fast' (9 deg turns on 3 x 3-pooled latents, about 0.13 ms a candidate) "
        f"(default {INTER_ROBOT_DETECTION.screen_grid!r}, the inter-robot detector's)",
    )


def add_submap(parser, drift: bool = False, centred: bool = True):
    """--submap-scans and --submap-step: keyframes merged from several of the robot's scans; with ``centred``,
    --submap-centred (commands that hold the whole sequence); with ``drift``, also --submap-drift,
    --submap-yaw-drift and --submap-scale-drift, for experiments on ground-truth poses."""
    parser.add_argument(
        "--submap-scans",
        type=COUNT,
        default=1,
        help="scans merged into each keyframe, the newest included, moved into its frame by the "
        "sequence's poses (default 1: each scan alone; drones at altitude: 20 with --submap-step 2)",
    )
    parser.add_argument("--submap-step", type=COUNT, default=1, help="scans between two merged scans (default 1)")
    if centred:
        parser.add_argument(
            "--submap-centred",
            action="store_true",
            help="merge the scans around each keyframe's, half of them later, instead of the preceding ones: a "
            "place crossed at an angle is then seen alike on both passes (drones: 20 with --submap-step 2); online, "
            "each keyframe is made once its last scan exists ((scans - 1 - scans // 2) x step scans late)",
        )
    if drift:
        parser.add_argument(
            "--submap-drift",
            type=parse_drift,
            default=0.0,
            help="merge submaps by the ground-truth poses with this odometry drift injected (0.01 or 1%%; seeded "
            "by --submap-drift-seed), as a robot's own odometry would; default 0: by the poses as given",
        )
        parser.add_argument(
            "--submap-yaw-drift",
            type=number(low=0.0, high=0.99),
            default=None,
            metavar="DEG_PER_M",
            help="heading drift of the injected odometry, degrees per metre travelled (default: 2 %% of "
            "--submap-drift in radians per metre, e.g. 0.0115 deg/m at 1 %%)",
        )
        parser.add_argument(
            "--submap-scale-drift",
            type=parse_drift,
            default=0.0,
            help="scale error of the injected odometry: every step this much too long (0.01 or 1%%; default 0)",
        )
        parser.add_argument("--submap-drift-seed", type=int, default=0, help="seed of the injected drift (default 0)")


def submap_config(args):
    from findernet.config import SubmapConfig

    drift = {}
    if hasattr(args, "submap_drift"):
        drift = dict(
            drift=args.submap_drift,
            yaw_drift_deg_per_m=args.submap_yaw_drift,
            scale_drift=args.submap_scale_drift,
            drift_seed=args.submap_drift_seed,
        )
    centred = getattr(args, "submap_centred", False)
    return SubmapConfig(scans=args.submap_scans, step=args.submap_step, centred=centred, **drift)


def float_list(text: str, flag: str, count: int) -> list[float]:
    """``count`` comma-separated numbers of a command-line flag, or a ConfigError naming it."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != count:
        raise ConfigError(f"{flag} takes {count} comma-separated numbers, got {text!r}")
    return values


def add_config_options(parser, config_class, helps: dict[str, str], types: dict | None = None) -> None:
    """One flag per named field of a Config dataclass: ``--top-k`` for ``top_k``, its default the field's, its type
    the given one or a checked one for the default's kind; the Config checks the value's range when built."""
    defaults = config_class()
    for name, help in helps.items():
        default = getattr(defaults, name)
        kind = (types or {}).get(name) or {int: integer(), float: number()}.get(type(default), str)
        flag = "--" + name.replace("_", "-")
        if isinstance(default, bool):
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=default, help=help)
        else:
            parser.add_argument(flag, dest=name, type=kind, default=default, help=help)


def config_from_options(config_class, args, names, **values):
    """The Config built from the flags ``add_config_options`` made (and ``values`` for the rest)."""
    return config_class(**{name: getattr(args, name) for name in names}, **values)
